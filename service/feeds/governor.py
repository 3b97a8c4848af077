"""Fair sharing of the CPU between feeds: a pool of frame tokens granted first come,
first served.

A frame holds one token from the moment its feed takes it out of the input mailbox until
it is published (or rejected), so at most ``capacity`` frames are being decoded,
estimated or rendered at once in the whole process. When the machine is saturated every
feed waits its turn in one FIFO queue (a feed that just finished a frame queues behind
the others: round robin), and because a feed asks for a token *before* it takes its
newest frame, the frame it then processes is fresh: latest-frame-wins keeps the added
latency near one frame interval plus the frame's own processing time, however many feeds
compete. The governor also measures what it grants, so the service knows its capacity
(:meth:`FrameGovernor.capacity`).
"""

from __future__ import annotations

import os
import threading
import time
from collections import deque
from dataclasses import dataclass

WINDOW_S = 5.0
"""Capacity figures are over this many seconds."""


def default_capacity() -> int:
    """Frames in flight for this machine: one per CPU the process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True, slots=True)
class Capacity:
    """What the governor saw over the last ``WINDOW_S`` seconds.

    slots: frames in flight at most; busy: share of slot-time held (0..1);
    frame_ms: mean token hold per frame (decode + engine + publish), ms;
    capacity_fps: frames/s the slots sustain at that cost; granted_fps: frames/s granted;
    waiting: feeds waiting for a slot now; saturated: busy >= 0.9 with feeds waiting.
    """

    slots: int
    busy: float
    frame_ms: float | None
    capacity_fps: float | None
    granted_fps: float
    waiting: int
    saturated: bool


class Token:
    """One granted slot; ``release`` is idempotent."""

    __slots__ = ("_governor", "_released", "granted")

    def __init__(self, governor: FrameGovernor) -> None:
        self._governor = governor
        self._released = False
        self.granted = time.monotonic()

    def release(self) -> None:
        if not self._released:
            self._released = True
            self._governor._release(self)


class FrameGovernor:
    """``capacity`` frame tokens shared FIFO by every feed of the process. Thread-safe."""

    def __init__(self, capacity: int | None = None) -> None:
        self.slots = capacity if capacity and capacity > 0 else default_capacity()
        self._cond = threading.Condition()
        self._free = self.slots
        self._queue: deque[object] = deque()
        self._done: deque[tuple[float, float]] = deque()  # (released at, held s)

    def acquire(self, timeout: float) -> Token | None:
        """A token, or None after ``timeout`` s. Waiters are served in arrival order."""
        ticket = object()
        deadline = time.monotonic() + timeout
        with self._cond:
            self._queue.append(ticket)
            try:
                while not (self._free > 0 and self._queue[0] is ticket):
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        return None
                    self._cond.wait(remaining)
                self._free -= 1
                return Token(self)
            finally:
                self._queue.remove(ticket)
                self._cond.notify_all()

    def _release(self, token: Token) -> None:
        now = time.monotonic()
        with self._cond:
            self._free += 1
            self._done.append((now, now - token.granted))
            self._trim(now)
            self._cond.notify_all()

    def _trim(self, now: float) -> None:
        while self._done and self._done[0][0] < now - WINDOW_S:
            self._done.popleft()

    def capacity(self) -> Capacity:
        now = time.monotonic()
        with self._cond:
            self._trim(now)
            held = [h for _, h in self._done]
            waiting = len(self._queue)
            in_use = self.slots - self._free
        busy = min(1.0, (sum(held) + 0.0) / (self.slots * WINDOW_S)) if held else 0.0
        frame_s = sum(held) / len(held) if held else None
        return Capacity(
            slots=self.slots,
            busy=round(busy, 4),
            frame_ms=None if frame_s is None else round(frame_s * 1e3, 3),
            capacity_fps=None if not frame_s else round(self.slots / frame_s, 2),
            granted_fps=round(len(held) / WINDOW_S, 2),
            waiting=waiting,
            saturated=(busy >= 0.9 or in_use == self.slots) and waiting > 0,
        )
