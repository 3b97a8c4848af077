"""Model fitters: corresponding points -> (3, 3) transform, at processing resolution.

Each fitter returns ``None`` when no model can be fitted (too few points, OpenCV gives
up, non-finite result); failures are data, never exceptions. The paper's choices
(Section 5.2) are the defaults of :func:`fitters_for`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from service.arrays import Points
from service.engine.config import ShortFit, Space
from service.engine.warps import apply_matrix

MIN_POINTS = 4
RANSAC_MAX_ITERS = 2000
"""OpenCV's own bound on RANSAC's iterations (``findHomography``,
``estimateAffinePartial2D``): what a fit runs to when no consensus emerges."""
MISS_PROBABILITY = 1e-6
"""How unlikely a bounded RANSAC may be to miss a consensus it is bounded for."""


def ransac_iterations(min_ratio: float, sample: int) -> int:
    """RANSAC iterations after which a consensus of at least ``min_ratio`` of the points
    has had a clean sample (all ``sample`` points in it) with probability 1 -
    :data:`MISS_PROBABILITY`: 215 for a homography (4 points) at 0.5, 49 for a similarity
    (2). RANSAC stops by itself once a consensus makes that many enough (OpenCV adapts its
    count to the best one so far, at 99.5 % confidence), so the bound only ends the fits
    that find none: a registration whose view shows nothing of the reference ran all 2000
    iterations, about 7 ms on 100 tracks, on each of a searching frame's attempts. 0 (no
    bound from a ratio): OpenCV's 2000."""
    if min_ratio <= 0.0:
        return RANSAC_MAX_ITERS
    clean = min(min_ratio, 1.0) ** sample
    if clean >= 1.0:
        return 1
    n = math.ceil(math.log(MISS_PROBABILITY) / math.log1p(-clean))
    return max(1, min(RANSAC_MAX_ITERS, n))


@dataclass(frozen=True, slots=True)
class Fit:
    """A fitted model. matrix: (3, 3) float64 mapping src -> dst (proc px);
    inliers: (N,) bool over the input correspondences."""

    matrix: NDArray[np.float64]
    inliers: NDArray[np.bool_]

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


class ModelFitter(Protocol):
    """Fits a transform mapping ``src`` onto ``dst`` ((N, 2) float32 each)."""

    def fit(self, src: Points, dst: Points) -> Fit | None: ...


def _checked(m: NDArray[Any] | None, inliers: NDArray[np.bool_]) -> Fit | None:
    if m is None or not np.all(np.isfinite(m)):
        return None
    m = np.asarray(m, dtype=np.float64)
    if m.shape == (2, 3):
        m = np.vstack([m, [0.0, 0.0, 1.0]])
    if abs(m[2, 2]) < 1e-12:
        return None
    return Fit(m / m[2, 2], inliers)


@dataclass(frozen=True, slots=True)
class SimilarityLeastSquares:
    """Closed-form least-squares similarity over all points (paper: rigid w_s and w_r)."""

    def fit(self, src: Points, dst: Points) -> Fit | None:
        n = src.shape[0]
        if n < MIN_POINTS:
            return None
        s = src.astype(np.float64)
        d = dst.astype(np.float64)
        ms, md = s.mean(axis=0), d.mean(axis=0)
        sc, dc = s - ms, d - md
        var = float((sc**2).sum())
        if var < 1e-9:
            return None
        # dst ~ [[a, -b], [b, a]] src + t  minimises sum |residual|^2
        a = float((sc * dc).sum()) / var
        b = float((sc[:, 0] * dc[:, 1] - sc[:, 1] * dc[:, 0]).sum()) / var
        rot = np.array([[a, -b], [b, a]])
        t = md - rot @ ms
        m = np.array([[a, -b, t[0]], [b, a, t[1]], [0.0, 0.0, 1.0]])
        return _checked(m, np.ones(n, dtype=bool))


@dataclass(frozen=True, slots=True)
class SimilarityRansac:
    """RANSAC similarity (cv2.estimateAffinePartial2D); threshold in proc px, at most
    ``max_iters`` iterations (:func:`ransac_iterations`)."""

    threshold: float = 3.0
    max_iters: int = RANSAC_MAX_ITERS

    def fit(self, src: Points, dst: Points) -> Fit | None:
        if src.shape[0] < MIN_POINTS:
            return None
        m, mask = cv2.estimateAffinePartial2D(
            src,
            dst,
            method=cv2.RANSAC,
            ransacReprojThreshold=self.threshold,
            maxIters=self.max_iters,
        )
        if m is None or mask is None:
            return None
        return _checked(m, mask.reshape(-1).astype(bool))


@dataclass(frozen=True, slots=True)
class HomographyLmeds:
    """Least-median-of-squares homography (paper: perspective w_s)."""

    def fit(self, src: Points, dst: Points) -> Fit | None:
        if src.shape[0] < MIN_POINTS:
            return None
        m, mask = cv2.findHomography(src, dst, cv2.LMEDS)
        if m is None or mask is None:
            return None
        return _checked(m, mask.reshape(-1).astype(bool))


