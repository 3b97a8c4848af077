"""Reads answered from short-lived precomputed answers, so the control plane stays
responsive while the feeds saturate the CPU.

``/feeds/{id}/stats`` and ``/health`` are computed at most once per ``ttl_s`` (default
0.25 s, ``STILLPOINT_API_READ_CACHE_MS``) whatever the number of clients: the first
request after expiry computes the answer in a worker thread (one computation per key at
a time, the others wait for it), every other request gets the serialized bytes straight
from the event loop, without touching a feed's locks. An answer is at most ``ttl_s``
old; ``ttl_s = 0`` computes every time.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass

import anyio.to_thread


@dataclass(frozen=True, slots=True)
class Answer:
    status: int
    body: bytes
    headers: tuple[tuple[str, str], ...] = ()


class ReadCache:
    def __init__(self, ttl_s: float) -> None:
        self.ttl_s = ttl_s
        self._entries: dict[Hashable, tuple[float, Answer]] = {}
        self._locks: dict[Hashable, asyncio.Lock] = {}

    async def get(self, key: Hashable, compute: Callable[[], Answer]) -> Answer:
        """The cached answer for ``key``, or ``compute()`` (in a thread) when stale.
        Exceptions of ``compute`` propagate and are not cached."""
        fresh = self._fresh(key)
        if fresh is not None:
            return fresh
        lock = self._locks.setdefault(key, asyncio.Lock())
        async with lock:
            fresh = self._fresh(key)  # computed while we waited
            if fresh is not None:
                return fresh
            answer = await anyio.to_thread.run_sync(compute)
            if self.ttl_s > 0:
                self._entries[key] = (time.monotonic(), answer)
            return answer

    def _fresh(self, key: Hashable) -> Answer | None:
        entry = self._entries.get(key)
        if entry is None or time.monotonic() - entry[0] >= self.ttl_s:
            return None
        return entry[1]

    def invalidate(self, match: Callable[[Hashable], bool] | None = None) -> None:
        """Forget the entries whose key ``match``es (all without ``match``)."""
        for key in [k for k in self._entries if match is None or match(k)]:
            self._entries.pop(key, None)
