"""The seeded stress sweep: at least 50 distinct clips covering every disturbance."""

from __future__ import annotations

import numpy as np
import pytest

from service.sim.sweep import DISTURBANCES, stress_sweep
from service.sim.synthetic import SyntheticClip


def test_sweep_is_seeded_distinct_and_covers_every_disturbance() -> None:
    sweep = stress_sweep(n=50, seed=0)
    assert len(sweep) == 50
    assert len({c.name for c in sweep}) == 50
    assert len({c.config for c in sweep}) == 50
    assert len({c.config.seed for c in sweep}) == 50
    covered = {d for c in sweep for d in c.disturbances}
    assert covered == set(DISTURBANCES)
    assert any(len(c.disturbances) == len(DISTURBANCES) for c in sweep)
    again = stress_sweep(n=50, seed=0)
    assert [c.config for c in again] == [c.config for c in sweep]
    assert stress_sweep(n=5, seed=1)[0].config != sweep[0].config


def test_every_sweep_clip_builds_and_renders_small() -> None:
    for c in stress_sweep(n=50, seed=0, width=160, height=96, seconds=1.0):
        clip = SyntheticClip(c.config)
        f = clip.frame(len(clip) // 2)
        assert f.shape == (96, 160, 3)


@pytest.mark.slow
def test_sweep_subset_at_720p_renders_and_truth_is_finite() -> None:
    """Every 7th clip at 720p: frames from the start, the middle and the end render (a
    compressed clip encodes the whole group of pictures around each one), and the truth
    is finite on every 10th frame."""
    probe = np.array([[10.0, 10.0], [600.0, 400.0]])
    for c in stress_sweep(n=50, seed=0)[::7]:
        clip = SyntheticClip(c.config)
        for i in (0, len(clip) // 2, len(clip) - 1):
            frame = clip.frame(i)
            assert frame.dtype == np.uint8 and frame.shape == (720, 1280, 3)
        for i in range(0, len(clip), 10):
            assert np.isfinite(clip.true_points(i, probe)).all()
