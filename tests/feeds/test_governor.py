"""The frame governor: FIFO tokens (fair turns between feeds), bounded waits, capacity."""

from __future__ import annotations

import threading
import time

from service.feeds.governor import FrameGovernor


def test_tokens_are_bounded_and_released_once() -> None:
    gov = FrameGovernor(2)
    a, b = gov.acquire(0.1), gov.acquire(0.1)
    assert a is not None and b is not None
    assert gov.acquire(0.05) is None  # both slots taken: a bounded wait, then None
    a.release()
    a.release()  # idempotent: frees one slot, not two
    c = gov.acquire(0.1)
    assert c is not None and gov.acquire(0.05) is None
    b.release()
    c.release()


def test_waiting_feeds_are_served_in_arrival_order() -> None:
    gov = FrameGovernor(1)
    held = gov.acquire(1.0)
    assert held is not None
    order: list[str] = []
    threads = []
    for name in ("a", "b", "c"):

        def wait(name: str = name) -> None:
            token = gov.acquire(10.0)
            assert token is not None
            order.append(name)
            token.release()

        t = threading.Thread(target=wait)
        t.start()
        threads.append(t)
        deadline = time.monotonic() + 5.0
        while gov.capacity().waiting < len(threads) and time.monotonic() < deadline:
            time.sleep(0.005)
    assert gov.capacity().waiting == 3 and gov.capacity().saturated
    held.release()
    for t in threads:
        t.join(10.0)
    assert order == ["a", "b", "c"]


def test_capacity_reports_cost_and_rate() -> None:
    gov = FrameGovernor(2)
    for _ in range(5):
        token = gov.acquire(1.0)
        assert token is not None
        time.sleep(0.01)
        token.release()
    cap = gov.capacity()
    assert cap.slots == 2 and cap.waiting == 0 and not cap.saturated
    assert cap.frame_ms is not None and cap.frame_ms >= 10.0
    assert cap.capacity_fps is not None and 0 < cap.capacity_fps <= 200.0
    assert cap.granted_fps == 1.0  # 5 frames over the 5 s window
    assert 0.0 < cap.busy < 0.1
