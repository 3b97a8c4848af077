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

Unwatched feeds (nobody subscribes to the stabilized frames; docs/WIRE.md): ingest decodes
JPEG inputs as grey, and emit neither renders nor encodes; snapshots render on request.

A slow stage makes the stages before it wait, so latency never accumulates. Bad
payloads are rejected in ingest (counted by reason, logged rate-limited); engine or
publish failures are counted too (:mod:`service.feeds.faults`); nothing stops the feed
except ``stop()``.

Supervision: each stage runs under :meth:`FeedWorker._run_stage`, which catches whatever
escapes the stage's own handlers, counts it (``stage_crashes``), and restarts the stage
after a short back-off; a stage thread that dies anyway is restarted by
:meth:`FeedWorker.supervise` (called by the manager's watchdog; ``stage_restarts``). A feed
whose stages crash more than ``CRASH_BUDGET`` times in ``CRASH_WINDOW_S``, or whose stage
is stuck on one frame for ``STUCK_AFTER_S``, is *failed*: stats, health and metrics say
so, with the reason, and control calls on it raise :class:`FeedUnavailableError`.

CPU: every frame holds a token of the process-wide :class:`FrameGovernor` from the
moment ingest takes it until it is published or rejected (fair FIFO sharing between
feeds), and the stage threads run at a lower OS priority (``nice``) than the API's.

Size changes: a frame of another size than the current one is rejected (``size_change``)
until ``FeedSpec.input.size_change_frames`` consecutive frames have the new size; from that
frame on the engine takes the new size (``Stabilizer``: the same view at another
resolution keeps the reference, any other restarts it, ``reference_reset: true``).

IMU: an engine that takes IMU samples (:class:`~service.feeds.imu.InertialEngine`, e.g.
``Stabilizer``) gets a subscription on ``FeedSpec.resolved_imu_key``; batches are decoded
on the zenoh thread and handed to the engine by the engine thread right before each frame
(:mod:`service.feeds.imu`), and every frame's ``ts`` goes to ``estimate``. A feed that
receives no IMU message runs exactly as without the subscription.

The newest frames for snapshots live in :mod:`service.feeds.snapshot`, the meta is
:func:`service.feeds.meta.build_meta`.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from service.engine.config import BorderMode, EngineConfig
from service.engine.result import Counters, FrameResult, LockState
from service.feeds.faults import FeedFaults
from service.feeds.governor import FrameGovernor, Token
from service.feeds.imu import FeedImu, InertialEngine
from service.feeds.meta import build_meta, calibration_report, correction_px
from service.feeds.models import (
    FeedLock,
    FeedSpec,
    FeedState,
    FeedStats,
    FeedUnavailableError,
    Which,
)
from service.feeds.snapshot import Snapshots
from service.feeds.stats import FrameRecord, StatsCollector
from service.gyro.imu import ImuBuffer
from service.quality import FeedQualityMeter
from service.transport.meta import META_ENCODING
from service.transport.session import (
    Channel,
    LatestSubscription,
    Message,
    Publisher,
    Subscription,
    Transport,
)
from service.transport.wire import (
    DecodedFrame,
    FrameEncoding,
    RejectReason,
    WireError,
    decode_frame,
    encode_frame,
)

log = logging.getLogger(__name__)

TIME_ORIGIN_KEY = "feed_time_origin"
"""The key of an exported engine state that carries the feed-local time origin (the
engine's own part is ``version`` and ``attrs``)."""

POLL_S = 0.2
"""How often idle threads check for stop, seconds."""
MPVD_EMA = 0.05
"""Weight of the newest frame in the running mpvd of the meta (about 20 frames)."""
CRASH_BUDGET = 5
"""Stage crashes tolerated within ``CRASH_WINDOW_S`` before the feed is failed."""
CRASH_WINDOW_S = 60.0
CRASH_BACKOFF_S = (0.05, 0.2, 0.5, 1.0, 2.0)
"""Wait before restarting a crashed stage, by consecutive crash."""
STUCK_AFTER_S = 60.0
"""A stage busy on one frame this long is stuck: the feed is failed."""
STAGES = ("ingest", "engine", "emit")
FEED_NICE = 10
"""OS priority increment of the stage threads (the API threads keep 0)."""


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
    token: Token | None
    gray: bool = False  # a JPEG decoded as luma only: nobody was watching its output
    source: LatestSubscription | None = None  # the subscription it came from ...
    arrivals: int = 0  # ... and how many frames had arrived there when it was taken

    def newer_waiting(self) -> bool:
        """Has a newer frame arrived since this one was taken (the feed is behind)?"""
        return self.source is not None and self.source.received > self.arrivals


@dataclass(frozen=True, slots=True)
class _Processed:
    msg: Message
    frame: DecodedFrame
    result: FrameResult  # output None when the emit thread still has to render
    engine_ms: float
    reset_quality: bool
    reference_index: int | None
    small: NDArray[np.uint8]
    token: Token | None
    gyro: bool = False  # the IMU covered this frame
    gray: bool = False  # see _Decoded.gray


def _release(token: Token | None) -> None:
    if token is not None:
        token.release()


def lower_thread_priority(increment: int) -> None:
    """Raise the calling thread's nice value by ``increment`` (Linux: per thread; a no-op
    where the OS has no per-thread priority or refuses)."""
    if increment <= 0 or not hasattr(os, "setpriority"):
        return
    try:
        tid = threading.get_native_id()
        current = os.getpriority(os.PRIO_PROCESS, tid)
        os.setpriority(os.PRIO_PROCESS, tid, min(19, current + increment))
    except OSError:
        log.debug("cannot lower the priority of %s", threading.current_thread().name)


class FeedWorker:
    """Runs one feed. Thread-safe public methods; ``start`` once, ``stop`` once."""

    def __init__(
        self,
        spec: FeedSpec,
        transport: Transport,
        engine_factory: EngineFactory = default_engine_factory,
        *,
        stats: StatsCollector | None = None,
        governor: FrameGovernor | None = None,
        nice: int = FEED_NICE,
        owner: str | None = None,
    ) -> None:
        self._spec = spec
        self._owner = owner  # the cluster worker running this feed (meta, stats)
        self._engine_lock = threading.Lock()  # the engine thread vs. export_engine_state
        self._governor = governor
        self._nice = nice
        self._transport = transport
        self._engine = engine_factory(spec.engine)
        self._staged = self._engine if isinstance(self._engine, StagedEngine) else None
        engine = self._engine
        self._inertial: InertialEngine | None = (
            engine if isinstance(engine, InertialEngine) and self._staged is not None else None
        )
        self._imu = FeedImu(spec.id)
        self._imu_sub: Subscription | None = None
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
        self._threads: dict[str, threading.Thread] = {}
        self._busy_since: dict[str, float | None] = dict.fromkeys(STAGES)
        self._crashes: deque[float] = deque()
        self._failed: str | None = None
        self._candidate: tuple[int, int] | None = None  # size-change rule: the new size
        self._candidate_count = 0
        self._accepted: tuple[int, int] | None = None  # the size ingest accepts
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
            if self._inertial is not None:
                self._imu_sub = self._transport.subscribe(
                    self._spec.resolved_imu_key, self._imu.on_message
                )
        except BaseException:
            self.stop()
            raise
        for name in STAGES:
            self._start_stage(name)

    def _loop(self, name: str) -> Callable[[], None]:
        loops = {"ingest": self._ingest_loop, "engine": self._engine_loop, "emit": self._emit_loop}
        return loops[name]

    def _start_stage(self, name: str) -> None:
        thread = threading.Thread(
            target=self._run_stage, args=(name,), name=f"feed-{self._spec.id}-{name}", daemon=True
        )
        self._threads[name] = thread
        thread.start()

    def _run_stage(self, name: str) -> None:
        """Run stage ``name`` until stop; restart it after whatever escapes it."""
        lower_thread_priority(self._nice)
        loop = self._loop(name)
        consecutive = 0
        while not self._stop.is_set() and self._failed is None:
            try:
                loop()
                return  # the loops return only once stop is set
            except Exception as exc:
                self._busy_since[name] = None
                self._faults.stage_crashed(name, exc)
                if self._over_crash_budget():
                    self._fail(f"{name} stage crashed {CRASH_BUDGET + 1} times: {exc!r}")
                    return
                self._stop.wait(CRASH_BACKOFF_S[min(consecutive, len(CRASH_BACKOFF_S) - 1)])
                consecutive += 1

    def _over_crash_budget(self) -> bool:
        now = time.monotonic()
        with self._ctl:
            self._crashes.append(now)
            while self._crashes and self._crashes[0] < now - CRASH_WINDOW_S:
                self._crashes.popleft()
            return len(self._crashes) > CRASH_BUDGET

    def _fail(self, reason: str) -> None:
        """Mark the feed failed (it stays listed, reports the reason, refuses control)."""
        with self._ctl:
            if self._failed is not None:
                return
            self._failed = reason
        self._faults.failed(reason)

    def supervise(self, now: float | None = None) -> None:
        """Restart stage threads that died, fail a feed whose stage is stuck (the
        manager's watchdog calls this about once a second)."""
        if self._stop.is_set() or self._failed is not None or not self._threads:
            return
        now = time.monotonic() if now is None else now
        for name in STAGES:
            busy = self._busy_since[name]
            if busy is not None and now - busy > STUCK_AFTER_S:
                self._fail(f"{name} stage stuck on one frame for {now - busy:.0f} s")
                return
            thread = self._threads.get(name)
            if thread is not None and not thread.is_alive() and not self._stop.is_set():
                self._busy_since[name] = None
                self._faults.stage_restarted(name)
                if self._over_crash_budget():
                    self._fail(f"{name} stage thread died {CRASH_BUDGET + 1} times")
                    return
                self._start_stage(name)

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the threads and undeclare everything (idempotent)."""
        self._stop.set()
        with self._ctl:
            sub, self._sub = self._sub, None
            imu_sub, self._imu_sub = self._imu_sub, None
        for s in (sub, imu_sub):
            if s is not None:
                s.close()
        for thread in list(self._threads.values()):
            if thread is not threading.current_thread():
                thread.join(timeout)
        self._release_queued()
        with self._ctl:
            pubs, self._frame_pub, self._meta_pub = (self._frame_pub, self._meta_pub), None, None
        for pub in pubs:
            if pub is not None:
                pub.close()
        self._snapshots.close()

    def _release_queued(self) -> None:
        """Give back the tokens of frames still queued between stages (at stop)."""
        for q in (self._decoded, self._handoff):
            with q.mutex:  # not get_nowait(): stop must work whatever state the feed is in
                items = list(q.queue)
                q.queue.clear()
            for item in items:
                _release(item.token)

    @property
    def alive(self) -> bool:
        """Not failed and all three threads run (False before ``start``, after ``stop``)."""
        return (
            self._failed is None
            and len(self._threads) == 3
            and all(t.is_alive() for t in self._threads.values())
        )

    @property
    def failed(self) -> str | None:
        """Why the feed cannot run, or None."""
        return self._failed

    def _check_available(self) -> None:
        if self._failed is not None:
            raise FeedUnavailableError(f"feed {self._spec.id!r} has failed: {self._failed}")

    # ---- control (any thread) --------------------------------------------------------
    def update(self, spec: FeedSpec) -> None:
        """Apply a new definition without a restart: engine config at the next frame,
        a new input key by re-subscribing, a new output prefix by re-declaring.
        Raises FeedUnavailableError when the feed has failed."""
        self._check_available()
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
        if (
            self._inertial is not None
            and spec.resolved_imu_key != old.resolved_imu_key
            and not self._stop.is_set()
        ):
            new_imu = self._transport.subscribe(spec.resolved_imu_key, self._imu.on_message)
            with self._ctl:
                old_imu, self._imu_sub = self._imu_sub, new_imu
            if old_imu is not None:
                old_imu.close()
        if spec.resolved_output_prefix != old.resolved_output_prefix:
            self._declare_outputs(spec)

    def reset_reference(self) -> None:
        """The next processed frame becomes the new reference (FeedUnavailableError when
        the feed has failed)."""
        self._check_available()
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
            except Exception as exc:  # a bug here must not stop the feed: count, go on
                self._faults.error("ingest_errors", f"ingest error: {exc!r}")
            finally:
                self._busy_since["ingest"] = None
                if not handed_over:
                    self._room.release()

    def _ingest_one(self) -> bool:
        """Take the newest input, decode and prepare it; True when handed to the engine.

        A governor token is taken *before* the frame (once one waits), so the frame
        processed is the newest even when the feed had to wait for its turn."""
        sub = self._sub
        if sub is None:
            self._stop.wait(POLL_S)
            return False
        if not sub.wait(POLL_S):
            return False
        token = None
        if self._governor is not None:
            token = self._governor.acquire(POLL_S)
            if token is None:
                return False
        handed_over = False
        try:
            handed_over = self._decode_one(sub, token)
        finally:
            if not handed_over:
                _release(token)
        return handed_over

    def _decode_one(self, sub: LatestSubscription, token: Token | None) -> bool:
        msg = sub.take(0)
        if msg is None:
            return False
        arrivals = sub.received
        self._busy_since["ingest"] = time.monotonic()
        policy = self._spec.input
        luma = self._gray_input()
        try:
            frame = decode_frame(
                msg.payload, msg.encoding, msg.attachment, policy.limits, gray=luma
            )
            self._size_rule((frame.width, frame.height), policy.size_change_frames)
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
        luma = luma and frame.encoding is FrameEncoding.JPEG
        self._decoded.put(
            _Decoded(msg, frame, prepared, prepare_ms, small, token, luma, sub, arrivals)
        )
        return True

    def _watched(self) -> bool:
        """Does anybody subscribe to this feed's stabilized frames?"""
        pub = self._frame_pub
        return self._spec.output.publish_frames and pub is not None and pub.has_subscribers

    def _renders_on_request(self) -> bool:
        """Can an unwatched output wait until a snapshot asks for it? Only a staged engine
        renders apart from estimating, and KEEP borders draw every output over the
        previous one, so they render every frame."""
        return self._staged is not None and self._spec.engine.border is not BorderMode.KEEP

    def _gray_input(self) -> bool:
        """May ingest decode the next JPEG as grey? When nothing will render it in colour:
        the engine estimates on grey anyway, and the unwatched output is rendered only on
        request (from the JPEG decoded in colour then; the emit thread decodes it again
        in colour for a viewer who subscribes in between)."""
        return self._renders_on_request() and not self._watched()

    def _size_rule(self, size: tuple[int, int], needed: int) -> None:
        """Accept a frame of ``size``? Raises WireError(SIZE_CHANGE) while a new size has
        not persisted ``needed`` consecutive frames (ingest thread only)."""
        if self._accepted is None or size == self._accepted:
            self._accepted, self._candidate, self._candidate_count = size, None, 0
            return
        if size != self._candidate:
            self._candidate, self._candidate_count = size, 0
        self._candidate_count += 1
        if self._candidate_count < needed:
            w, h = size
            aw, ah = self._accepted
            raise WireError(
                RejectReason.SIZE_CHANGE,
                f"{w}x{h} differs from the feed's {aw}x{ah} "
                f"({self._candidate_count}/{needed} consecutive frames before it is accepted)",
            )
        self._accepted, self._candidate, self._candidate_count = size, None, 0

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
            self._busy_since["engine"] = time.monotonic()
            processed = None
            try:
                item = self._hold_for_imu(item)
                processed = self._estimate(item)
            except Exception as exc:  # the engine should never raise; a bug must not kill us
                self._faults.error("engine_errors", f"engine error: {exc!r}")
            finally:
                self._busy_since["engine"] = None
                if processed is None:
                    _release(item.token)
            if processed is None:
                continue
            while not self._stop.is_set():
                try:
                    self._handoff.put(processed, timeout=POLL_S)
                    break
                except queue.Full:
                    continue
            else:
                _release(processed.token)

    def _hold_for_imu(self, item: _Decoded) -> _Decoded:
        """An IMU feed's frame whose samples lag waits for them, up to
        ``input.imu_hold_ms`` past when the last one it reads is due (the gyro low-pass
        reads samples after the frame's last row: ``imu_lead_s``; docs/WIRE.md,
        "Samples"): without its governor token (a slot is for CPU work, not for
        waiting), which it takes again afterwards."""
        hold_s = self._spec.input.imu_hold_ms / 1e3
        if self._inertial is None or hold_s <= 0.0:
            return item
        ts = item.frame.header.ts
        with self._engine_lock:
            t = self._imu.frame_time(ts if ts is not None else item.msg.received)
            needed = self._inertial.imu_needed_until(t)
            hold_s += self._inertial.imu_lead_s()
        if needed is None or not self._imu.would_wait(needed, hold_s):
            return item
        _release(item.token)
        self._imu.wait_covered(needed, hold_s)
        token = None
        while self._governor is not None and token is None and not self._stop.is_set():
            token = self._governor.acquire(POLL_S)
        return replace(item, token=token)

    def _estimate(self, item: _Decoded) -> _Processed:
        with self._ctl:
            config, self._pending_config = self._pending_config, None
            reset, self._pending_reset = self._pending_reset, False
        size, old_size = (item.frame.width, item.frame.height), self._size
        size_changed = old_size is not None and size != old_size
        self._size = size
        t0 = time.perf_counter()
        with self._engine_lock:
            if config is not None:
                self._engine.reconfigure(config)
            if reset:
                self._engine.reset_reference()
            gyro = False
            if self._inertial is not None:  # IMU first, then the frame (rendered by emit)
                ts = item.frame.header.ts
                t = self._imu.frame_time(ts if ts is not None else item.msg.received)
                if self._imu.take_clock_reset():
                    self._inertial.reset_imu_clock()
                self._imu.drain(self._inertial)
                covered = self._engine.counters.imu_frames
                # a frame that finds a newer one waiting leaves the calibration's burst
                # pairs to frames that come in time (Stabilizer.estimate)
                behind = item.newer_waiting()
                result = self._inertial.estimate(
                    item.frame.image, item.prepared, ts=t, behind=behind
                )
                gyro = self._engine.counters.imu_frames > covered
                self._imu.in_use = gyro
            elif self._staged is not None:  # rendered by the emit thread
                result = self._staged.estimate(item.frame.image, item.prepared)
            else:
                result = self._engine.process(item.frame.image, render=True)
        if size_changed:
            self._faults.size_changed(old_size, size, kept=not result.reference_reset)
        return _Processed(
            msg=item.msg,
            frame=item.frame,
            result=result,
            engine_ms=item.prepare_ms + (time.perf_counter() - t0) * 1e3,
            reset_quality=size_changed or reset or result.reference_reset,
            reference_index=_ref_index(self._engine),
            small=item.small,
            token=item.token,
            gyro=gyro,
            gray=item.gray,
        )

    def _emit_loop(self) -> None:
        while not self._stop.is_set():
            try:
                item = self._handoff.get(timeout=POLL_S)
            except queue.Empty:
                continue
            self._busy_since["emit"] = time.monotonic()
            try:
                self._emit(item)
            except Exception as exc:  # defensive: never let one frame stop the feed
                self._faults.error("publish_errors", f"emit error: {exc!r}")
            finally:
                self._busy_since["emit"] = None
                _release(item.token)

    def _emit(self, item: _Processed) -> None:
        """Render (when watched), encode and publish the frame, measure, update snapshot
        and stats, publish the meta. State first, meta last: whoever receives the meta
        finds stats and snapshot current."""
        spec = self._spec
        msg = item.msg
        watched = self._watched()
        # Nobody subscribes to the frames: skip render + encode (the costliest stages after
        # decoding) and render only if a snapshot is asked for. KEEP borders render every
        # frame: each output is drawn over the previous one.
        lazy = not watched and item.result.output is None and self._renders_on_request()
        if item.gray and not lazy:  # a viewer subscribed after ingest: render in colour
            item = replace(item, frame=self._in_colour(item.frame, msg))
        frame = item.frame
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
            gyro=item.gyro,
            calibration=calibration_report(res.calibration),
            worker=self._owner,
        )
        raw_jpeg = msg.payload if frame.encoding is FrameEncoding.JPEG else None
        self._snapshots.update(
            raw_jpeg=raw_jpeg,
            raw_image=None if raw_jpeg is not None else frame.image,
            stab_jpeg=stab_jpeg,
            # engine outputs are fresh arrays (never reused), safe to keep
            stab_image=None if stab_jpeg is not None or lazy else output,
            # a grey-decoded input is rendered from its JPEG, decoded in colour on request
            pending=((msg.payload if item.gray else frame.image), res) if lazy else None,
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

    def _in_colour(self, frame: DecodedFrame, msg: Message) -> DecodedFrame:
        """A grey-decoded JPEG ``frame`` decoded again in colour (itself if that fails)."""
        try:
            limits = self._spec.input.limits
            return decode_frame(msg.payload, msg.encoding, msg.attachment, limits)
        except WireError as exc:  # it decoded a moment ago: not expected
            self._faults.error("engine_errors", f"colour decode for render failed: {exc}")
            return frame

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

    # ---- registration state (cluster failover) ---------------------------------------
    def export_engine_state(self) -> dict[str, Any] | None:
        """The engine's registration state between two frames (``Stabilizer.export_state``),
        None when the engine has none or it cannot be exported now."""
        export = getattr(self._engine, "export_state", None)
        if export is None:
            return None
        with self._engine_lock:
            try:
                state: dict[str, Any] = export()
            except (ValueError, RuntimeError) as exc:  # StateError; a set resized by render
                log.debug("feed %s: no engine state now: %s", self._spec.id, exc)
                return None
            origin = self._imu.origin
        if origin is not None:  # the engine's times are on it (an IMU feed's samples)
            state = {**state, TIME_ORIGIN_KEY: origin}
        return state

    def restore_engine_state(self, state: dict[str, Any]) -> bool:
        """Continue from a state of another worker (call before :meth:`start`); False when
        the engine refuses it (it then starts afresh)."""
        restore = getattr(self._engine, "restore_state", None)
        if restore is None:
            return False
        with self._engine_lock:
            try:
                restore(state)
            except ValueError as exc:  # StateError
                log.warning("feed %s: engine state not restored: %s", self._spec.id, exc)
                return False
            origin = state.get(TIME_ORIGIN_KEY)
            if isinstance(origin, int | float) and not isinstance(origin, bool):
                self._imu.adopt_origin(float(origin))
            if self._engine_config() != self._spec.engine:  # changed since the snapshot
                self._engine.reconfigure(self._spec.engine)
        return True

    def _engine_config(self) -> EngineConfig | None:
        config = getattr(self._engine, "config", None)
        return config if isinstance(config, EngineConfig) else None

    # ---- observation (any thread) ----------------------------------------------------
    @property
    def frame_version(self) -> int:
        return self._snapshots.version

    def wait_frame_version(self, after: int, timeout: float) -> int:
        """Block until ``frame_version > after`` or ``timeout`` s; returns the version."""
        return self._snapshots.wait(after, timeout)

    def snapshot_jpeg(self, which: Which = "stabilized") -> bytes | None:
        """The newest frame as JPEG, or None before the first frame; FeedUnavailableError
        when the feed has failed (its last frame is no longer current)."""
        self._check_available()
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
        imu = None
        if self._inertial is not None and self._imu.active:
            counters.update(self._imu.counters())
            buffer = self._inertial.imu
            if buffer is not None:
                counters.update(_buffer_counters(buffer))
            imu = self._imu.stats(
                self._spec.resolved_imu_key,
                buffer,
                int(engine_counters.imu_frames),
                int(engine_counters.imu_uncovered),
                self._inertial.last_calibration,
            )
        size = self._size
        engine_lock: LockState | None = summary.lock
        since = None if summary.last_t is None else max(0.0, time.time() - summary.last_t)
        state = self._state(summary.processed, since)
        lock: FeedLock | None = (
            "stalled"
            if state is FeedState.STALLED
            else (None if engine_lock is None else engine_lock.value)
        )
        return FeedStats(
            id=self._spec.id,
            state=state,
            alive=self.alive,
            failure=self._failed,
            seconds_since_last_frame=None if since is None else round(since, 3),
            lock=lock,
            engine_lock=engine_lock,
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
            imu=imu,
            worker=self._owner,
        )

    def _state(self, processed: int, since_last: float | None) -> FeedState:
        if self._failed is not None or (self._threads and not self.alive):
            return FeedState.FAILED
        if self._stop.is_set():
            return FeedState.STOPPED
        if processed == 0 or since_last is None:
            return FeedState.WAITING
        if since_last > self._spec.input.stall_after_s:
            return FeedState.STALLED
        return FeedState.RUNNING


def _buffer_counters(buffer: ImuBuffer) -> dict[str, int]:
    """The engine's IMU buffer counters as flat ``imu_*`` counters."""
    c = buffer.counters
    out = {
        "imu_samples_accepted": int(c.accepted),
        "imu_samples_reordered": int(c.reordered),
        "imu_gaps": int(c.gaps),
        "imu_clock_resets": int(c.clock_resets),
    }
    out.update({f"imu_dropped_{k.value}": int(v) for k, v in list(c.dropped.items())})
    return out


def _ref_index(engine: Engine) -> int | None:
    """The engine's reference frame index, None before it has one (the engine says -1)."""
    ref = engine.reference_index
    return None if ref is None or ref < 0 else int(ref)
