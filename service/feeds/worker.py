"""One feed at run time: zenoh input -> decode -> engine -> encode -> zenoh output.

Three threads per feed, chained by one-slot hand-offs, so decoding, estimation and
rendering + encoding of consecutive frames overlap (OpenCV releases the GIL):

    zenoh callback -> [input mailbox, latest wins] -> ingest (decode, validate, prepare)
      -> [1-slot hand-off] -> engine (estimate: the stateful part)
      -> [1-slot hand-off] -> emit (render, encode, publish frame + meta, stats)

Ingest takes a frame from the input mailbox only when the engine has room for it, so a
slow engine makes frames go stale in the mailbox, where the newest replaces them before
any decoding (each replacement counted as a drop).

The stage split uses the engine's ``prepare`` / ``estimate`` / ``render`` when it has
them (:class:`StagedEngine`), else ``process`` runs whole in the engine thread.

A slow stage makes the stages before it wait, so latency never accumulates. Bad
payloads are rejected in ingest (counted by reason, logged rate-limited); engine or
publish failures are counted too; nothing stops the feed except ``stop()``.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from service.engine.config import BorderMode, EngineConfig
from service.engine.result import Counters, FrameResult, LockState
from service.feeds.models import FeedSpec, FeedStats, Which
from service.feeds.stats import FrameRecord, RateLimitedLog, StatsCollector
from service.quality import FeedQualityMeter
from service.transport.meta import META_ENCODING, FrameMeta
from service.transport.session import Channel, LatestSubscription, Message, Publisher, Transport
from service.transport.wire import (
    DecodedFrame,
    FrameEncoding,
    WireError,
    decode_frame,
    encode_frame,
)

log = logging.getLogger(__name__)

POLL_S = 0.2
"""How often idle threads check for stop, seconds."""
SNAPSHOT_JPEG_QUALITY = 85
MPVD_EMA = 0.05
"""Weight of the newest frame in the running mpvd of the meta (about 20 frames)."""


class Engine(Protocol):
    """What a feed needs from ``service.engine.Stabilizer``."""

    def process(self, frame: NDArray[np.uint8], render: bool = True) -> FrameResult: ...

    def reset_reference(self) -> None: ...

    def reconfigure(self, config: EngineConfig) -> None: ...

    @property
    def counters(self) -> Counters: ...

    @property
    def reference_index(self) -> int | None: ...


@runtime_checkable
class StagedEngine(Engine, Protocol):
    """An engine whose stages can run on different threads (``Stabilizer`` is one):
    ``prepare`` is pure, ``estimate`` carries the state, ``render`` only the border's."""

    def prepare(self, frame: NDArray[np.uint8]) -> Any: ...

    def estimate(self, frame: NDArray[np.uint8], prepared: Any = None) -> FrameResult: ...

    def render(self, frame: NDArray[np.uint8], res: FrameResult) -> FrameResult: ...


EngineFactory = Callable[[EngineConfig], Engine]


def default_engine_factory(config: EngineConfig) -> Engine:
    """A ``service.engine.Stabilizer`` (imported here, on first use)."""
    from service.engine import Stabilizer

    engine: Engine = Stabilizer(config)
    return engine


@dataclass(frozen=True, slots=True)
class _Decoded:
    msg: Message
    frame: DecodedFrame
    prepared: Any  # the engine's prepare() of the frame, or None
    prepare_ms: float
    small: NDArray[np.uint8]  # (h, w) uint8 grey, for the quality meter


@dataclass(frozen=True, slots=True)
class _Processed:
    msg: Message
    frame: DecodedFrame
    result: FrameResult  # output None when the emit thread still has to render
    engine_ms: float
    reset_quality: bool
    reference_index: int | None
    small: NDArray[np.uint8]


class _Latest:
    """The newest raw and stabilized frame, JPEG-encoded only when asked for."""

    def __init__(self) -> None:
        self.raw_jpeg: bytes | None = None
        self.raw_image: NDArray[np.uint8] | None = None
        self.stab_jpeg: bytes | None = None
        self.stab_image: NDArray[np.uint8] | None = None
        self.pending: tuple[NDArray[np.uint8], FrameResult] | None = None  # not rendered yet


