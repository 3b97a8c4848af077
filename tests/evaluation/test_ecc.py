"""The ECC residual estimator against known warps (stated tolerance: 0.3 px mean grid error)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.evaluation.ecc import EccResidualEstimator
from service.evaluation.geometry import grid_displacement, grid_distance
from service.sim.synthetic import SceneConfig, SyntheticClip

#: mean grid distance between the estimated and the true residual, px (full resolution)
TOLERANCE_PX = 0.3


@pytest.fixture(scope="module")
def clip() -> SyntheticClip:
    return SyntheticClip(SceneConfig.windy(width=480, height=270, n_frames=60, seed=11))


def perturbation(rng: np.random.Generator, w: int, h: int, sigma: float) -> np.ndarray:
    c = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float32)
    d = rng.normal(0.0, sigma, (4, 2)).astype(np.float32)
    return np.asarray(cv2.getPerspectiveTransform(c, c + d), dtype=np.float64)


def test_recovers_known_residuals_of_rendered_outputs(clip: SyntheticClip) -> None:
    w, h = clip.config.width, clip.config.height
    est = EccResidualEstimator(clip.frame(0))
    rng = np.random.default_rng(5)
    errors, sizes = [], []
    for i in (10, 25, 40, 59):
        # an imperfect registration: ideal warp H_i followed by a known error P
        p = perturbation(rng, w, h, 5.0)
        warp = p @ clip.homography(i)
        out = np.asarray(
            cv2.warpPerspective(clip.frame(i), warp, (w, h), flags=cv2.INTER_LINEAR), np.uint8
        )
        true_residual = clip.homography(i) @ np.linalg.inv(warp)  # output -> reference
        e = est.estimate(out)
        assert e.ok, f"frame {i}: cc {e.cc}"
        errors.append(grid_distance(e.residual, true_residual, w, h))
        sizes.append(grid_displacement(true_residual, w, h))
    assert min(sizes) > 2.0  # the residuals are not trivially small
    assert max(errors) < TOLERANCE_PX, errors


def test_large_residual_recovered_through_the_feature_fallback(clip: SyntheticClip) -> None:
    w, h = clip.config.width, clip.config.height
    est = EccResidualEstimator(clip.frame(0))
    shift = np.array([[1, 0, 70.0], [0, 1, -45.0], [0, 0, 1]])  # beyond the ECC basin
    out = np.asarray(
        cv2.warpPerspective(clip.frame(0), shift, (w, h), flags=cv2.INTER_LINEAR), np.uint8
    )
    e = est.estimate(out)
    assert e.ok
    assert grid_distance(e.residual, np.linalg.inv(shift), w, h) < TOLERANCE_PX


def test_rejects_a_frame_of_another_size(clip: SyntheticClip) -> None:
    est = EccResidualEstimator(clip.frame(0))
    with pytest.raises(ValueError, match="differs"):
        est.estimate(np.zeros((10, 10, 3), np.uint8))


def test_foreground_refinement_removes_the_traffic_bias() -> None:
    busy = SyntheticClip(SceneConfig.heavy_traffic(width=480, height=270, n_frames=40, seed=4))
    w, h = busy.config.width, busy.config.height
    ref = busy.frame(0)  # its cars are elsewhere in the later frames: outliers either way
    rng = np.random.default_rng(9)
    means = {}
    for refine in (False, True):
        est = EccResidualEstimator(ref, foreground_refine=refine)
        errs = []
        for i in range(8, 40, 8):
            warp = perturbation(rng, w, h, 1.0) @ busy.homography(i)
            out = np.asarray(
                cv2.warpPerspective(busy.frame(i), warp, (w, h), flags=cv2.INTER_LINEAR), np.uint8
            )
            e = est.estimate(out)
            errs.append(grid_distance(e.residual, busy.homography(i) @ np.linalg.inv(warp), w, h))
        means[refine] = float(np.mean(errs))
    assert means[True] < TOLERANCE_PX
    assert means[True] <= means[False] + 0.02, means
