"""The read cache: fresh answers, stale-while-revalidate within ``max_stale_s``, waiting
past it, and no answer computed before an invalidation survives it (a fake clock; the
computations are gated by events, so nothing depends on timing)."""

from __future__ import annotations

import asyncio
import threading

import pytest

from service.api.readcache import Answer, ReadCache


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Source:
    """Answers ``v1``, ``v2``, ... ; ``gate`` (when set) holds every computation until it is
    released, so a test can act while one is running."""

    def __init__(self, gate: bool = False) -> None:
        self.calls = 0
        self.fail = False
        self.gate = threading.Event()
        self.started = threading.Event()
        if not gate:
            self.gate.set()

    def __call__(self) -> Answer:
        self.calls += 1
        self.started.set()
        assert self.gate.wait(5.0)
        if self.fail:
            raise RuntimeError("owner unreachable")
        return Answer(200, f"v{self.calls}".encode())


async def settle() -> None:
    """Let background refreshes finish (they run on the loop and a worker thread)."""
    for _ in range(200):
        tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        if not tasks:
            return
        await asyncio.sleep(0.005)
    raise AssertionError("background refresh did not finish")


def test_fresh_answers_are_computed_once() -> None:
    async def main() -> None:
        clock, src = Clock(), Source()
        cache = ReadCache(0.25, clock=clock)
        bodies = await asyncio.gather(*(cache.get("k", src) for _ in range(20)))
        assert {a.body for a in bodies} == {b"v1"}
        clock.t += 0.2
        assert (await cache.get("k", src)).body == b"v1"
        assert src.calls == 1

    asyncio.run(main())


def test_stale_answer_is_served_while_one_refresh_runs() -> None:
    async def main() -> None:
        clock, src = Clock(), Source()
        cache = ReadCache(0.25, clock=clock)
        await cache.get("k", src)
        src.gate.clear()
        src.started.clear()
        clock.t += 0.5  # stale, but within max_stale_s (1 s)
        bodies = await asyncio.gather(*(cache.get("k", src) for _ in range(20)))
        assert {a.body for a in bodies} == {b"v1"}  # nobody waited
        await asyncio.to_thread(src.started.wait, 5.0)
        assert src.calls == 2  # one refresh for the twenty readers
        src.gate.set()
        await settle()
        assert (await cache.get("k", src)).body == b"v2"
        assert src.calls == 2

    asyncio.run(main())


def test_past_max_stale_the_reader_waits_for_a_fresh_answer() -> None:
    async def main() -> None:
        clock, src = Clock(), Source()
        cache = ReadCache(0.25, max_stale_s=1.0, clock=clock)
        await cache.get("k", src)
        clock.t += 1.5
        assert (await cache.get("k", src)).body == b"v2"

    asyncio.run(main())


def test_an_answer_computed_before_an_invalidation_is_not_stored() -> None:
    async def main() -> None:
        clock, src = Clock(), Source(gate=True)
        cache = ReadCache(0.25, clock=clock)
        reader = asyncio.create_task(cache.get("k", src))
        await asyncio.to_thread(src.started.wait, 5.0)
        cache.invalidate()  # a write lands while the read is being computed
        src.gate.set()
        assert (await reader).body == b"v1"  # that reader gets what it asked for ...
        assert (await cache.get("k", src)).body == b"v2"  # ... the next one sees the write

    asyncio.run(main())


def test_a_failing_background_refresh_keeps_the_stale_answer_then_raises() -> None:
    async def main() -> None:
        clock, src = Clock(), Source()
        cache = ReadCache(0.25, max_stale_s=1.0, clock=clock)
        await cache.get("k", src)
        src.fail = True
        clock.t += 0.5
        assert (await cache.get("k", src)).body == b"v1"
        await settle()
        assert (await cache.get("k", src)).body == b"v1"  # the failure was not cached
        clock.t += 1.0
        with pytest.raises(RuntimeError, match="owner unreachable"):
            await cache.get("k", src)

    asyncio.run(main())


def test_an_answer_of_another_revision_is_never_served() -> None:
    """A feed patched or deleted through another control plane changes its revision: the
    cached answer is not served, fresh or stale."""

    async def main() -> None:
        clock, src = Clock(), Source()
        cache = ReadCache(0.25, clock=clock)
        assert (await cache.get("k", src, revision=1)).body == b"v1"
        assert (await cache.get("k", src, revision=1)).body == b"v1"  # fresh, same revision
        assert (await cache.get("k", src, revision=2)).body == b"v2"  # fresh, but changed
        clock.t += 0.5
        assert (await cache.get("k", src, revision=None)).body == b"v3"  # stale and changed
        assert src.calls == 3

    asyncio.run(main())


def test_zero_ttl_computes_every_time() -> None:
    async def main() -> None:
        src = Source()
        cache = ReadCache(0.0)
        for _ in range(3):
            await cache.get("k", src)
        assert src.calls == 3

    asyncio.run(main())