class FeedWorker:
    """Runs one feed. Thread-safe public methods; ``start`` once, ``stop`` once."""

    def __init__(
        self,
        spec: FeedSpec,
        transport: Transport,
        engine_factory: EngineFactory = default_engine_factory,
        *,
        stats: StatsCollector | None = None,
    ) -> None:
        self._spec = spec
        self._transport = transport
        self._engine = engine_factory(spec.engine)
        self._staged = self._engine if isinstance(self._engine, StagedEngine) else None
        self._stats = stats or StatsCollector()
        self._quality = FeedQualityMeter()
        self._stop = threading.Event()
        self._ctl = threading.Lock()  # spec, pending control, subscription/publisher swaps
        self._pending_config: EngineConfig | None = None
        self._pending_reset = False
        self._sub: LatestSubscription | None = None
        self._frame_pub: Publisher | None = None
        self._meta_pub: Publisher | None = None
        self._base_received = 0
        self._base_dropped = 0
        # ingest decodes only when the engine has room for the result (a semaphore of 1),
        # so stale frames are dropped before decoding and no decode is wasted
        self._room = threading.Semaphore(1)
        self._decoded: queue.Queue[_Decoded] = queue.Queue()
        self._handoff: queue.Queue[_Processed] = queue.Queue(maxsize=1)
        self._threads: list[threading.Thread] = []
        self._latest = _Latest()
        self._version = 0
        self._version_cond = threading.Condition()
        self._processed = 0
        self._mpvd_running: float | None = None
        self._size: tuple[int, int] | None = None
        self._size_changes = 0
        self._engine_errors = 0
        self._publish_errors = 0
        self._encode_errors = 0
        self._last_error: str | None = None
        self._reject_log = RateLimitedLog()
        self._error_log = RateLimitedLog()

    # ---- lifecycle -------------------------------------------------------------------
    @property
    def spec(self) -> FeedSpec:
        return self._spec

    def start(self) -> None:
        """Declare the publishers and the input subscription, start the threads.

        Raises TransportError (nothing stays declared then)."""
        try:
            self._declare_outputs(self._spec)
            self._sub = self._transport.subscribe_latest(self._spec.resolved_input_key)
        except BaseException:
            self.stop()
            raise
        for name, target in (
            ("ingest", self._ingest_loop),
            ("engine", self._engine_loop),
            ("emit", self._emit_loop),
        ):
            thread = threading.Thread(
                target=target, name=f"feed-{self._spec.id}-{name}", daemon=True
            )
            thread.start()
            self._threads.append(thread)

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the threads and undeclare everything (idempotent)."""
        self._stop.set()
        with self._ctl:
            sub, self._sub = self._sub, None
        if sub is not None:
            sub.close()
        for thread in self._threads:
            thread.join(timeout)
        with self._ctl:
            pubs, self._frame_pub, self._meta_pub = (self._frame_pub, self._meta_pub), None, None
        for pub in pubs:
            if pub is not None:
                pub.close()
        with self._version_cond:
            self._version_cond.notify_all()

    @property
    def alive(self) -> bool:
        """All three threads run (False before ``start`` and after ``stop``)."""
        return len(self._threads) == 3 and all(t.is_alive() for t in self._threads)

    # ---- control (any thread) --------------------------------------------------------
    def update(self, spec: FeedSpec) -> None:
        """Apply a new definition without a restart: engine config at the next frame,
        a new input key by re-subscribing, a new output prefix by re-declaring."""
        with self._ctl:
            old, self._spec = self._spec, spec
            if spec.engine != old.engine:
                self._pending_config = spec.engine
        if spec.resolved_input_key != old.resolved_input_key and not self._stop.is_set():
            new_sub = self._transport.subscribe_latest(spec.resolved_input_key)
            with self._ctl:
                old_sub, self._sub = self._sub, new_sub
                if old_sub is not None:
                    self._base_received += old_sub.received
                    self._base_dropped += old_sub.dropped
            if old_sub is not None:
                old_sub.close()
        if spec.resolved_output_prefix != old.resolved_output_prefix:
            self._declare_outputs(spec)

    def reset_reference(self) -> None:
        """The next processed frame becomes the new reference."""
        with self._ctl:
            self._pending_reset = True

    def _declare_outputs(self, spec: FeedSpec) -> None:
        frame_pub = self._transport.publisher(spec.stabilized_key, Channel.FRAMES)
        meta_pub = self._transport.publisher(spec.meta_key, Channel.META)
        with self._ctl:
            old = (self._frame_pub, self._meta_pub)
            self._frame_pub, self._meta_pub = frame_pub, meta_pub
        for pub in old:
            if pub is not None:
                pub.close()

    # ---- threads ---------------------------------------------------------------------
    def _ingest_loop(self) -> None:
        while not self._stop.is_set():
            if not self._room.acquire(timeout=POLL_S):
                continue
            handed_over = False
            try:
                handed_over = self._ingest_one()
            finally:
                if not handed_over:
                    self._room.release()

    def _ingest_one(self) -> bool:
        """Take the newest input, decode and prepare it; True when handed to the engine."""
        sub = self._sub
        if sub is None:
            self._stop.wait(POLL_S)
            return False
        msg = sub.take(POLL_S)
        if msg is None:
            return False
        try:
            frame = decode_frame(msg.payload, msg.encoding, msg.attachment)
        except WireError as exc:
            self._reject(exc)
            return False
        prepared, prepare_ms = None, 0.0
        if self._staged is not None:
            t0 = time.perf_counter()
            try:
                prepared = self._staged.prepare(frame.image)
            except Exception:  # estimate() prepares again and reports properly
                prepared = None
            prepare_ms = (time.perf_counter() - t0) * 1e3
        # the engine's processing image is already grey and small: reuse it
        gray = getattr(prepared, "gray", None)
        small = self._quality.small_gray(gray if gray is not None else frame.image)
        self._decoded.put(_Decoded(msg, frame, prepared, prepare_ms, small))
        return True

    def _reject(self, exc: WireError) -> None:
        self._stats.reject(exc.reason.value)
        self._last_error = str(exc)
        ok, suppressed = self._reject_log.allow()
        if ok:
            more = f" ({suppressed} more since the last report)" if suppressed else ""
            log.warning("feed %s: rejected a frame: %s%s", self._spec.id, exc, more)

    def _engine_loop(self) -> None:
        while not self._stop.is_set():
            try:
                item = self._decoded.get(timeout=POLL_S)
            except queue.Empty:
                continue
            self._room.release()  # ingest may decode the next frame meanwhile
            with self._ctl:
                config, self._pending_config = self._pending_config, None
                reset, self._pending_reset = self._pending_reset, False
            size = (item.frame.width, item.frame.height)
            size_changed = self._size is not None and size != self._size
            if size_changed:
                self._size_changes += 1
                log.info("feed %s: frame size %s -> %s", self._spec.id, self._size, size)
            self._size = size
            t0 = time.perf_counter()
            try:
                if config is not None:
                    self._engine.reconfigure(config)
                if reset:
                    self._engine.reset_reference()
                if self._staged is not None:  # rendered by the emit thread
                    result = self._staged.estimate(item.frame.image, item.prepared)
                else:
                    result = self._engine.process(item.frame.image, render=True)
            except Exception as exc:  # the engine should never raise; a bug must not kill us
                self._engine_errors += 1
                self._fail(f"engine error: {exc!r}")
                continue
            processed = _Processed(
                msg=item.msg,
                frame=item.frame,
                result=result,
                engine_ms=item.prepare_ms + (time.perf_counter() - t0) * 1e3,
                reset_quality=size_changed or reset or result.reference_reset,
                reference_index=_ref_index(self._engine),
                small=item.small,
            )
            while not self._stop.is_set():
                try:
                    self._handoff.put(processed, timeout=POLL_S)
                    break
                except queue.Full:
                    continue

    def _fail(self, message: str) -> None:
        self._last_error = message
        ok, suppressed = self._error_log.allow()
        if ok:
            more = f" ({suppressed} more since the last report)" if suppressed else ""
            log.error("feed %s: %s%s", self._spec.id, message, more)

    def _emit_loop(self) -> None:
        while not self._stop.is_set():
            try:
                item = self._handoff.get(timeout=POLL_S)
            except queue.Empty:
                continue
            try:
                self._emit(item)
            except Exception as exc:  # defensive: never let one frame stop the feed
                self._publish_errors += 1
                self._fail(f"emit error: {exc!r}")

    def _emit(self, item: _Processed) -> None:
        spec = self._spec
        res, frame, msg = item.result, item.frame, item.msg
        engine_ms = item.engine_ms
        frame_pub = self._frame_pub
        watched = spec.output.publish_frames and frame_pub is not None and frame_pub.has_subscribers
        # Nobody subscribes to the frames: skip render + encode (the costliest stages after
        # decoding) and render only if a snapshot is asked for. KEEP borders render every
        # frame: each output is drawn over the previous one.
        lazy = (
            not watched
            and res.output is None
            and self._staged is not None
            and spec.engine.border is not BorderMode.KEEP
        )
        if res.output is None and self._staged is not None and not lazy:
            t0 = time.perf_counter()
            try:
                res = self._staged.render(frame.image, res)
            except Exception as exc:  # never expected; publish the input rather than nothing
                self._engine_errors += 1
                self._fail(f"render error: {exc!r}")
            engine_ms += (time.perf_counter() - t0) * 1e3
        output = res.output if res.output is not None else frame.image
        index = self._processed
        source_ts = frame.header.ts
        out_ts = source_ts if source_ts is not None else msg.received
        stab_jpeg: bytes | None = None
        if watched:
            try:
                encoded = encode_frame(
                    output,
                    spec.output.encoding,
                    jpeg_quality=spec.output.jpeg_quality,
                    index=index,
                    ts=out_ts,
                )
            except ValueError as exc:  # e.g. i420 output of an odd-sized frame: meta still goes
                self._encode_errors += 1
                self._fail(f"cannot encode the output as {spec.output.encoding.value}: {exc}")
            else:
                if spec.output.encoding is FrameEncoding.JPEG:
                    stab_jpeg = encoded.payload
                self._put(True, encoded.payload, encoded.encoding, encoded.attachment)
        latency_ms = (time.perf_counter() - msg.received_mono) * 1e3

        if item.reset_quality:
            self._quality.reset()
            self._mpvd_running = None
        mpvd, fd = self._quality.update(item.small, res.warp, (frame.width, frame.height))
        if mpvd is not None:
            prev = self._mpvd_running
            self._mpvd_running = mpvd if prev is None else prev + MPVD_EMA * (mpvd - prev)
        correction = float(np.mean(np.linalg.norm(res.corners, axis=1)))
        meta = FrameMeta(
            feed=spec.id,
            index=index,
            source_index=frame.header.index,
            source_ts=source_ts,
            received_ts=msg.received,
            width=frame.width,
            height=frame.height,
            warp=res.warp.tolist(),
            corners=res.corners.tolist(),
            correction_px=correction,
            lock=res.lock.value,
            registration_ok=res.registration_ok,
            reference_reset=res.reference_reset,
            reference_index=item.reference_index,
            short_tracked=res.short_tracked,
            short_inliers=res.short_inliers,
            reg_tracked=res.reg_tracked,
            reg_inliers=res.reg_inliers,
            engine_ms=engine_ms,
            latency_ms=latency_ms,
            mpvd=self._mpvd_running,
        )
        # State first, meta last: whoever receives the meta finds stats and snapshot current.

        with self._version_cond:
            latest = _Latest()
            if frame.encoding is FrameEncoding.JPEG:
                latest.raw_jpeg = msg.payload
            else:
                latest.raw_image = frame.image
            if stab_jpeg is not None:
                latest.stab_jpeg = stab_jpeg
            elif lazy:
                latest.pending = (frame.image, res)
            else:  # engine outputs are fresh arrays (never reused), safe to keep
                latest.stab_image = output
            self._latest = latest
            self._processed += 1
            self._version += 1
            self._version_cond.notify_all()
        self._stats.record(
            FrameRecord(
                t=time.time(),
                index=index,
                latency_ms=latency_ms,
                engine_ms=engine_ms,
                correction_px=correction,
                lock=res.lock,
                short_inliers=res.short_inliers,
                reg_inliers=res.reg_inliers,
                mpvd=mpvd,
                fd=fd,
            )
        )
        self._put(False, meta.to_json_bytes(), META_ENCODING, None)

    def _put(self, frames: bool, payload: bytes, encoding: str, attachment: bytes | None) -> None:
        with self._ctl:
            pub = self._frame_pub if frames else self._meta_pub
            if pub is None:
                return
            try:
                pub.put(payload, encoding=encoding, attachment=attachment)
            except Exception as exc:  # zenoh errors (e.g. session closing): count and go on
                self._publish_errors += 1
                self._fail(f"publish on {pub.key} failed: {exc!r}")

    # ---- observation (any thread) ----------------------------------------------------
    @property
    def frame_version(self) -> int:
        return self._version

    def wait_frame_version(self, after: int, timeout: float) -> int:
        """Block until ``frame_version > after`` or ``timeout`` s; returns the version."""
        deadline = time.monotonic() + timeout
        with self._version_cond:
            while self._version <= after and not self._stop.is_set():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._version_cond.wait(remaining)
            return self._version

    def snapshot_jpeg(self, which: Which = "stabilized") -> bytes | None:
        """The newest frame as JPEG, or None before the first frame."""
        with self._version_cond:
            latest = self._latest
        if which == "raw":
            if latest.raw_jpeg is None and latest.raw_image is not None:
                latest.raw_jpeg = _jpeg(latest.raw_image)
            return latest.raw_jpeg
        if latest.stab_image is None and latest.pending is not None and self._staged is not None:
            image, res = latest.pending
            try:  # BLACK / REPLICATE warpers are stateless: safe beside the emit thread
                latest.stab_image = self._staged.render(image, res).output
            except Exception as exc:
                self._fail(f"snapshot render error: {exc!r}")
        if latest.stab_jpeg is None and latest.stab_image is not None:
            latest.stab_jpeg = _jpeg(latest.stab_image)
        return latest.stab_jpeg

    def history(self, since: float | None = None) -> list[dict[str, Any]]:
        return self._stats.history(since)

    def stats(self) -> FeedStats:
        summary = self._stats.summary()
        with self._ctl:
            sub = self._sub
            received = self._base_received + (sub.received if sub else 0)
            dropped = self._base_dropped + (sub.dropped if sub else 0)
        engine_counters = self._engine.counters
        counters: dict[str, int] = {k: int(v) for k, v in asdict(engine_counters).items()}
        counters.update(
            input_size_changes=self._size_changes,
            engine_errors=self._engine_errors,
            publish_errors=self._publish_errors,
            encode_errors=self._encode_errors,
        )
        counters.update({f"rejected_{k}": v for k, v in summary.rejections.items()})
        size = self._size
        lock: LockState | None = summary.lock
        return FeedStats(
            id=self._spec.id,
            lock=lock,
            frames_received=received,
            frames_processed=summary.processed,
            frames_dropped=dropped,
            frames_rejected=summary.rejected,
            fps=summary.fps,
            latency_ms_p50=summary.latency_ms_p50,
            latency_ms_p99=summary.latency_ms_p99,
            mean_correction_px=summary.mean_correction_px,
            fd=summary.fd,
            mpvd=summary.mpvd,
            reference_index=_ref_index(self._engine),
            reference_resets=int(engine_counters.reference_resets),
            width=None if size is None else size[0],
            height=None if size is None else size[1],
            last_error=self._last_error,
            counters=counters,
        )


def _ref_index(engine: Engine) -> int | None:
    """The engine's reference frame index, None before it has one (the engine says -1)."""
    ref = engine.reference_index
    return None if ref is None or ref < 0 else int(ref)


def _jpeg(image: NDArray[np.uint8]) -> bytes:
    return encode_frame(image, FrameEncoding.JPEG, jpeg_quality=SNAPSHOT_JPEG_QUALITY).payload
