"""Rolling per-feed statistics and the ~2-minute per-frame history for the dashboard.

Thread-safe: the feed's emit thread records, API threads read.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.engine.result import LockState

STATS_WINDOW_S = 5.0
"""fps, latency percentiles and mean correction are over this many seconds."""
HISTORY_S = 120.0
"""The dashboard history keeps this many seconds of per-frame records."""


def latency_percentiles(values: Sequence[float]) -> tuple[float | None, float | None]:
    """(p50, p99) of latencies in ms (linear interpolation), (None, None) when empty."""
    if len(values) == 0:
        return None, None
    p50, p99 = np.percentile(np.asarray(values, dtype=np.float64), [50, 99])
    return float(p50), float(p99)


@dataclass(frozen=True, slots=True)
class FrameRecord:
    """One processed frame, as the history and the rolling stats see it.

    t: wall clock, seconds since the Unix epoch; latency_ms: receive -> publish;
    correction_px: mean corner displacement of the applied warp; mpvd: grey levels;
    fd: px (None on frames where it was not measured).
    """

    t: float
    index: int
    latency_ms: float
    engine_ms: float
    correction_px: float
    lock: LockState
    short_inliers: int
    reg_inliers: int
    mpvd: float | None
    fd: float | None

    def as_dict(self) -> dict[str, Any]:
        return {
            "t": self.t,
            "index": self.index,
            "latency_ms": round(self.latency_ms, 3),
            "engine_ms": round(self.engine_ms, 3),
            "correction_px": round(self.correction_px, 3),
            "lock": self.lock.value,
            "short_inliers": self.short_inliers,
            "reg_inliers": self.reg_inliers,
            "mpvd": None if self.mpvd is None else round(self.mpvd, 4),
            "fd": None if self.fd is None else round(self.fd, 4),
        }


@dataclass(frozen=True, slots=True)
class RollingSummary:
    """What :meth:`StatsCollector.summary` computes over the window."""

    fps: float
    latency_ms_p50: float | None
    latency_ms_p99: float | None
    mean_correction_px: float | None
    mpvd: float | None
    fd: float | None
    lock: LockState | None
    processed: int
    rejected: int
    rejections: dict[str, int]
    last_t: float | None = None  # wall clock of the newest processed frame


class StatsCollector:
    """Accumulates frame records and rejections of one feed."""

    def __init__(self, window_s: float = STATS_WINDOW_S, history_s: float = HISTORY_S) -> None:
        self.window_s = window_s
        self.history_s = history_s
        self._lock = threading.Lock()
        self._history: deque[FrameRecord] = deque()
        self._processed = 0
        self._rejections: Counter[str] = Counter()
        self._last_fd: float | None = None
        self._last_lock: LockState | None = None

    def record(self, rec: FrameRecord) -> None:
        with self._lock:
            self._processed += 1
            self._history.append(rec)
            self._last_lock = rec.lock
            if rec.fd is not None:
                self._last_fd = rec.fd
            horizon = rec.t - self.history_s
            while self._history and self._history[0].t < horizon:
                self._history.popleft()

    def reject(self, reason: str) -> None:
        with self._lock:
            self._rejections[reason] += 1

    def summary(self, now: float | None = None) -> RollingSummary:
        now = time.time() if now is None else now
        with self._lock:
            recent = [r for r in reversed(self._history) if r.t >= now - self.window_s]
            processed, lock, fd = self._processed, self._last_lock, self._last_fd
            rejections = dict(self._rejections)
            last_t = self._history[-1].t if self._history else None
        fps = 0.0
        p50 = p99 = corr = mpvd = None
        if recent:
            # recent is newest first; fps over the span the window actually covers
            span = max(now - recent[-1].t, 1e-3) if len(recent) > 1 else self.window_s
            fps = len(recent) / min(span, self.window_s)
            p50, p99 = latency_percentiles([r.latency_ms for r in recent])
            corr = float(np.mean([r.correction_px for r in recent]))
            values = [r.mpvd for r in recent if r.mpvd is not None]
            mpvd = float(np.mean(values)) if values else None
        return RollingSummary(
            fps=fps,
            latency_ms_p50=p50,
            latency_ms_p99=p99,
            mean_correction_px=corr,
            mpvd=mpvd,
            fd=fd,
            lock=lock,
            processed=processed,
            rejected=sum(rejections.values()),
            rejections=rejections,
            last_t=last_t,
        )

    def history(self, since: float | None = None) -> list[dict[str, Any]]:
        """Per-frame records of the last ``history_s`` s (or after ``since``), oldest first."""
        with self._lock:
            records = list(self._history)
        if since is not None:
            records = [r for r in records if r.t > since]
        return [r.as_dict() for r in records]


class RateLimitedLog:
    """Decides when a repeated warning may be logged: the first, then once per ``interval_s``."""

    def __init__(self, interval_s: float = 10.0) -> None:
        self.interval_s = interval_s
        self._last = -float("inf")
        self._suppressed = 0
        self._lock = threading.Lock()

    def allow(self) -> tuple[bool, int]:
        """(may log now, how many were suppressed since the last logged one)."""
        now = time.monotonic()
        with self._lock:
            if now - self._last >= self.interval_s:
                suppressed, self._suppressed, self._last = self._suppressed, 0, now
                return True, suppressed
            self._suppressed += 1
            return False, 0
