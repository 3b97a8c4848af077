"""A feed's IMU input (docs/WIRE.md, "IMU"): decoded on the zenoh thread, queued, and
handed to the engine on the engine's own thread.

The engine is not thread-safe and belongs to the feed's engine stage, so the zenoh
callback (:meth:`FeedImu.on_message`) only decodes (total: every refusal is counted by
reason and logged rate-limited) and appends to a bounded queue; the engine stage calls
:meth:`FeedImu.drain` right before each frame, which pushes the waiting batches into
``engine.add_imu`` in arrival order. Samples are aligned to frames by time alone.

Times: frames' ``ts`` and IMU ``t`` share the publisher's clock (typically seconds since
the Unix epoch). Before they reach the engine both are moved to a feed-local origin (a
whole second one minute before the first frame's ``ts``), so the engine's time arithmetic
(row times, the calibration's delay derivatives) works on small numbers, not on 1.7e9 s.
The origin travels with the engine's registration state (``FeedWorker.
export_engine_state``): a worker that takes the feed over continues on it. A frame stamped
more than :data:`CLOCK_BACK_S` before the previous one (a publisher restarted on an earlier
clock) restarts the clock: a new origin, and the engine's samples of the old clock forgotten.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, deque
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from service.engine.result import FrameResult
from service.feeds.meta import calibration_report
from service.feeds.models import ImuStats
from service.feeds.stats import RateLimitedLog
from service.gyro.calibration import CalibrationEstimate
from service.gyro.imu import ImuBatch, ImuBuffer, PushReport
from service.transport.imu_wire import DecodedImu, ImuWireError, decode_imu
from service.transport.session import Message

log = logging.getLogger("service.feeds.worker")

MAX_QUEUED_BATCHES = 256
"""Decoded batches waiting for the engine at most; beyond, the oldest is dropped (counted)."""
SEQ_RESTART = 64
"""A ``seq`` this far below the highest seen is a restarted publisher (counted once as out
of order, then followed); a smaller step back is a reordered batch (the highest kept)."""
ORIGIN_LEAD_S = 60.0
"""The feed-local time origin lies this long before the first frame's ``ts`` (whole s)."""
CLOCK_BACK_S = 1.0
"""A frame stamped this much earlier than the frame before it means the publisher's clock
went back (a recording replayed from its own timestamps, an NTP step): the feed restarts
its clock there (:meth:`FeedImu.frame_time`). Smaller steps back are frames out of order."""
CLOCK_MISMATCH_S = 5.0
"""The newest sample this far from a frame's ``ts`` (behind or ahead): the IMU stopped, or
it is not stamped on the frames' clock. Reported in ``last_error`` and logged."""
HOLD_LIVE_S = 1.0
"""A frame waits for its IMU samples (``InputPolicy.imu_hold_ms``) only while the newest
sample is at most this far behind what the frame needs: further behind, the IMU stream
has stopped or lags more than any hold would mend, and the frame goes on at once."""


@runtime_checkable
class InertialEngine(Protocol):
    """What the feed needs from an engine that takes IMU samples (``Stabilizer`` is one)."""

    def add_imu(self, batch: ImuBatch) -> PushReport: ...

    @property
    def imu(self) -> ImuBuffer | None: ...

    @property
    def last_calibration(self) -> CalibrationEstimate | None: ...

    def estimate(
        self,
        frame: NDArray[np.uint8],
        prepared: Any = None,
        ts: float | None = None,
        behind: bool = False,
    ) -> FrameResult: ...

    def imu_needed_until(self, ts: float) -> float | None: ...

    def imu_lead_s(self) -> float: ...

    def reset_imu_clock(self) -> None: ...


