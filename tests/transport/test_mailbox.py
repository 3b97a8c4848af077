"""The latest-wins mailbox that feeds every engine."""

from __future__ import annotations

import threading

from service.transport.mailbox import LatestMailbox


def test_newest_wins_and_replacements_are_counted() -> None:
    box: LatestMailbox[int] = LatestMailbox()
    for i in range(10):
        box.put(i)
    assert box.take(0) == 9
    assert (box.received, box.dropped) == (10, 9)
    assert box.take(0) is None


def test_taken_items_are_not_drops() -> None:
    box: LatestMailbox[int] = LatestMailbox()
    for i in range(5):
        box.put(i)
        assert box.take(0) == i
    assert (box.received, box.dropped) == (5, 0)


def test_close_wakes_a_waiting_taker() -> None:
    box: LatestMailbox[int] = LatestMailbox()
    result: list[int | None] = []
    thread = threading.Thread(target=lambda: result.append(box.take(30.0)))
    thread.start()
    box.close()
    thread.join(10.0)
    assert not thread.is_alive()
    assert result == [None]
    assert box.put(1) is False and box.take(0) is None


def test_put_wakes_a_waiting_taker() -> None:
    box: LatestMailbox[str] = LatestMailbox()
    result: list[str | None] = []
    thread = threading.Thread(target=lambda: result.append(box.take(30.0)))
    thread.start()
    box.put("frame")
    thread.join(10.0)
    assert result == ["frame"]
