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
publish failures are counted too (:mod:`service.feeds.faults`); nothing stops the feed
except ``stop()``. The newest frames for snapshots live in :mod:`service.feeds.snapshot`,
the meta is :func:`service.feeds.meta.build_meta`.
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
from service.feeds.faults import FeedFaults
from service.feeds.meta import build_meta, correction_px
from service.feeds.models import FeedSpec, FeedStats, Which
from service.feeds.snapshot import Snapshots
from service.feeds.stats import FrameRecord, StatsCollector
from service.quality import FeedQualityMeter
from service.transport.meta import META_ENCODING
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
        self._snapshots = Snapshots(self._staged.render if self._staged is not None else None)
        self._faults = FeedFaults(spec.id)
        self._processed = 0
        self._mpvd_running: float | None = None
        self._size: tuple[int, int] | None = None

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
        self._snapshots.close()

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
        self._faults.rejected(str(exc))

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
                self._faults.size_changed(self._size, size)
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
                self._faults.error("engine_errors", f"engine error: {exc!r}")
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

    def _emit_loop(self) -> None:
        while not self._stop.is_set():
            try:
                item = self._handoff.get(timeout=POLL_S)
            except queue.Empty:
                continue
            try:
                self._emit(item)
            except Exception as exc:  # defensive: never let one frame stop the feed
                self._faults.error("publish_errors", f"emit error: {exc!r}")

    def _emit(self, item: _Processed) -> None:
        """Render (when watched), encode and publish the frame, measure, update snapshot
        and stats, publish the meta. State first, meta last: whoever receives the meta
        finds stats and snapshot current."""
        spec = self._spec
        frame, msg = item.frame, item.msg
        frame_pub = self._frame_pub
        watched = spec.output.publish_frames and frame_pub is not None and frame_pub.has_subscribers
        # Nobody subscribes to the frames: skip render + encode (the costliest stages after
        # decoding) and render only if a snapshot is asked for. KEEP borders render every
        # frame: each output is drawn over the previous one.
        lazy = (
            not watched
            and item.result.output is None
            and self._staged is not None
            and spec.engine.border is not BorderMode.KEEP
        )
        res, render_ms = (item.result, 0.0) if lazy else self._render(item)
        engine_ms = item.engine_ms + render_ms
        output = res.output if res.output is not None else frame.image
        index = self._processed
        stab_jpeg = self._publish_output(output, index, frame, msg) if watched else None
        latency_ms = (time.perf_counter() - msg.received_mono) * 1e3
        mpvd, fd = self._measure(item, res)
        meta = build_meta(
            feed=spec.id,
            index=index,
            result=res,
            frame=frame,
            message=msg,
            reference_index=item.reference_index,
            engine_ms=engine_ms,
            latency_ms=latency_ms,
            mpvd=self._mpvd_running,
        )
        raw_jpeg = msg.payload if frame.encoding is FrameEncoding.JPEG else None
        self._snapshots.update(
            raw_jpeg=raw_jpeg,
            raw_image=None if raw_jpeg is not None else frame.image,
            stab_jpeg=stab_jpeg,
            # engine outputs are fresh arrays (never reused), safe to keep
            stab_image=None if stab_jpeg is not None or lazy else output,
            pending=(frame.image, res) if lazy else None,
        )
        self._processed += 1
        self._stats.record(
            FrameRecord(
                t=time.time(),
                index=index,
                latency_ms=latency_ms,
                engine_ms=engine_ms,
                correction_px=correction_px(res),
                lock=res.lock,
                short_inliers=res.short_inliers,
                reg_inliers=res.reg_inliers,
                mpvd=mpvd,
                fd=fd,
            )
        )
        self._put(False, meta.to_json_bytes(), META_ENCODING, None)

    def _render(self, item: _Processed) -> tuple[FrameResult, float]:
        """The result with its output rendered (staged engines render here), and the ms."""
        res = item.result
        if res.output is not None or self._staged is None:
            return res, 0.0
        t0 = time.perf_counter()
        try:
            res = self._staged.render(item.frame.image, res)
        except Exception as exc:  # never expected; publish the input rather than nothing
            self._faults.error("engine_errors", f"render error: {exc!r}")
        return res, (time.perf_counter() - t0) * 1e3

    def _publish_output(
        self, output: NDArray[np.uint8], index: int, frame: DecodedFrame, msg: Message
    ) -> bytes | None:
        """Encode and put the stabilized frame; its JPEG bytes when the output is JPEG."""
        out = self._spec.output
        source_ts = frame.header.ts
        try:
            encoded = encode_frame(
                output,
                out.encoding,
                jpeg_quality=out.jpeg_quality,
                index=index,
                ts=source_ts if source_ts is not None else msg.received,
            )
        except ValueError as exc:  # e.g. i420 output of an odd-sized frame: meta still goes
            self._faults.error(
                "encode_errors", f"cannot encode the output as {out.encoding.value}: {exc}"
            )
            return None
        self._put(True, encoded.payload, encoded.encoding, encoded.attachment)
        return encoded.payload if out.encoding is FrameEncoding.JPEG else None

    def _measure(self, item: _Processed, res: FrameResult) -> tuple[float | None, float | None]:
        """Online mpvd / fd of this frame (each None when not measured); keeps the running
        mpvd of the meta."""
        if item.reset_quality:
            self._quality.reset()
            self._mpvd_running = None
        mpvd, fd = self._quality.update(item.small, res.warp, (item.frame.width, item.frame.height))
        if mpvd is not None:
            prev = self._mpvd_running
            self._mpvd_running = mpvd if prev is None else prev + MPVD_EMA * (mpvd - prev)
        return mpvd, fd

    def _put(self, frames: bool, payload: bytes, encoding: str, attachment: bytes | None) -> None:
        with self._ctl:
            pub = self._frame_pub if frames else self._meta_pub
            if pub is None:
                return
            try:
                pub.put(payload, encoding=encoding, attachment=attachment)
            except Exception as exc:  # zenoh errors (e.g. session closing): count and go on
                self._faults.error("publish_errors", f"publish on {pub.key} failed: {exc!r}")

    # ---- observation (any thread) ----------------------------------------------------
    @property
    def frame_version(self) -> int:
        return self._snapshots.version

    def wait_frame_version(self, after: int, timeout: float) -> int:
        """Block until ``frame_version > after`` or ``timeout`` s; returns the version."""
        return self._snapshots.wait(after, timeout)

    def snapshot_jpeg(self, which: Which = "stabilized") -> bytes | None:
        """The newest frame as JPEG, or None before the first frame."""
        try:
            return self._snapshots.jpeg(which)
        except Exception as exc:
            self._faults.error("engine_errors", f"snapshot render error: {exc!r}")
            return None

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
        counters.update(self._faults.counters.as_dict())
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
            last_error=self._faults.last_error,
            counters=counters,
        )


def _ref_index(engine: Engine) -> int | None:
    """The engine's reference frame index, None before it has one (the engine says -1)."""
    ref = engine.reference_index
    return None if ref is None or ref < 0 else int(ref)
