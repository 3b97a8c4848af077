"""Stream compression: H.264 (libx264 through PyAV) one closed GOP at a time.

Frame i lies in GOP ``g = i // gop``; the GOP's uncompressed frames are rendered, encoded
from a fresh encoder (``threads=1``, fixed preset, keyframe every ``gop`` frames, no scene
cuts) and decoded again, and the decoded GOP is cached. Each GOP depends only on its own
frames, and x264 with one thread is deterministic, so random access equals iteration and
the same config gives the same bytes (every source frame stays referenced until its GOP
is flushed: the encoder reads them late). Colour goes BGR -> YUV 4:2:0 (BT.601, limited range)
-> BGR, as in a real stream.
"""

from __future__ import annotations

from collections.abc import Callable
from fractions import Fraction
from typing import TYPE_CHECKING

import av
import cv2
import numpy as np

from service.arrays import U8

if TYPE_CHECKING:
    from service.sim.synthetic import SceneConfig


class GopCodec:
    """Compressed frames of a clip: ``frame(i)`` (H, W, 3) uint8 BGR after H.264, and
    ``packet_bytes(i)`` the size of frame i's encoded packet (bytes)."""

    def __init__(self, render: Callable[[int], U8], cfg: SceneConfig) -> None:
        if cfg.width % 2 or cfg.height % 2:
            raise ValueError("H.264 4:2:0 needs an even frame width and height")
        self._render = render
        self._cfg = cfg
        # x264's output varies from run to run in one process unless the chroma planes are
        # a multiple of 64 px wide (measured: widths 320 and 448 gave 2 and 5 different
        # streams in 40-120 runs, 384, 512 and 640 one) and the rows whole macroblocks:
        # the frame is edge-padded to a width of a multiple of 128 and a height of a
        # multiple of 16, and cropped after decoding
        self._padded = (-(-cfg.width // 128) * 128, -(-cfg.height // 16) * 16)
        self._gop = -1
        self._frames: list[U8] = []
        self._sizes: list[int] = []

    def _encoder(self) -> av.VideoCodecContext:
        cfg = self._cfg
        enc = av.CodecContext.create("libx264", "w")
        assert isinstance(enc, av.VideoCodecContext)
        enc.width, enc.height = self._padded
        enc.pix_fmt = "yuv420p"
        rate = Fraction(cfg.fps).limit_denominator(1001)
        enc.framerate = rate
        enc.time_base = 1 / rate
        enc.thread_count = 1
        params = f"keyint={cfg.h264_gop}:min-keyint={cfg.h264_gop}:scenecut=0:threads=1"
        options = {"preset": cfg.h264_preset, "x264-params": params}
        if cfg.h264_crf > 0.0:
            options["crf"] = f"{cfg.h264_crf:g}"
        else:
            enc.bit_rate = round(cfg.h264_bitrate_kbps * 1000.0)
        enc.options = options
        return enc

    def _encode_gop(self, g: int) -> None:
        cfg = self._cfg
        first, last = g * cfg.h264_gop, min((g + 1) * cfg.h264_gop, cfg.n_frames)
        enc = self._encoder()
        packets: list[av.Packet] = []  # type: ignore[type-arg]
        # render the whole GOP first, then encode: interleaving the renders with the
        # encoder's calls made x264's output vary from run to run; every source array and
        # frame also stays referenced until the GOP is flushed
        pw, ph = self._padded[0] - cfg.width, self._padded[1] - cfg.height
        sources = [
            np.ascontiguousarray(
                cv2.copyMakeBorder(self._render(i), 0, ph, 0, pw, cv2.BORDER_REPLICATE),
                dtype=np.uint8,
            )
            for i in range(first, last)
        ]
        # colour conversion by OpenCV, not swscale: the planes handed to the encoder are
        # plain arrays this code owns, kept referenced until the GOP is flushed
        planes: list[U8] = [
            np.ascontiguousarray(cv2.cvtColor(src, cv2.COLOR_BGR2YUV_I420), dtype=np.uint8)
            for src in sources
        ]
        held = [av.VideoFrame.from_ndarray(yuv, format="yuv420p") for yuv in planes]
        for k, frame in enumerate(held):
            frame.pts = k
            packets.extend(enc.encode(frame))
        packets.extend(enc.encode(None))
        sizes = {int(p.pts): p.size for p in packets if p.pts is not None}
        # decode from byte copies, after the encoder is gone
        payload = [bytes(p) for p in packets]
        del enc, packets, held, planes
        packets = [av.Packet(b) for b in payload]
        dec = av.CodecContext.create("h264", "r")
        dec.thread_count = 1
        decoded: list[U8] = []
        for p in [*packets, None]:
            for f in dec.decode(p):
                assert isinstance(f, av.VideoFrame)
                yuv = np.ascontiguousarray(f.to_ndarray(format="yuv420p"), dtype=np.uint8)
                full = cv2.cvtColor(yuv, cv2.COLOR_YUV2BGR_I420)
                decoded.append(np.array(full[: cfg.height, : cfg.width], dtype=np.uint8))
        if len(decoded) != last - first:
            raise RuntimeError(f"H.264 round trip returned {len(decoded)} of {last - first} frames")
        self._frames = [np.ascontiguousarray(f, dtype=np.uint8) for f in decoded]
        self._sizes = [sizes.get(k, 0) for k in range(last - first)]
        self._gop = g

    def frame(self, i: int) -> U8:
        g = i // self._cfg.h264_gop
        if g != self._gop:
            self._encode_gop(g)
        return np.array(self._frames[i - g * self._cfg.h264_gop])

    def packet_bytes(self, i: int) -> int:
        g = i // self._cfg.h264_gop
        if g != self._gop:
            self._encode_gop(g)
        return self._sizes[i - g * self._cfg.h264_gop]
