"""Stabilizer.export_state / restore_state: a restored engine continues exactly as the
original (same warps, lock, reference), through JSON, and refuses foreign states."""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.engine import Stabilizer
from service.engine.config import EngineConfig
from service.engine.state import StateError
from service.sim import SceneConfig, SyntheticClip

W, H = 320, 240


@pytest.fixture(scope="module")
def clip() -> SyntheticClip:
    return SyntheticClip(SceneConfig.windy(width=W, height=H, n_frames=60, seed=3, n_cars=6))


@pytest.mark.parametrize(
    "config",
    [EngineConfig(), EngineConfig.model_validate({"border": "keep"})],
    ids=["default", "keep-border"],
)
def test_restored_engine_continues_identically(clip: SyntheticClip, config: EngineConfig) -> None:
    original = Stabilizer(config)
    for i in range(30):
        original.process(clip.frame(i))
    state = json.loads(json.dumps(original.export_state()))  # crosses a process as JSON
    restored = Stabilizer()
    restored.restore_state(state)
    assert restored.reference_index == original.reference_index
    assert restored.lock == original.lock
    assert restored.config == original.config
    for i in range(30, 60):
        a = original.process(clip.frame(i), render=False)
        b = restored.process(clip.frame(i), render=False)
        assert a.index == b.index
        assert a.lock == b.lock
        np.testing.assert_allclose(b.corners, a.corners, atol=1e-6)
    assert restored.counters == original.counters


def test_restore_keeps_the_reference_view(clip: SyntheticClip) -> None:
    """After a restore the output still registers to the original reference (frame 0)."""
    original = Stabilizer()
    for i in range(20):
        original.process(clip.frame(i), render=False)
    restored = Stabilizer()
    restored.restore_state(original.export_state())
    res = restored.process(clip.frame(20), render=False)
    assert not res.reference_reset
    assert restored.reference_index == 0


def test_foreign_or_malformed_states_are_refused() -> None:
    engine = Stabilizer()
    with pytest.raises(StateError):
        engine.restore_state({"version": 99, "attrs": {}})
    with pytest.raises(StateError):
        engine.restore_state({"version": 1, "attrs": {"x": {"$o": "os:system", "id": 0, "v": {}}}})
    with pytest.raises(StateError):
        engine.restore_state({"version": 1, "attrs": {"x": {"$fn": "os:system"}}})
    with pytest.raises(StateError):
        engine.restore_state({"version": 1, "attrs": {}})  # no config
    assert engine.reference_index == -1


def test_the_state_exports_after_the_pose_free_registration_ran(clip: SyntheticClip) -> None:
    """The re-acquisition start (ORB against the reference) leaves only plain values in the
    engine (its reference descriptors), so a state taken after it still exports."""
    original = Stabilizer()
    for i in range(10):
        original.process(clip.frame(i), render=False)
    prep = original.prepare(clip.frame(10))
    assert original._reg.global_guess(prep.features) is not None
    state = json.loads(json.dumps(original.export_state()))
    restored = Stabilizer()
    restored.restore_state(state)
    for i in range(10, 20):
        a = original.process(clip.frame(i), render=False)
        b = restored.process(clip.frame(i), render=False)
        np.testing.assert_allclose(b.corners, a.corners, atol=1e-6)
