"""Publish a video to zenoh at its frame rate: ``python -m clients.publisher SOURCE``.

SOURCE is a video file, an RTSP/HTTP URL, a camera index (``0``), or ``synthetic`` /
``synthetic:<preset>`` (a hovering-drone clip of ``service.sim.synthetic``; presets
calm, heavy_traffic, windy). Frames go to ``--key`` (default ``stillpoint/demo/raw``) as
JPEG (default) or raw gray8/bgr8/i420 with the attachment of docs/WIRE.md. Files and
synthetic clips are paced at their frame rate (or ``--fps``); cameras and streams at
the rate they deliver. ``--loop`` restarts a file or clip at its end.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from clients.common import add_zenoh_arguments, stop_on_signals, zenoh_options
from service.transport import (
    Channel,
    Transport,
    TransportError,
    ZenohOptions,
    encode_frame,
)
from service.transport.wire import FrameEncoding

log = logging.getLogger(__name__)

DEFAULT_KEY = "stillpoint/demo/raw"
SYNTHETIC_PRESETS = ("calm", "heavy_traffic", "windy")


class FrameSource(Protocol):
    """Frames of one video: ``read`` gives (H, W, 3) uint8 BGR or None at the end."""

    fps: float
    live: bool  # paced by the device itself (camera, stream), never rewound

    def read(self) -> NDArray[np.uint8] | None: ...

    def rewind(self) -> bool: ...

    def close(self) -> None: ...


class CaptureSource:
    """A file, URL or camera through ``cv2.VideoCapture``."""

    def __init__(self, spec: str) -> None:
        self.live = spec.isdigit() or "://" in spec
        target: int | str = int(spec) if spec.isdigit() else spec
        self._cap = cv2.VideoCapture(target)
        if not self._cap.isOpened():
            raise OSError(f"cannot open video source {spec!r}")
        fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = fps if 1.0 <= fps <= 240.0 else 25.0

    def read(self) -> NDArray[np.uint8] | None:
        ok, frame = self._cap.read()
        return np.asarray(frame, dtype=np.uint8) if ok and frame is not None else None

    def rewind(self) -> bool:
        return not self.live and bool(self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0))

    def close(self) -> None:
        self._cap.release()


class SyntheticSource:
    """A deterministic synthetic hovering-drone clip (``SyntheticClip``)."""

    live = False

    def __init__(
        self, preset: str, width: int, height: int, n_frames: int, fps: float, seed: int
    ) -> None:
        from service.sim.synthetic import SceneConfig, SyntheticClip

        if preset not in SYNTHETIC_PRESETS:
            raise ValueError(f"unknown synthetic preset {preset!r}; one of {SYNTHETIC_PRESETS}")
        factory = getattr(SceneConfig, preset)
        self._clip = SyntheticClip(
            factory(width=width, height=height, n_frames=n_frames, fps=fps, seed=seed)
        )
        self.fps = fps
        self._n = n_frames
        self._i = 0

    def read(self) -> NDArray[np.uint8] | None:
        if self._i >= self._n:
            return None
        frame = self._clip.frame(self._i)
        self._i += 1
        return frame

    def rewind(self) -> bool:
        self._i = 0
        return True

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class PublisherConfig:
    """What to publish where. ``fps`` None: the source's rate."""

    source: str = "synthetic"
    key: str = DEFAULT_KEY
    fps: float | None = None
    loop: bool = False
    encoding: FrameEncoding = FrameEncoding.JPEG
    jpeg_quality: int = 85
    max_frames: int | None = None
    size: tuple[int, int] = (1280, 720)  # synthetic clips only, (W, H) px
    clip_frames: int = 750  # synthetic clips only
    seed: int = 0
    wait_subscriber_s: float = 0.0
    zenoh: ZenohOptions = field(
        default_factory=lambda: ZenohOptions(connect=("tcp/127.0.0.1:7447",))
    )


@dataclass(frozen=True)
class PublishReport:
    frames: int
    seconds: float

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0


def open_source(config: PublisherConfig) -> FrameSource:
    """The :class:`FrameSource` for ``config.source``; raises OSError / ValueError."""
    spec = config.source
    if spec == "synthetic" or spec.startswith("synthetic:"):
        preset = spec.partition(":")[2] or "calm"
        width, height = config.size
        return SyntheticSource(
            preset, width, height, config.clip_frames, config.fps or 25.0, config.seed
        )
    return CaptureSource(spec)


