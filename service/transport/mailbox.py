"""A one-slot, latest-wins mailbox: the real-time hand-off between threads.

``put`` never blocks: a newer item replaces an unread older one, and that replacement
is counted as a drop. ``take`` blocks until an item arrives, the timeout passes, or the
mailbox is closed. A slow consumer therefore always gets the newest item and latency
never accumulates.
"""

from __future__ import annotations

import threading
import time
from typing import Generic, TypeVar

T = TypeVar("T")


class LatestMailbox(Generic[T]):
    """Thread-safe one-slot mailbox with drop counting."""

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.Lock())
        self._item: T | None = None
        self._full = False
        self._closed = False
        self.received = 0  # items put
        self.dropped = 0  # items replaced before anyone took them
        self._last_put: float | None = None

    def put(self, item: T) -> bool:
        """Store ``item``; returns True when it replaced (dropped) an unread item."""
        with self._cond:
            if self._closed:
                return False
            replaced = self._full
            self.received += 1
            if replaced:
                self.dropped += 1
            self._item, self._full = item, True
            self._last_put = time.monotonic()
            self._cond.notify_all()
            return replaced

    def take(self, timeout: float | None = None) -> T | None:
        """The newest item, or None after ``timeout`` seconds or once closed."""
        with self._cond:
            if not self._full and not self._closed:
                self._cond.wait(timeout)
            if not self._full:
                return None
            item, self._item, self._full = self._item, None, False
            return item

    def wait(self, timeout: float | None = None) -> bool:
        """Block until an item waits (without taking it), ``timeout`` s or close."""
        with self._cond:
            if not self._full and not self._closed:
                self._cond.wait(timeout)
            return self._full

    @property
    def last_put(self) -> float | None:
        """``time.monotonic()`` of the newest put, None before any."""
        return self._last_put

    def close(self) -> None:
        """Wake every waiting ``take``; later puts are ignored."""
        with self._cond:
            self._closed = True
            self._item, self._full = None, False
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed
