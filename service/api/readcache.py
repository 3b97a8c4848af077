"""Reads answered from short-lived precomputed answers, so the control plane stays
responsive while the feeds saturate the CPU.

``/feeds/{id}/stats`` and ``/health`` are computed at most once per ``ttl_s`` (default
0.25 s, ``STILLPOINT_API_READ_CACHE_MS``) whatever the number of clients, in a worker
thread, one computation per key at a time. Every other request gets the serialized bytes
straight from the event loop, without touching a feed's locks:

- younger than ``ttl_s``: the answer as it is;
- older, but younger than ``max_stale_s`` (default ``4 * ttl_s``, 1 s): the answer as it
  is, while one refresh runs in the background (stale-while-revalidate). No request
  waits for a computation that may take long under load: a cluster's ``/health`` asks
  every owner over zenoh;
- older than ``max_stale_s``, or none yet: the request waits for a fresh computation.

An answer is therefore at most ``max_stale_s`` old. ``invalidate`` (after a write) drops
the answers, and a computation that started before it is not stored, so a read after a
write always sees the write. A change made elsewhere (another control plane of a
cluster) changes the feed's ``revision``, and an answer of another revision is never
served. ``ttl_s = 0`` computes every time.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass

import anyio.to_thread

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Answer:
    status: int
    body: bytes
    headers: tuple[tuple[str, str], ...] = ()


class ReadCache:
    def __init__(
        self,
        ttl_s: float,
        max_stale_s: float | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.ttl_s = ttl_s
        self.max_stale_s = max(ttl_s, 4.0 * ttl_s if max_stale_s is None else max_stale_s)
        self._clock = clock
        self._entries: dict[Hashable, tuple[float, Answer, object]] = {}
        self._locks: dict[Hashable, asyncio.Lock] = {}
        self._generation: dict[Hashable, int] = {}
        self._refreshing: dict[Hashable, asyncio.Task[None]] = {}

    async def get(
        self, key: Hashable, compute: Callable[[], Answer], revision: object = None
    ) -> Answer:
        """The cached answer for ``key`` (see the module docstring), or ``compute()`` (in a
        thread). ``revision``: what the answer depends on beyond time (a feed definition's
        version, changed by another control plane): an answer of another revision is never
        served. Exceptions of a computation the caller waits for propagate and are not
        cached; those of a background refresh are logged (the next caller past
        ``max_stale_s`` computes again)."""
        entry = self._entries.get(key)
        if entry is not None and entry[2] == revision:
            age = self._clock() - entry[0]
            if age < self.ttl_s:
                return entry[1]
            if age < self.max_stale_s:
                self._revalidate(key, compute, revision)
                return entry[1]
        lock = self._locks.setdefault(key, asyncio.Lock())
        async with lock:
            entry = self._entries.get(key)  # computed while we waited
            fresh = entry is not None and self._clock() - entry[0] < self.ttl_s
            if entry is not None and fresh and entry[2] == revision:
                return entry[1]
            return await self._compute(key, compute, revision)

    async def _compute(
        self, key: Hashable, compute: Callable[[], Answer], revision: object
    ) -> Answer:
        generation = self._generation.setdefault(key, 0)
        started = self._clock()
        answer = await anyio.to_thread.run_sync(compute)
        if self.ttl_s > 0 and self._generation.get(key, 0) == generation:
            # its age counts from when it was read
            self._entries[key] = (started, answer, revision)
        return answer

    def _revalidate(self, key: Hashable, compute: Callable[[], Answer], revision: object) -> None:
        if key in self._refreshing:  # one refresh at a time (it removes itself when done)
            return

        async def refresh() -> None:
            lock = self._locks.setdefault(key, asyncio.Lock())
            try:
                async with lock:
                    await self._compute(key, compute, revision)
            except Exception:  # a background read: the waiting path reports it
                log.exception("background refresh of %r failed", key)
            finally:
                self._refreshing.pop(key, None)

        self._refreshing[key] = asyncio.get_running_loop().create_task(refresh())

    def invalidate(self, match: Callable[[Hashable], bool] | None = None) -> None:
        """Forget the entries whose key ``match``es (all without ``match``); computations of
        them already running are not stored."""
        # every key ever computed has a generation (entries and refreshes among them)
        for key in [k for k in self._generation if match is None or match(k)]:
            self._entries.pop(key, None)
            self._generation[key] = self._generation.get(key, 0) + 1