def run(
    config: PublisherConfig,
    *,
    stop: threading.Event | None = None,
    transport: Transport | None = None,
) -> PublishReport:
    """Publish until the source ends (without ``loop``), ``max_frames`` or ``stop``."""
    stop = stop or threading.Event()
    source = open_source(config)
    own = transport is None
    t = transport if transport is not None else Transport(config.zenoh)
    try:
        t.open()
        pub = t.publisher(config.key, Channel.FRAMES)
        if config.wait_subscriber_s > 0 and not pub.wait_for_subscribers(config.wait_subscriber_s):
            log.warning("no subscriber on %s yet; publishing anyway", config.key)
        period = 1.0 / (config.fps or source.fps)
        start = time.perf_counter()
        next_due = start
        sent = 0
        while not stop.is_set():
            if config.max_frames is not None and sent >= config.max_frames:
                break
            frame = source.read()
            if frame is None:
                if config.loop and source.rewind():
                    continue
                break
            enc = encode_frame(
                frame,
                config.encoding,
                jpeg_quality=config.jpeg_quality,
                index=sent,
                ts=time.time(),
            )
            pub.put(enc.payload, encoding=enc.encoding, attachment=enc.attachment)
            sent += 1
            if not source.live:
                next_due += period
                delay = next_due - time.perf_counter()
                if delay > 0:
                    stop.wait(delay)
                elif delay < -1.0:  # far behind (slow source): do not burst to catch up
                    next_due = time.perf_counter()
        return PublishReport(sent, time.perf_counter() - start)
    finally:
        source.close()
        if own:
            t.close()


def _size(text: str) -> tuple[int, int]:
    w, sep, h = text.lower().partition("x")
    if not sep or not w.isdigit() or not h.isdigit():
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}")
    return int(w), int(h)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m clients.publisher", description=__doc__)
    parser.add_argument(
        "source", nargs="?", default="synthetic", help="file, URL, index, synthetic"
    )
    parser.add_argument(
        "--key", default=DEFAULT_KEY, help=f"key expression (default {DEFAULT_KEY})"
    )
    parser.add_argument("--fps", type=float, help="publish rate (default: the source's)")
    parser.add_argument("--loop", action="store_true", help="restart at the end of the source")
    parser.add_argument(
        "--encoding", choices=[e.value for e in FrameEncoding], default=FrameEncoding.JPEG.value
    )
    parser.add_argument("--jpeg-quality", type=int, default=85, choices=range(10, 101), metavar="Q")
    parser.add_argument("--max-frames", type=int, help="stop after N frames")
    parser.add_argument("--size", type=_size, default=(1280, 720), help="synthetic WxH")
    parser.add_argument("--clip-frames", type=int, default=750, help="synthetic clip length")
    parser.add_argument("--seed", type=int, default=0, help="synthetic clip seed")
    parser.add_argument(
        "--wait-subscriber", type=float, default=0.0, metavar="S", help="wait for a subscriber"
    )
    add_zenoh_arguments(parser)
    return parser


def config_from_args(args: argparse.Namespace) -> PublisherConfig:
    return PublisherConfig(
        source=args.source,
        key=args.key,
        fps=args.fps,
        loop=args.loop,
        encoding=FrameEncoding(args.encoding),
        jpeg_quality=args.jpeg_quality,
        max_frames=args.max_frames,
        size=args.size,
        clip_frames=args.clip_frames,
        seed=args.seed,
        wait_subscriber_s=args.wait_subscriber,
        zenoh=zenoh_options(args),
    )


def main(argv: Sequence[str] | None = None, *, stop: threading.Event | None = None) -> int:
    """CLI entry: parse ``argv``, publish, print a one-line summary. Returns the exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    config = config_from_args(args)
    try:
        with stop_on_signals() as signalled:
            event = stop or signalled
            report = run(config, stop=event)
    except (OSError, ValueError, TransportError) as exc:
        print(f"publisher: {exc}", file=sys.stderr)
        return 1
    print(
        f"published {report.frames} frames to {config.key} in {report.seconds:.1f} s "
        f"({report.fps:.1f} fps)",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
