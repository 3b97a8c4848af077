"""The publishing loop: a frame source to a zenoh key at its frame rate, as a camera would.

Frames go out on a :class:`~service.transport.Channel` FRAMES publisher as JPEG (default)
or raw gray8/bgr8/i420 with the attachment of docs/WIRE.md (``index``, ``ts``). Files and
synthetic clips are paced at their frame rate (or ``fps``); cameras and streams at the
rate they deliver. Used by ``python -m clients.publisher`` and by ``stillpoint demo``.

IMU (docs/WIRE.md, "IMU"): with an IMU log (``imu``, EuRoC's ``imu0/data.csv`` layout or
any ``t, gx, gy, gz[, ax, ay, az]`` table, ``service.media.imu_log``) or a synthetic clip
(its simulated IMU, unless ``send_imu`` is off), IMU batches go to ``imu_key`` (default:
the frame key's parent + ``/imu``) on a :class:`~service.transport.Channel` IMU publisher,
paced with the frames: before frame i, every sample stamped before frame i+1's time plus
``imu_lead_s``. Frames and samples then share one clock: frame i is stamped
``start + c_i`` with ``c_i`` its source time (``timestamps`` file, else ``i / fps``) and the
samples ``start + (t - c_0)`` (``start``: the wall clock when publishing began, continued
across loops), so a feed aligns them by time as a real camera-IMU pair would.

Looping a file or a synthetic clip (``loop``), the first pass's encoded frames are kept
while they fit ``replay_mb`` and the later passes put them again, each with its new index
and timestamp: a synthetic clip is then rendered (and any source decoded and encoded)
once, so a publisher on the service's own machine costs it little after the first pass.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from service.arrays import F64
from service.gyro.imu import ImuBatch
from service.media.imu_log import read_imu_log, read_timestamps
from service.media.sources import FrameSource, SyntheticSource, open_source
from service.transport import Channel, Publisher, Transport, ZenohOptions, encode_frame
from service.transport.config import DEFAULT_ENDPOINT
from service.transport.imu_wire import MAX_IMU_SAMPLES, encode_imu
from service.transport.wire import EncodedFrame, FrameEncoding, parse_header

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
    imu: Path | None = None  # IMU log to stream with the frames
    timestamps: Path | None = None  # frame times, one per line (the IMU log's clock)
    time_scale: float = 1.0  # unit of the log and timestamp clocks in s (1e-9: EuRoC ns)
    imu_key: str | None = None  # default: imu_key_for(key)
    send_imu: bool = True  # synthetic clips: publish their IMU too
    imu_lead_s: float = 0.05  # samples this far beyond the next frame's time go first
    replay_mb: float = 256.0  # loop: replay the first pass's encoded frames if they fit

    @property
    def resolved_imu_key(self) -> str:
        return self.imu_key or imu_key_for(self.key)


def imu_key_for(frame_key: str) -> str:
    """The IMU key next to a frame key: ``stillpoint/cam1/raw`` -> ``stillpoint/cam1/imu``
    (the feed's default ``imu_key``)."""
    parent, sep, _ = frame_key.rpartition("/")
    return f"{parent}/imu" if sep else f"{frame_key}/imu"


@dataclass(frozen=True)
class PublishReport:
    frames: int
    seconds: float
    imu_batches: int = 0
    imu_samples: int = 0
    unheard: int = 0  # frames put while no subscriber matched the key (zenoh matching)

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0


class ImuStream:
    """An IMU log paced with a clip's frames (see the module docstring).

    ``t`` (N,) s relative to frame 0's source time, sorted; ``frame_times`` (M,) frame
    source times relative to frame 0 (None: ``i / fps``)."""

    def __init__(
        self,
        batch: ImuBatch,
        frame_times: F64 | None,
        fps: float,
        lead_s: float,
    ) -> None:
        t = np.asarray(batch.t, dtype=np.float64).reshape(-1)
        order = np.argsort(t, kind="stable")
        self.t = t[order]
        self.gyro = np.asarray(batch.gyro, dtype=np.float64)[order]
        self.accel = None if batch.accel is None else np.asarray(batch.accel, np.float64)[order]
        self.frame_times = frame_times
        self.period = 1.0 / fps if fps > 0 else 0.04
        self.lead_s = lead_s
        self._next = int(np.searchsorted(self.t, -1.0))  # a second before frame 0 at most
        self.seq = 0

    def frame_time(self, i: int) -> float:
        """Source time of frame i relative to frame 0, s."""
        ft = self.frame_times
        if ft is None or len(ft) == 0:
            return i * self.period
        if i < len(ft):
            return float(ft[i])
        return float(ft[-1]) + (i - len(ft) + 1) * self.period

    @property
    def duration(self) -> float:
        """One pass of the clip on this clock (to continue the clock across loops), s."""
        last = self.frame_time(len(self.frame_times) - 1) if self.frame_times is not None else 0.0
        return max(last, float(self.t[-1]) if len(self.t) else 0.0) + self.period

    def rewind(self) -> None:
        self._next = int(np.searchsorted(self.t, -1.0))

    def send_until(self, pub: Publisher, until: float, base: float) -> tuple[int, int]:
        """Put every sample stamped before ``until`` not sent yet (batches of at most
        MAX_IMU_SAMPLES, ``t0 = base``); returns (batches, samples)."""
        end = int(np.searchsorted(self.t, until, side="left"))
        batches = samples = 0
        while self._next < end:
            stop = min(end, self._next + MAX_IMU_SAMPLES)
            sl = slice(self._next, stop)
            enc = encode_imu(
                self.t[sl],
                self.gyro[sl],
                None if self.accel is None else self.accel[sl],
                seq=self.seq,
                t0=base,
            )
            pub.put(enc.payload, encoding=enc.encoding, attachment=enc.attachment)
            self.seq += 1
            batches += 1
            samples += stop - self._next
            self._next = stop
        return batches, samples


def _restamped(enc: EncodedFrame, index: int, ts: float) -> EncodedFrame:
    """``enc`` (a kept frame) with a new index and timestamp in its attachment."""
    header = replace(parse_header(enc.attachment), index=index, ts=ts)
    return EncodedFrame(enc.payload, enc.encoding, header.to_bytes())


class _Passes:
    """The passes of a looped source: the first one's encoded frames, kept while they fit
    ``budget_mb`` (0: none), and once it ended whole, the later passes read from them."""

    def __init__(self, budget_mb: float) -> None:
        self._budget = budget_mb * 1e6
        self._kept: list[EncodedFrame] | None = [] if budget_mb > 0 else None
        self._bytes = 0
        self._pos = 0
        self._first = True
        self.replaying = False

    def next(self) -> EncodedFrame | None:
        """The next kept frame while replaying (None: the source's turn, or the pass ended)."""
        if not self.replaying or self._kept is None or self._pos >= len(self._kept):
            return None
        self._pos += 1
        return self._kept[self._pos - 1]

    def keep(self, enc: EncodedFrame) -> None:
        """A frame of the first pass, as put (a pass beyond the budget keeps none)."""
        if self._kept is None or not self._first:
            return
        self._bytes += len(enc.payload) + len(enc.attachment)
        if self._bytes > self._budget:
            log.info("the first pass exceeds %.0f MB: later passes read the source again",
                     self._budget / 1e6)  # fmt: skip
            self._kept = None
            return
        self._kept.append(enc)

    def ended(self) -> None:
        """A pass ended: from now on the kept frames are replayed (if any were kept)."""
        self._first = False
        self._pos = 0
        self.replaying = bool(self._kept)


def open_imu_stream(config: PublisherConfig, source: FrameSource) -> ImuStream | None:
    """The IMU to publish with ``source``, or None. Raises OSError / ValueError (bad log).

    Frame times without a timestamps file are ``i / source.fps`` (the recording's own rate,
    whatever ``config.fps`` paces the publishing at)."""
    fps = source.fps
    scale = config.time_scale
    stamps = None
    if config.timestamps is not None:
        stamps = read_timestamps(config.timestamps, scale)
    if config.imu is not None:
        batch = read_imu_log(config.imu, scale)
        t = np.asarray(batch.t, dtype=np.float64)
        c0 = float(stamps[0]) if stamps is not None else float(t.min())
    elif config.send_imu and isinstance(source, SyntheticSource):
        batch = source.imu()
        c0 = 0.0  # the clip's frame 0 is stamped 0 on the camera clock
        stamps = None
    else:
        return None
    rel = None if stamps is None else np.asarray(stamps - c0, dtype=np.float64)
    shifted = ImuBatch(np.asarray(batch.t, dtype=np.float64) - c0, batch.gyro, batch.accel)
    return ImuStream(shifted, rel, fps, config.imu_lead_s)


def publish(
    config: PublisherConfig,
    *,
    stop: threading.Event | None = None,
    transport: Transport | None = None,
) -> PublishReport:
    """Publish until the source ends (without ``loop``), ``max_frames`` or ``stop``.

    ``transport``: an open or openable session to publish on (default: one of
    ``config.zenoh``, closed at the end). Raises OSError / ValueError (source, IMU log)
    and TransportError (zenoh)."""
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
        imu = open_imu_stream(config, source)
        t.open()
        pub = t.publisher(config.key, Channel.FRAMES)
        imu_pub = t.publisher(config.resolved_imu_key, Channel.IMU) if imu else None
        if config.wait_subscriber_s > 0 and not pub.wait_for_subscribers(config.wait_subscriber_s):
            log.warning("no subscriber on %s yet; publishing anyway", config.key)
        period = 1.0 / (config.fps or source.fps)
        start = time.perf_counter()
        base = time.time()  # the IMU clock's origin (frame 0), continued across loops
        next_due = start
        sent = i = imu_batches = imu_samples = unheard = 0
        heard: bool | None = None  # whether a subscriber matched, as last logged
        passes = _Passes(config.replay_mb if config.loop and not source.live else 0.0)
        while not stop.is_set():
            if config.max_frames is not None and sent >= config.max_frames:
                break
            kept = passes.next()
            frame = source.read() if kept is None and not passes.replaying else None
            if frame is None and kept is None:
                passes.ended()
                if config.loop and (passes.replaying or source.rewind()):
                    if imu is not None:
                        base += imu.duration
                        imu.rewind()
                        i = 0
                    continue
                break
            ts = time.time()
            if imu is not None and imu_pub is not None:
                c = imu.frame_time(i)
                b, n = imu.send_until(imu_pub, imu.frame_time(i + 1) + imu.lead_s, base)
                imu_batches, imu_samples = imu_batches + b, imu_samples + n
                ts = base + c
            if kept is not None:
                enc = _restamped(kept, sent, ts)
            else:
                assert frame is not None
                enc = encode_frame(
                    frame,
                    config.encoding,
                    jpeg_quality=config.jpeg_quality,
                    index=sent,
                    ts=ts,
                )
                passes.keep(enc)
            pub.put(enc.payload, encoding=enc.encoding, attachment=enc.attachment)
            matched = pub.has_subscribers
            if matched != heard:  # said once per change, not per frame
                if matched:
                    log.info("a subscriber matches %s: the frames are received", config.key)
                else:
                    log.warning(
                        "no subscriber matches %s%s: the frames go nowhere (is the service "
                        "running, and zenoh reachable at %s?)",
                        config.key,
                        "" if heard is None else " any more",
                        t.options.where,
                    )
                heard = matched
            unheard += not matched
            sent += 1
            i += 1
            if not source.live:
                next_due += period
                delay = next_due - time.perf_counter()
                if delay > 0:
                    stop.wait(delay)
                elif delay < -1.0:  # far behind (slow source): do not burst to catch up
                    next_due = time.perf_counter()
        seconds = time.perf_counter() - start
        return PublishReport(sent, seconds, imu_batches, imu_samples, unheard)
    finally:
        source.close()
        if own:
            t.close()
