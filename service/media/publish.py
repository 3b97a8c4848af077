"""The publishing loop: a frame source to a zenoh key at its frame rate, as a camera would.

Frames go out on a :class:`~service.transport.Channel` FRAMES publisher as JPEG (default)
or raw gray8/bgr8/i420 with the attachment of docs/WIRE.md (``index``, ``ts``). Files and
synthetic clips are paced at their frame rate (or ``fps``); cameras and streams at the
rate they deliver. Used by ``python -m clients.publisher`` and by ``stillpoint demo``.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

from service.media.sources import open_source
from service.transport import Channel, Transport, ZenohOptions, encode_frame
from service.transport.config import DEFAULT_ENDPOINT
from service.transport.wire import FrameEncoding

log = logging.getLogger(__name__)

DEFAULT_KEY = "stillpoint/demo/raw"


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
    zenoh: ZenohOptions = field(default_factory=lambda: ZenohOptions(connect=(DEFAULT_ENDPOINT,)))


@dataclass(frozen=True)
class PublishReport:
    frames: int
    seconds: float

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0


def publish(
    config: PublisherConfig,
    *,
    stop: threading.Event | None = None,
    transport: Transport | None = None,
) -> PublishReport:
    """Publish until the source ends (without ``loop``), ``max_frames`` or ``stop``.

    ``transport``: an open or openable session to publish on (default: one of
    ``config.zenoh``, closed at the end). Raises OSError / ValueError (source) and
    TransportError (zenoh)."""
    stop = stop or threading.Event()
    source = open_source(
        config.source,
        size=config.size,
        n_frames=config.clip_frames,
        fps=config.fps,
        seed=config.seed,
    )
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
