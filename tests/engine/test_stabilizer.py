"""Ground-truth recovery of every setting on synthetic clips with known homographies.

Error measure: ``metrics.registration_error`` — per frame, the mean distance (full-res px)
over a 16x9 grid between the applied warp and the true homography (frame i -> reference).

Tolerances, derived from the methods (640x360 frames, processed at 576 px, scale 0.9):

- Perspective registration (RegLPosPer, CombiPer): the model is exact for a planar scene,
  so the error is KLT noise. Per point, LK precision on this texture with sensor noise
  sigma = 2 grey levels is ~0.05 proc px; a homography fitted to >= 50 inliers averages
  it to ~0.05 * sqrt(8 / 50) / 0.9 ~ 0.02 px on the grid. Tolerance: mean <= 0.1 px,
  p95 <= 0.2 px (5x margin, the residual of the RANSAC / LS refit included).
- Rigid registration (RegLPosRig, CombiRig): a similarity cannot follow the camera's tilt,
  so the floor is the model error: the grid residual of the best similarity fit to the
  true homography, computed per clip here. Tolerance: that residual (mean) x 1.25 + 0.1.
- RegKal: the Kalman filter on the registration lags the camera. A random-walk filter
  with steady-state gain K follows a ramp of speed v with lag v (1 - K) / K, so the
  tolerance is 1.5 x (1 - K) / K x the clip's mean grid speed + 0.1 px (rigid: + model).
- StabKal: not registered by design; what it must do is remove the fast motion: with a
  slow filter (gain ~0.03) the fast (jitter) component of the output motion is at most
  half the input's.
- Raw: the identity, exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from service.engine import EngineConfig, Method, Stabilizer
from service.engine.config import FilterConfig
from service.engine.filters import steady_state_prior
from service.quality import RegistrationSummary, grid_points, registration_error
from service.sim.synthetic import SceneConfig, SyntheticClip

W, H, FPS = 640, 360, 25.0
PER_MEAN, PER_P95 = 0.1, 0.2


@pytest.fixture(scope="module")
def windy() -> SyntheticClip:
    """Gusts, sway, vibration, a yaw turn and an altitude change, 30 cars."""
    return SyntheticClip(SceneConfig.windy(width=W, height=H, n_frames=200, seed=5, n_cars=30))


@pytest.fixture(scope="module")
def windy_frames(windy: SyntheticClip) -> list[np.ndarray]:
    return [windy.frame(i) for i in range(len(windy))]


def run(clip: SyntheticClip, frames: list[np.ndarray], cfg: EngineConfig) -> RegistrationSummary:
    stab = Stabilizer(cfg)
    warps = [stab.process(f, render=False).warp for f in frames]
    for w in warps:
        assert np.all(np.isfinite(w))
    truths = [clip.homography(i) for i in range(len(frames))]
    return registration_error(warps, truths, (W, H), FPS)


def similarity_residual(clip: SyntheticClip) -> float:
    """Mean grid residual (px) of the best least-squares similarity to each true homography."""
    pts = grid_points(W, H)
    res = []
    for i in range(len(clip)):
        hom = np.c_[pts, np.ones(len(pts))] @ clip.homography(i).T
        dst = hom[:, :2] / hom[:, 2:]
        ms, md = pts.mean(0), dst.mean(0)
        sc, dc = pts - ms, dst - md
        var = (sc**2).sum()
        a = (sc * dc).sum() / var
        b = (sc[:, 0] * dc[:, 1] - sc[:, 1] * dc[:, 0]).sum() / var
        rot = np.array([[a, -b], [b, a]])
        fit = sc @ rot.T + md
        res.append(np.linalg.norm(fit - dst, axis=1).mean())
    return float(np.mean(res))


def mean_speed(clip: SyntheticClip) -> float:
    """Mean grid displacement between consecutive frames, in reference px per frame."""
    pts = grid_points(W, H)
    prev = None
    speeds = []
    for i in range(len(clip)):
        inv = np.linalg.inv(clip.homography(i))  # reference -> frame i
        hom = np.c_[pts, np.ones(len(pts))] @ inv.T
        cur = hom[:, :2] / hom[:, 2:]
        if prev is not None:
            speeds.append(np.linalg.norm(cur - prev, axis=1).mean())
        prev = cur
    return float(np.mean(speeds))


def gain(cfg: FilterConfig) -> float:
    prior = steady_state_prior(cfg.process_noise, cfg.measurement_noise)
    return prior / (prior + cfg.measurement_noise)


def test_raw_is_identity(windy: SyntheticClip, windy_frames: list[np.ndarray]) -> None:
    stab = Stabilizer(EngineConfig(method=Method.RAW))
    for f in windy_frames[:20]:
        res = stab.process(f)
        assert np.array_equal(res.warp, np.eye(3))
        assert res.output is not None and np.array_equal(res.output, f)


@pytest.mark.parametrize("method", [Method.REGLPOS_PER, Method.COMBI_PER])
def test_perspective_registration_recovers_ground_truth(
    windy: SyntheticClip, windy_frames: list[np.ndarray], method: Method
) -> None:
    s = run(windy, windy_frames, EngineConfig(method=method))
    assert s.mean_px <= PER_MEAN, s
    assert s.p95_px <= PER_P95, s


@pytest.mark.parametrize("method", [Method.REGLPOS_RIG, Method.COMBI_RIG])
def test_rigid_registration_within_model_error(
    windy: SyntheticClip, windy_frames: list[np.ndarray], method: Method
) -> None:
    floor = similarity_residual(windy)
    s = run(windy, windy_frames, EngineConfig(method=method))
    assert s.mean_px <= 1.25 * floor + 0.1, (s, floor)
    # and it does register: far below the camera's own motion
    raw = run(windy, windy_frames, EngineConfig(method=Method.RAW))
    assert s.mean_px < 0.1 * raw.mean_px


@pytest.mark.parametrize("method", [Method.REGKAL_PER, Method.REGKAL_RIG])
def test_regkal_lags_by_the_filter(
    windy: SyntheticClip, windy_frames: list[np.ndarray], method: Method
) -> None:
    cfg = EngineConfig(method=method)
    k = gain(cfg.filter)
    tol = 1.5 * (1 - k) / k * mean_speed(windy) + 0.1
    if method.space.value == "rigid":
        tol += 1.25 * similarity_residual(windy)
    s = run(windy, windy_frames, cfg)
    assert s.mean_px <= tol, (s, tol)


@pytest.mark.parametrize("method", [Method.STABKAL_PER, Method.STABKAL_RIG])
def test_stabkal_removes_fast_motion(
    windy: SyntheticClip, windy_frames: list[np.ndarray], method: Method
) -> None:
    slow = FilterConfig(process_noise=1e-3, measurement_noise=1.0)
    assert gain(slow) < 0.04
    raw = run(windy, windy_frames, EngineConfig(method=Method.RAW))
    s = run(windy, windy_frames, EngineConfig(method=method, filter=slow))
    assert s.jitter_rms_px <= 0.5 * raw.jitter_rms_px, (s, raw)


def test_combiper_long_clip_no_drift_and_beats_baselines() -> None:
    """30 s with 40 movers: CombiPer stays within tolerance all along, its slow error does
    not grow, and it beats Raw, StabKal and RegKal (perspective) on mean error and jitter."""
    clip = SyntheticClip(SceneConfig.calm(width=W, height=H, n_frames=750, seed=11, n_cars=40))
    frames = [clip.frame(i) for i in range(len(clip))]
    combi = run(clip, frames, EngineConfig(method=Method.COMBI_PER))
    assert combi.mean_px <= PER_MEAN and combi.p95_px <= PER_P95, combi
    # no drift growth: the slow component at the end is no worse than at the start + noise
    assert combi.slow_end_px <= combi.slow_start_px + 0.05, combi
    assert abs(combi.drift_px_per_min) <= 0.1, combi
    for other in (Method.RAW, Method.STABKAL_PER, Method.REGKAL_PER):
        s = run(clip, frames, EngineConfig(method=other))
        assert combi.mean_px < s.mean_px, (other, s)
        assert combi.jitter_rms_px < s.jitter_rms_px, (other, s)