class FeedImu:
    """The IMU input of one feed: counters, the queue, the time origin. Thread-safe."""

    def __init__(self, feed_id: str) -> None:
        self.feed_id = feed_id
        self._lock = threading.Condition()
        self._queue: deque[DecodedImu] = deque()
        self._newest: float | None = None  # newest sample time, publisher clock
        self._silent = False  # a hold timed out and no batch came since: do not wait
        self.holds = 0  # frames that waited for their samples
        self.hold_timeouts = 0  # ... and went on without them
        self.hold_ms = 0.0
        self.waiting = False  # a frame waits for its samples now
        self._log = RateLimitedLog()
        self._clock_log = RateLimitedLog()
        self._lag: float | None = None  # last frame's ts - newest sample time, s
        self.batches_received = 0
        self.samples_received = 0
        self.overflowed = 0
        self.seq_gaps = 0
        self.seq_out_of_order = 0
        self._rejected: Counter[str] = Counter()
        self._last_seq: int | None = None
        self._origin: float | None = None  # engine thread only
        self._last_ts: float | None = None  # the last frame's ts, publisher clock
        self._clock_reset = False  # the engine's IMU clock must restart before the drain
        self.stale_batches = 0  # queued batches of the old clock dropped at a clock reset
        self.in_use = False  # engine thread writes, readers take a snapshot
        self.last_error: str | None = None

    @property
    def active(self) -> bool:
        """Whether any IMU message (valid or not) arrived."""
        with self._lock:
            return self.batches_received > 0 or bool(self._rejected)

    # ---- zenoh thread ----------------------------------------------------------------
    def on_message(self, msg: Message) -> None:
        """Decode one IMU message and queue it; never raises (refusals are counted)."""
        try:
            dec = decode_imu(msg.payload, msg.encoding, msg.attachment)
        except ImuWireError as exc:
            self._reject(exc.reason.value, str(exc))
            return
        except Exception as exc:  # the decoder is total; a bug must not reach zenoh
            self._reject("bad_attachment", f"IMU decoder error: {exc!r}")
            return
        with self._lock:
            self.batches_received += 1
            self.samples_received += dec.count
            seq = dec.header.seq
            if seq is not None:
                last = self._last_seq
                if last is not None and seq <= last:
                    self.seq_out_of_order += 1
                    if last - seq > SEQ_RESTART:  # a restarted publisher: follow it
                        self._last_seq = seq
                else:
                    if last is not None and seq > last + 1:
                        self.seq_gaps += seq - last - 1
                    self._last_seq = seq
            self._queue.append(dec)
            if len(self._queue) > MAX_QUEUED_BATCHES:
                self._queue.popleft()
                self.overflowed += 1
            self._silent = False
            if dec.count:
                newest = _newest(dec)
                if self._newest is None or newest > self._newest:
                    self._newest = newest
                    self._lock.notify_all()

    def _reject(self, reason: str, message: str) -> None:
        with self._lock:
            self._rejected[reason] += 1
            self.last_error = message
        ok, suppressed = self._log.allow()
        if ok:
            more = f" ({suppressed} more since the last report)" if suppressed else ""
            log.warning("feed %s: rejected an IMU message: %s%s", self.feed_id, message, more)

    # ---- engine thread ---------------------------------------------------------------
    @property
    def origin(self) -> float | None:
        """The feed-local time origin (publisher clock, s), None before the first frame."""
        return self._origin

    def adopt_origin(self, origin: float) -> None:
        """Continue on another worker's origin (a restored engine state keeps its times on
        it: samples and frames on a new origin would land seconds off). Before the first
        frame only; a non-finite origin is ignored."""
        if self._origin is None and math.isfinite(origin):
            self._origin = float(origin)

    def frame_time(self, ts: float) -> float:
        """A frame's ``ts`` on the feed-local clock (fixes the origin on the first call).

        A frame more than :data:`CLOCK_BACK_S` earlier than the last one restarts the
        clock: a new origin before it, the queued batches of the old clock dropped
        (counted as ``imu_batches_stale``), and :meth:`take_clock_reset` true until the
        engine is told (``reset_imu_clock``, before the next :meth:`drain`). Without it,
        the new clock's samples would be refused as late, behind the old clock's newest,
        until the new clock caught up."""
        last = self._last_ts
        if math.isfinite(ts):
            self._last_ts = ts
        if last is not None and ts < last - CLOCK_BACK_S and self._origin is not None:
            self._origin = float(math.floor(ts) - ORIGIN_LEAD_S)
            self._clock_reset = True
            with self._lock:
                horizon = ts + CLOCK_BACK_S / 2.0
                kept = deque(d for d in self._queue if not d.count or _newest(d) <= horizon)
                self.stale_batches += len(self._queue) - len(kept)
                self._queue = kept
                self._newest = max((_newest(d) for d in kept if d.count), default=None)
                self._silent = False
            log.warning(
                "feed %s: frame ts %.3f is %.3f s before the last one: the publisher's clock "
                "went back, the IMU clock restarts",
                self.feed_id,
                ts,
                last - ts,
            )
        if self._origin is None:
            self._origin = float(math.floor(ts) - ORIGIN_LEAD_S) if math.isfinite(ts) else 0.0
        self._check_lag(ts)
        return ts - self._origin

    def _check_lag(self, ts: float) -> None:
        """Keep how far the newest sample trails the frame stamped ``ts``; beyond
        :data:`CLOCK_MISMATCH_S` either way, say why the frames get no gyro."""
        with self._lock:
            newest = self._newest
            self._lag = None if newest is None or not math.isfinite(ts) else ts - newest
            lag = self._lag
            if lag is None or abs(lag) <= CLOCK_MISMATCH_S:
                return
            where = "behind" if lag > 0 else "ahead of"
            why = "the IMU stopped, or it is" if lag > 0 else "it is"
            message = (
                f"the newest IMU sample is {abs(lag):.1f} s {where} the frame's ts: {why} not "
                "stamped on the frames' clock (docs/WIRE.md, IMU)"
            )
            self.last_error = message
        ok, suppressed = self._clock_log.allow()
        if ok:
            more = f" ({suppressed} more since the last report)" if suppressed else ""
            log.warning("feed %s: %s%s", self.feed_id, message, more)

    def take_clock_reset(self) -> bool:
        """Whether the clock restarted since the last call (the engine must be told)."""
        reset, self._clock_reset = self._clock_reset, False
        return reset

    def wait_covered(self, needed: float, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` until samples up to ``needed`` (feed-local clock, after
        :meth:`frame_time`) have arrived; at once while none has, when they are already
        in, when the stream is more than :data:`HOLD_LIVE_S` behind, or when the last hold
        timed out and no batch came since (a stopped IMU costs one hold, not one per
        frame). True: covered."""
        target = self._target(needed)
        with self._lock:
            if not self._would_wait(target, timeout_s):
                return self._newest is not None and self._newest >= target
            t0 = time.monotonic()
            self.waiting = True
            covered = self._lock.wait_for(
                lambda: self._newest is not None and self._newest >= target, timeout_s
            )
            self.waiting = False
            self.holds += 1
            self.hold_timeouts += not covered
            self._silent = not covered
            self.hold_ms += (time.monotonic() - t0) * 1e3
            return covered

    def would_wait(self, needed: float, timeout_s: float) -> bool:
        """Whether :meth:`wait_covered` would wait now (the samples are missing, the
        stream is live)."""
        target = self._target(needed)
        with self._lock:
            return self._would_wait(target, timeout_s)

    def _target(self, needed: float) -> float:
        return needed + (self._origin if self._origin is not None else 0.0)

    def _would_wait(self, target: float, timeout_s: float) -> bool:
        newest = self._newest
        if newest is None or newest >= target or self._silent or timeout_s <= 0.0:
            return False
        return target - newest <= HOLD_LIVE_S

    def drain(self, engine: InertialEngine) -> int:
        """Push the waiting batches into ``engine`` (after :meth:`frame_time` of the frame
        they precede); returns how many."""
        with self._lock:
            batches = list(self._queue)
            self._queue.clear()
        origin = self._origin if self._origin is not None else 0.0
        for dec in batches:
            engine.add_imu(ImuBatch(dec.times_from(origin), dec.gyro, dec.accel))
        return len(batches)

    # ---- any thread ------------------------------------------------------------------
    def counters(self) -> dict[str, int]:
        """Flat ``imu_*`` counters for ``FeedStats.counters`` (and /metrics)."""
        with self._lock:
            out = {
                "imu_batches_received": self.batches_received,
                "imu_samples_received": self.samples_received,
                "imu_batches_rejected": sum(self._rejected.values()),
                "imu_batches_overflowed": self.overflowed,
                "imu_batches_stale": self.stale_batches,
                "imu_seq_gaps": self.seq_gaps,
                "imu_seq_out_of_order": self.seq_out_of_order,
                "imu_holds": self.holds,
                "imu_hold_timeouts": self.hold_timeouts,
                "imu_hold_ms": round(self.hold_ms),
            }
            out.update({f"imu_rejected_{k}": v for k, v in self._rejected.items()})
        return out

    def stats(
        self,
        key: str,
        buffer: ImuBuffer | None,
        covered: int,
        uncovered: int,
        calibration: CalibrationEstimate | None,
    ) -> ImuStats:
        with self._lock:
            rejected = dict(self._rejected)
            received, samples = self.batches_received, self.samples_received
            overflowed, gaps, ooo = self.overflowed, self.seq_gaps, self.seq_out_of_order
            held, timeouts, waiting = self.holds, self.hold_timeouts, self.waiting
            lag = self._lag
            queued = sum(d.count for d in self._queue)
        c = buffer.counters if buffer is not None else None
        return ImuStats(
            key=key,
            batches_received=received,
            batches_rejected=sum(rejected.values()),
            rejected=rejected,
            batches_overflowed=overflowed,
            seq_gaps=gaps,
            seq_out_of_order=ooo,
            samples_received=samples,
            samples_accepted=0 if c is None else int(c.accepted),
            samples_queued=queued,
            samples_reordered=0 if c is None else int(c.reordered),
            samples_dropped={} if c is None else {k.value: int(v) for k, v in c.dropped.items()},
            gaps=0 if c is None else int(c.gaps),
            clock_resets=0 if c is None else int(c.clock_resets),
            frames_covered=covered,
            frames_uncovered=uncovered,
            frames_held=held,
            hold_timeouts=timeouts,
            waiting=waiting,
            in_use=self.in_use,
            lag_s=None if lag is None else round(lag, 6),
            calibration=calibration_report(calibration),
            last_error=self.last_error,
        )


def _newest(dec: DecodedImu) -> float:
    """The newest sample time of a (non-empty) batch, publisher clock."""
    return float(dec.header.t0 + np.max(dec.t_rel))