@dataclass(frozen=True, slots=True)
class HomographyRansac:
    """RANSAC homography (paper: perspective w_r); threshold in proc px, at most
    ``max_iters`` iterations (:func:`ransac_iterations`)."""

    threshold: float = 3.0
    max_iters: int = RANSAC_MAX_ITERS

    def fit(self, src: Points, dst: Points) -> Fit | None:
        if src.shape[0] < MIN_POINTS:
            return None
        m, mask = cv2.findHomography(src, dst, cv2.RANSAC, self.threshold, maxIters=self.max_iters)
        if m is None or mask is None:
            return None
        return _checked(m, mask.reshape(-1).astype(bool))


@dataclass(frozen=True, slots=True)
class HomographyLeastSquares:
    """Plain least-squares homography over all points (cv2.findHomography, method 0)."""

    def fit(self, src: Points, dst: Points) -> Fit | None:
        if src.shape[0] < MIN_POINTS:
            return None
        m, _ = cv2.findHomography(src, dst, 0)
        return _checked(m, np.ones(src.shape[0], dtype=bool))


@dataclass(frozen=True, slots=True)
class RefinedFitter:
    """A robust fit, then ``iters`` least-squares re-fits on the points whose residual is
    below ``k`` robust sigmas (sigma = 1.4826 * median inlier residual, proc px).

    The robust estimators' inlier sets are loose (RANSAC: 3 px; LMedS: 2.5 sigma of a
    median that moving objects inflate); points at the edge of moving cars pass them and
    bias the fit. Re-fitting on the tight core removes most of that bias.
    """

    robust: ModelFitter
    least_squares: ModelFitter
    k: float = 2.5
    iters: int = 2
    min_sigma: float = 0.02  # proc px: never tighter than the LK precision

    def fit(self, src: Points, dst: Points) -> Fit | None:
        fit = self.robust.fit(src, dst)
        if fit is None:
            return None
        s64 = src.astype(np.float64)
        keep = fit.inliers
        for _ in range(self.iters):
            try:
                r = np.hypot(*(apply_matrix(fit.matrix, s64) - dst).T)
            except ValueError:
                return fit
            if not keep.any():
                return fit
            sigma = max(1.4826 * float(np.median(r[keep])), self.min_sigma)
            core = r < self.k * sigma
            if int(core.sum()) < 2 * MIN_POINTS:
                return fit
            ls = self.least_squares.fit(src[core], dst[core])
            if ls is None:
                return fit
            fit, keep = Fit(ls.matrix, core), core
        return fit


@dataclass(frozen=True, slots=True)
class FitterPair:
    """The short-term (consecutive frames) and registration (to reference) fitters."""

    short: ModelFitter
    registration: ModelFitter


# Space -> factory(ransac threshold in proc px, the registration's least inlier share)
# -> the paper's fitters (Section 5.2). Rigid registration uses RANSAC as the perspective
# one does: the paper reports RANSAC failing for its rigid setting "for unclear reasons";
# estimateAffinePartial2D works here.
FITTERS: dict[Space, Callable[[float, float], FitterPair]] = {
    Space.RIGID: lambda thr, ratio: FitterPair(
        SimilarityLeastSquares(), SimilarityRansac(thr, ransac_iterations(ratio, 2))
    ),
    Space.PERSPECTIVE: lambda thr, ratio: FitterPair(
        HomographyLmeds(), HomographyRansac(thr, ransac_iterations(ratio, 4))
    ),
}
LEAST_SQUARES: dict[Space, Callable[[], ModelFitter]] = {
    Space.RIGID: SimilarityLeastSquares,
    Space.PERSPECTIVE: HomographyLeastSquares,
}


def fitters_for(
    space: Space,
    ransac_threshold: float,
    refine_iters: int,
    short_fit: ShortFit,
    min_ratio: float = 0.0,
) -> FitterPair:
    """The fitter pair of a warp space; ``refine_iters`` > 0 wraps both in
    :class:`RefinedFitter` (0: the paper's estimators as they are); ``short_fit`` RANSAC
    replaces the perspective short-term LMedS with :class:`HomographyRansac` (a sixth of
    its cost on a frame's 80-90 tracks; docs/CONVENTIONS.md, "Beyond the paper").
    ``min_ratio``: the least share of its points a registration must fit to count at all
    (``LossConfig.min_ratio``); the registration's RANSAC looks no longer than a consensus
    of that share needs (:func:`ransac_iterations`). The short-term fit keeps OpenCV's
    bound: nothing rejects it for a low share."""
    pair = FITTERS[space](ransac_threshold, min_ratio)
    if space is Space.PERSPECTIVE and short_fit is ShortFit.RANSAC:
        pair = FitterPair(HomographyRansac(ransac_threshold), pair.registration)
    if refine_iters <= 0:
        return pair
    ls = LEAST_SQUARES[space]()
    return FitterPair(
        RefinedFitter(pair.short, ls, iters=refine_iters),
        RefinedFitter(pair.registration, ls, iters=refine_iters),
    )
