"""Rendezvous hashing: deterministic, balanced, and minimal movement on join and leave."""

from __future__ import annotations

from collections import Counter

from service.cluster.ownership import assignment, owner

FEEDS = [f"cam{i}" for i in range(300)]


def test_owner_is_deterministic_and_order_free() -> None:
    assert owner("cam1", ["a", "b", "c"]) == owner("cam1", ["c", "a", "b"])
    assert owner("cam1", []) is None
    assert owner("cam1", ["a"]) == "a"


def test_feeds_spread_over_the_workers() -> None:
    counts = Counter(assignment(FEEDS, ["w1", "w2", "w3"]).values())
    assert set(counts) == {"w1", "w2", "w3"}
    assert min(counts.values()) > 60  # 100 expected each


def test_a_joining_worker_takes_only_feeds_that_move_to_it() -> None:
    before = assignment(FEEDS, ["w1", "w2", "w3"])
    after = assignment(FEEDS, ["w1", "w2", "w3", "w4"])
    moved = {f for f in FEEDS if before[f] != after[f]}
    assert moved and all(after[f] == "w4" for f in moved)
    assert 40 < len(moved) < 110  # about a quarter


def test_a_leaving_worker_moves_only_its_own_feeds() -> None:
    before = assignment(FEEDS, ["w1", "w2", "w3"])
    after = assignment(FEEDS, ["w1", "w3"])
    for f in FEEDS:
        if before[f] != "w2":
            assert after[f] == before[f]
        else:
            assert after[f] in ("w1", "w3")
