"""Browser-playable video: H.264 (libx264, yuv420p) in MP4 through PyAV's bundled FFmpeg.

OpenCV's wheels write MPEG-4 part 2 (``mp4v``), which browsers do not play; the offline
stabilizer's results are watched in the dashboard's ``<video>`` element, so they are
encoded here: H.264 High profile, yuv420p, ``+faststart`` (the index first: playback starts
before the whole file is downloaded). yuv420p needs even sizes: an odd last row or column
is dropped (at most 1 px; the report keeps the full size).
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np

from service.arrays import U8
from service.media.video import VideoFileError

#: suffixes written as H.264 MP4 by :func:`is_h264_path`
H264_SUFFIXES = (".mp4", ".m4v", ".mov")


def is_h264_path(path: Path) -> bool:
    """Whether ``path``'s suffix is one :class:`H264Writer` writes."""
    return path.suffix.lower() in H264_SUFFIXES


class H264Writer:
    """``with H264Writer(path, fps) as w: w.write(frame)``: (H, W, 3) uint8 BGR frames.

    The size is taken from the first frame (even-cropped); later frames must match it.
    crf: x264's constant rate factor (18-23 is visually near lossless); preset: x264's
    speed preset; threads: encoder threads (0 = x264's choice).
    """

    def __init__(
        self,
        path: Path,
        fps: float,
        crf: int = 20,
        preset: str = "veryfast",
        threads: int = 0,
    ) -> None:
        self.path, self.fps = path, fps
        self.crf, self.preset, self.threads = crf, preset, threads
        self.count = 0
        self._container: Any = None
        self._stream: Any = None
        self._size: tuple[int, int] | None = None

    def _open(self, width: int, height: int) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        w, h = width - width % 2, height - height % 2
        if w < 2 or h < 2:
            raise VideoFileError(f"frames of {width}x{height} px are too small for H.264")
        try:
            self._container = av.open(
                str(self.path), mode="w", format="mp4", options={"movflags": "+faststart"}
            )
            rate = Fraction(self.fps).limit_denominator(1001)
            stream = self._container.add_stream("libx264", rate=rate)
            stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
            stream.options = {"crf": str(self.crf), "preset": self.preset}
            if self.threads:
                stream.codec_context.thread_count = self.threads
            self._stream = stream
        except (av.FFmpegError, OSError, ValueError) as exc:
            raise VideoFileError(f"cannot write H.264 video {self.path}: {exc}") from exc
        self._size = (w, h)

    def write(self, frame: U8) -> None:
        """frame: (H, W, 3) uint8 BGR of the first frame's size."""
        if self._size is None:
            self._open(frame.shape[1], frame.shape[0])
        assert self._size is not None
        w, h = self._size
        if frame.shape[1] - frame.shape[1] % 2 != w or frame.shape[0] - frame.shape[0] % 2 != h:
            raise VideoFileError(f"frame size {frame.shape[1]}x{frame.shape[0]} changed")
        data = np.ascontiguousarray(frame[:h, :w])
        try:
            vf = av.VideoFrame.from_ndarray(data, format="bgr24")
            for packet in self._stream.encode(vf):
                self._container.mux(packet)
        except (av.FFmpegError, OSError) as exc:
            raise VideoFileError(f"encoding {self.path} failed: {exc}") from exc
        self.count += 1

    def close(self) -> None:
        """Flush the encoder and finish the file (idempotent)."""
        if self._container is None:
            return
        container, self._container = self._container, None
        try:
            for packet in self._stream.encode(None):
                container.mux(packet)
        finally:
            container.close()

    def __enter__(self) -> H264Writer:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
