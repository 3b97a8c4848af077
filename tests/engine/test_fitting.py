"""The model fitters on synthetic correspondences with a known homography."""

from __future__ import annotations

import numpy as np
import pytest

from service.arrays import F64, Points
from service.engine import presets
from service.engine.config import ShortFit, Space
from service.engine.fitting import (
    MISS_PROBABILITY,
    RANSAC_MAX_ITERS,
    HomographyLmeds,
    HomographyRansac,
    ModelFitter,
    RefinedFitter,
    SimilarityLeastSquares,
    SimilarityRansac,
    fitters_for,
    ransac_iterations,
)
from service.engine.warps import apply_matrix

TRUTH = np.array([[1.01, 0.02, 3.5], [-0.015, 0.995, -2.0], [2e-5, -1e-5, 1.0]])
CORNERS = np.array([[0.0, 0.0], [575.0, 0.0], [575.0, 323.0], [0.0, 323.0]])


def _tracks(seed: int) -> tuple[Points, Points]:
    """150 background tracks under TRUTH with 0.05 px of LK noise, and 45 on cars that move
    4-9 px on their own (a coherent block: the case LMedS and RANSAC must both reject)."""
    rng = np.random.default_rng(seed)
    src = rng.uniform((0.0, 0.0), (575.0, 323.0), (195, 2))
    dst = apply_matrix(TRUTH, src) + rng.normal(0.0, 0.05, src.shape)
    cars = slice(150, None)
    dst[cars] += rng.uniform(4.0, 9.0, 2) + rng.normal(0.0, 0.3, (45, 2))
    return src.astype(np.float32), dst.astype(np.float32)


def _corner_error(fitter: ModelFitter, seed: int) -> float:
    fit = fitter.fit(*_tracks(seed))
    assert fit is not None
    diff: F64 = apply_matrix(fit.matrix, CORNERS) - apply_matrix(TRUTH, CORNERS)
    assert not fit.inliers[150:].any(), "a car track was taken for background"
    return float(np.hypot(*diff.T).max())


def test_the_default_short_term_fit_is_ransac_then_the_core_refit() -> None:
    cfg = presets.default().tracker  # what the engine builds from (Stabilizer._build)
    assert cfg.short_fit is ShortFit.RANSAC
    pair = fitters_for(Space.PERSPECTIVE, cfg.ransac_threshold, cfg.refine_iters, cfg.short_fit)
    assert isinstance(pair.short, RefinedFitter)
    assert isinstance(pair.short.robust, HomographyRansac)


def test_the_paper_keeps_lmeds_for_the_short_term_and_rigid_keeps_least_squares() -> None:
    cfg = presets.paper().tracker
    pair = fitters_for(Space.PERSPECTIVE, 3.0, cfg.refine_iters, cfg.short_fit)
    assert isinstance(pair.short, HomographyLmeds)
    rigid = fitters_for(Space.RIGID, 3.0, 0, ShortFit.RANSAC)
    assert isinstance(rigid.short, SimilarityLeastSquares)


@pytest.mark.parametrize("seed", range(5))
def test_ransac_and_lmeds_short_term_fits_are_equally_accurate(seed: int) -> None:
    """Corner error at 576x324 after the core refit: the LK noise (0.05 px per track) over
    about 150 tracks leaves a few hundredths of a px at the far corners; both estimators
    must reach that, and neither may be worse than the other by more than 0.02 px."""
    ransac = _corner_error(fitters_for(Space.PERSPECTIVE, 3.0, 1, ShortFit.RANSAC).short, seed)
    lmeds = _corner_error(fitters_for(Space.PERSPECTIVE, 3.0, 1, ShortFit.LMEDS).short, seed)
    assert ransac < 0.08
    assert lmeds < 0.08
    assert abs(ransac - lmeds) < 0.02


def test_ransac_iterations_bound_a_consensus_of_the_least_share() -> None:
    assert ransac_iterations(0.5, 4) == 215  # the default registration (min_ratio 0.5)
    assert ransac_iterations(0.5, 2) == 49  # the rigid registration's similarity
    assert ransac_iterations(0.0, 4) == RANSAC_MAX_ITERS  # no share: OpenCV's own bound
    assert ransac_iterations(0.1, 4) == RANSAC_MAX_ITERS  # never more than OpenCV's
    assert ransac_iterations(1.0, 4) == 1
    # the bound's promise: a clean sample within it, but for one time in a million
    n = ransac_iterations(0.5, 4)
    assert (1.0 - 0.5**4) ** n <= MISS_PROBABILITY < (1.0 - 0.5**4) ** (n - 1)


def _registration_tracks(seed: int, share: float) -> tuple[Points, Points]:
    """100 tracks (a registration's best), ``share`` of them on the ground under TRUTH,
    the rest a coherent block of cars moving 4-9 px on their own."""
    rng = np.random.default_rng(seed)
    n_ground = round(100 * share)
    src = rng.uniform((0.0, 0.0), (575.0, 323.0), (100, 2))
    dst = apply_matrix(TRUTH, src) + rng.normal(0.0, 0.05, src.shape)
    dst[n_ground:] += rng.uniform(4.0, 9.0, 2) + rng.normal(0.0, 0.3, (100 - n_ground, 2))
    return src.astype(np.float32), dst.astype(np.float32)


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("share", [0.5, 0.6, 0.8])
def test_a_bounded_registration_fit_is_the_unbounded_one_when_it_can_count(
    seed: int, share: float
) -> None:
    """The registration's RANSAC is bounded by the share a registration needs to count
    (``LossConfig.min_ratio``): where the ground holds that share, RANSAC finds it within
    the bound and stops where it always did, so the fit is the same, bit for bit."""
    cfg = presets.default()
    bounded = fitters_for(
        Space.PERSPECTIVE, 3.0, 1, ShortFit.RANSAC, cfg.loss.min_ratio
    ).registration
    assert isinstance(bounded, RefinedFitter)
    assert isinstance(bounded.robust, HomographyRansac)
    assert bounded.robust.max_iters == ransac_iterations(cfg.loss.min_ratio, 4) < 2000
    unbounded = fitters_for(Space.PERSPECTIVE, 3.0, 1, ShortFit.RANSAC).registration
    assert isinstance(unbounded, RefinedFitter)
    assert isinstance(unbounded.robust, HomographyRansac)
    assert unbounded.robust.max_iters == RANSAC_MAX_ITERS
    src, dst = _registration_tracks(seed, share)
    a, b = bounded.fit(src, dst), unbounded.fit(src, dst)
    assert a is not None and b is not None
    np.testing.assert_array_equal(a.matrix, b.matrix)
    np.testing.assert_array_equal(a.inliers, b.inliers)
    # and the fit is the ground's: no car track among the inliers
    assert not a.inliers[round(100 * share) :].any()


def test_the_short_term_fit_keeps_opencvs_bound() -> None:
    """Nothing rejects a short-term estimate for a low share (cars may hold most of the
    tracks), so its RANSAC keeps looking as long as OpenCV lets it."""
    pair = fitters_for(Space.PERSPECTIVE, 3.0, 1, ShortFit.RANSAC, 0.5)
    assert isinstance(pair.short, RefinedFitter)
    assert isinstance(pair.short.robust, HomographyRansac)
    assert pair.short.robust.max_iters == RANSAC_MAX_ITERS
    rigid = fitters_for(Space.RIGID, 3.0, 0, ShortFit.RANSAC, 0.5).registration
    assert isinstance(rigid, SimilarityRansac)
    assert rigid.max_iters == ransac_iterations(0.5, 2)
