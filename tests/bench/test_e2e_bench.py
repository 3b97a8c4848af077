"""The e2e benchmark's CPU floor (numbers printed, none timed): every stage of a frame is
timed on one thread and the pool settings are put back afterwards."""

from __future__ import annotations

import cv2
import pytest

from bench.e2e_bench import STAGES, UNWATCHED, WATCHED, stage_floor
from service.engine.bands import BAND_POOL


def test_the_floor_times_every_stage_and_restores_the_threads() -> None:
    before = BAND_POOL.threads
    BAND_POOL.configure(2)  # as a feed process runs (service.runtime.threads, auto)
    try:
        threads = cv2.getNumThreads()
        floor = stage_floor("combi-per", 320, 240, n=10)
        assert (cv2.getNumThreads(), BAND_POOL.threads) == (threads, 2)
    finally:
        BAND_POOL.configure(before)
    assert all(floor[k] > 0 for k in STAGES)
    assert floor["watched_ms"] == pytest.approx(sum(floor[k] for k in WATCHED))
    assert floor["unwatched_ms"] == pytest.approx(sum(floor[k] for k in UNWATCHED))
    # an unwatched frame is decoded in grey and neither rendered nor encoded
    assert set(UNWATCHED) == set(WATCHED) - {"decode", "render", "encode"} | {"decode grey"}
