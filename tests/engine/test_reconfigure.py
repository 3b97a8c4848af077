"""A live change of the settings (``Stabilizer.reconfigure``, what a PATCH of a feed's
engine does): a new method or filter that registers keeps the reference, so the output
view does not jump; a change of what the reference was made with restarts it.

Ground truth: ``clip.homography(i)`` maps frame i to frame 0, the first reference; the
error is ``registration_error``'s grid mean (full-res px). The windy clip drifts (frame 45
is 23 px from frame 0's view), so a restarted reference would jump by that much.
"""

from __future__ import annotations

import numpy as np
import pytest

from service.engine import EngineConfig, Method, Stabilizer
from service.evaluation.stress import camera_config
from service.quality import grid_points, registration_error
from service.sim.synthetic import SceneConfig, SyntheticClip

W, H, FPS = 640, 360, 25.0
N, SWITCH = 90, 45


@pytest.fixture(scope="module")
def clip() -> SyntheticClip:
    return SyntheticClip(SceneConfig.windy(width=W, height=H, n_frames=N, seed=5, n_cars=30))


@pytest.fixture(scope="module")
def frames(clip: SyntheticClip) -> list[np.ndarray]:
    return [clip.frame(i) for i in range(N)]


def run(
    frames: list[np.ndarray], first: EngineConfig, then: EngineConfig
) -> tuple[Stabilizer, list[np.ndarray], list[bool]]:
    """(engine, warps, reference_reset flags) of ``first`` switched to ``then`` at SWITCH."""
    stab = Stabilizer(first)
    warps, resets = [], []
    for i, frame in enumerate(frames):
        if i == SWITCH:
            stab.reconfigure(then)
        res = stab.process(frame, render=False)
        warps.append(res.warp)
        resets.append(res.reference_reset)
    return stab, warps, resets


def error(clip: SyntheticClip, warps: list[np.ndarray], lo: int, hi: int) -> float:
    truths = [clip.homography(i) for i in range(lo, hi)]
    return registration_error(warps[lo:hi], truths, (W, H), FPS).mean_px


def drift_px(clip: SyntheticClip, i: int) -> float:
    """How far frame i's view is from frame 0's (grid mean, px): a restart's jump."""
    return registration_error([np.eye(3)], [clip.homography(i)], (W, H), FPS).mean_px


COMBI = EngineConfig(method=Method.COMBI_PER)
KEPT = [
    ("a new method", Method.REGLPOS_PER, None),
    ("a new filter", Method.COMBI_PER, 0.02),
]


@pytest.mark.parametrize(("what", "method", "noise"), KEPT, ids=[k[0] for k in KEPT])
def test_a_new_method_or_filter_keeps_the_reference_and_the_view(
    clip: SyntheticClip,
    frames: list[np.ndarray],
    what: str,
    method: Method,
    noise: float | None,
) -> None:
    """combi-per, then at frame 45 reglpos-per (or combi-per with another process noise):
    the reference stays frame 0, no reset is counted, and the output keeps registering to
    it: the switch frame within 0.3 px of the truth, the rest within combi-per's own
    tolerance (0.1 px mean, tests/engine/test_stabilizer.py), where the restarted
    reference of before was drift_px(45) = 23 px off."""
    assert drift_px(clip, SWITCH) > 5.0  # the clip has moved: a restart would show
    then = COMBI.model_copy(update={"method": method})
    if noise is not None:
        then = then.model_copy(
            update={"filter": then.filter.model_copy(update={"process_noise": noise})}
        )
    stab, warps, resets = run(frames, COMBI, then)
    assert stab.config == then
    assert stab.reference_index == 0 and stab.counters.reference_resets == 0
    assert not any(resets)
    assert error(clip, warps, SWITCH, SWITCH + 1) < 0.3
    assert error(clip, warps, SWITCH, N) < 0.1
    assert error(clip, warps, 1, SWITCH) < 0.1


RESTARTS = [
    ("a new tracker", {"tracker": COMBI.tracker.model_copy(update={"proc_width": 480})}),
    ("a setting that does not register", {"method": Method.STABKAL_PER}),
    ("another warp space", {"method": Method.COMBI_RIG}),
    ("the direct fallback off", {"direct": COMBI.direct.model_copy(update={"enabled": False})}),
]


@pytest.mark.parametrize(("what", "update"), RESTARTS, ids=[r[0] for r in RESTARTS])
def test_a_change_of_what_the_reference_was_made_with_restarts_it(
    frames: list[np.ndarray], what: str, update: dict[str, object]
) -> None:
    stab, warps, resets = run(frames, COMBI, COMBI.model_copy(update=update))
    assert resets[SWITCH] and not any(resets[:SWITCH]) and not any(resets[SWITCH + 1 :])
    assert stab.reference_index == SWITCH and stab.counters.reference_resets == 1
    assert np.allclose(warps[SWITCH], np.eye(3))


def test_a_reset_asked_for_with_a_new_method_is_kept() -> None:
    """``reset_reference`` and a method change before the same frame: the reset wins."""
    clip = SyntheticClip(SceneConfig.windy(width=W, height=H, n_frames=8, seed=5))
    stab = Stabilizer(COMBI)
    for i in range(4):
        stab.process(clip.frame(i), render=False)
    stab.reset_reference()
    stab.reconfigure(COMBI.model_copy(update={"method": Method.REGLPOS_PER}))
    res = stab.process(clip.frame(4), render=False)
    assert res.reference_reset and stab.reference_index == 4


def test_the_image_rolling_shutter_keeps_its_reference_rows_through_a_new_filter() -> None:
    """A feed with the readout given (image rows, service/engine/rowbands.py) on the
    rolling-shutter preset at 640x360: a filter change at frame 30 keeps the reference and
    its rows: every later frame still gets its rows fitted, and the per-point error
    against the true sensor geometry stays where it was (before: a reference restarted
    at the switch, and the rows with it)."""
    clip = SyntheticClip(SceneConfig.rolling_shutter(width=W, height=H, n_frames=60))
    cfg = EngineConfig(method=Method.COMBI_PER, camera=camera_config(clip.calibration))
    tuned = cfg.model_copy(update={"filter": cfg.filter.model_copy(update={"process_noise": 0.02})})
    stab = Stabilizer(cfg)
    pts = grid_points(W, H)
    err, fits = [], []
    for i in range(60):
        if i == 30:
            stab.reconfigure(tuned)
        res = stab.process(clip.frame(i), render=False)
        assert not res.reference_reset or i == 0
        err.append(
            float(np.linalg.norm(res.map_points(pts) - clip.true_points(i, pts), axis=1).mean())
        )
        fits.append(stab.counters.rolling_fits)
    assert stab.reference_index == 0
    assert fits[-1] - fits[30] == 29  # every frame after the switch
    assert np.mean(err[31:]) < 1.5 * np.mean(err[5:30]) + 0.05
