"""The two motion estimators of the paper (Section 5.2), at processing resolution.

- :class:`ShortTermEstimator`: ``w_s(i-1, i)``, frame i-1 -> frame i, from KLT tracks of
  Shi-Tomasi corners between consecutive frames. Tracked inliers are reused as the next
  frame's corners; corners are re-detected only when too few survive.
- :class:`RegistrationEstimator`: ``w_r(i, 0)``, frame i -> reference, from the reference's
  corners (detected once) tracked into frame i, starting at positions predicted by an
  initial guess; best N by LK error, then a robust fit.

Both return (3, 3) float64 matrices in processing-resolution px, or ``None`` on failure.
With a :class:`~service.engine.lens.Lens` the tracked points stay sensor px (what KLT
sees) and every fit is made on their ideal (undistorted) coordinates: the matrices map
ideal px to ideal px.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from service.arrays import Points
from service.engine.config import TrackerConfig
from service.engine.fitting import Fit, ModelFitter
from service.engine.image import Gray
from service.engine.lens import Lens
from service.engine.tracking import (
    FeatureTracker,
    Tracks,
    detect_corners,
    matches_its_patch,
    patch_std,
    weak_corners,
)
from service.engine.warps import apply_matrix

# Pyramid levels above the base for LK on a pre-warped frame: the residual motion is the
# prediction's error, normally well under a proc px, inside the base level's reach
# (~window / 2). Measured on 1080p windy: 0 levels is both the most accurate (0.056 vs
# 0.061 px with 2) and the cheapest (-1.5 ms). A failed attempt is retried with all levels.
PREWARP_LEVELS = 0
# Running-mean weight of one accepted frame in a reference corner's residual bias (about 10
# frames): long enough to average LK noise (0.05 proc px -> about 0.012), short enough to
# follow parallax that grows as the camera drifts.
PARALLAX_MEMORY = 0.1
MIN_FIT_POINTS = 8
# The global hypothesis (RegistrationEstimator.global_guess): ORB features of the reference
# and of the frame, matched by descriptor whatever the displacement, and a robust
# homography on at least GLOBAL_MIN_MATCHES inliers. It only seeds KLT (which refines it).
GLOBAL_FEATURES = 1500
GLOBAL_RATIO = 0.8
GLOBAL_MIN_MATCHES = 20


@dataclass(frozen=True, slots=True)
class Estimate:
    """One estimator's output. matrix: (3, 3) float64 proc px, or None when it failed.

    inlier_pts: registration only, (N, 2) float32 positions in the current frame (proc px)
    of the reference corners that were fit inliers: tracked background.
    """

    matrix: NDArray[np.float64] | None
    tracked: int
    inliers: int
    inlier_pts: Points | None = None
    residuals: tuple[NDArray[np.intp], NDArray[np.float64]] | None = None
    """registration only: (reference corner index, residual vector (proc px, reference
    ideal coordinates) under this fit) of every tracked corner, for :meth:`learn`."""
    spread: float | None = None
    """registration only: median distance (proc px, reference ideal coordinates) of the
    fit's inliers from it. The same ground fits within a few tenths of a px (0.03-0.6 on
    the synthetic clips, median 0.18 on the real parking lot); the LK tracks of a frame
    that shows nothing of the reference converge near wherever they start, and a loose
    homography through a share of them leaves them 1-3.6 px off (median 2.3)."""


def _identity(pts: Points) -> Points:
    return pts


class ShortTermEstimator:
    """Consecutive-frame motion ``w_s(i-1, i)`` (maps frame i-1 px to frame i px)."""

    def __init__(
        self,
        cfg: TrackerConfig,
        tracker: FeatureTracker,
        fitter: ModelFitter,
        lens: Lens | None = None,
    ) -> None:
        self._cfg = cfg
        self._tracker = tracker
        self._fitter = fitter
        self._ideal = lens.ideal_proc if lens is not None else _identity
        self._prev: Gray | None = None
        self._pts: Points = np.empty((0, 2), np.float32)
        self._seeded = False

    def reset(self, img: Gray) -> None:
        """Start from ``img`` (the next estimate is relative to it)."""
        self._prev = img
        self._pts = detect_corners(img, self._cfg)
        self._seeded = True

    def use_lens(self, lens: Lens | None) -> None:
        """Map points through ``lens`` from now on (the same camera at another frame size:
        processing px, and so the last image and its corners, stay what they were)."""
        self._ideal = lens.ideal_proc if lens is not None else _identity

    def reseed(self, pts: Points) -> None:
        """Track ``pts`` ((N, 2) float32, proc px in the last image) into the next frame,
        instead of this estimator's own corners (e.g. the registration's inliers: points
        known to lie on the static background)."""
        h, w = self._prev.shape if self._prev is not None else (0, 0)
        ok = np.isfinite(pts).all(axis=1) & (pts[:, 0] >= 0) & (pts[:, 1] >= 0)
        ok &= (pts[:, 0] <= w - 1) & (pts[:, 1] <= h - 1)
        self._pts = np.ascontiguousarray(pts[ok], dtype=np.float32)
        self._seeded = True

    def estimate(self, img: Gray) -> Estimate:
        """Motion from the previous image to ``img``; ``img`` becomes the previous one.

        The previous image's corners are re-detected first when too few tracked inliers
        survived (``cfg.redetect_below``; 1.0: every frame) and no reseed supplied points.
        """
        if self._prev is None:
            self.reset(img)
            return Estimate(None, 0, 0)
        cfg = self._cfg
        few = self._pts.shape[0] < cfg.redetect_below * cfg.max_corners
        if not self._seeded and (few or cfg.redetect_below >= 1.0):
            self._pts = detect_corners(self._prev, cfg)
        self._seeded = False
        tracks = self._tracker.track(self._prev, img, self._pts)
        fit = self._fitter.fit(self._ideal(tracks.src), self._ideal(tracks.dst))
        self._prev = img
        if fit is None:
            self._pts = np.empty((0, 2), np.float32)
            return Estimate(None, len(tracks), 0)
        self._pts = np.ascontiguousarray(tracks.dst[fit.inliers])
        return Estimate(fit.matrix, len(tracks), fit.n_inliers)


class RegistrationEstimator:
    """Registration ``w_r(i, 0)`` (maps frame i px to reference px)."""

    def __init__(
        self,
        cfg: TrackerConfig,
        tracker: FeatureTracker,
        fitter: ModelFitter,
        lens: Lens | None = None,
    ) -> None:
        self._cfg = cfg
        self._tracker = tracker
        self._fitter = fitter
        self._lens = lens
        self._ideal = lens.ideal_proc if lens is not None else _identity
        self._ref: Gray | None = None
        self._ref_pts: Points = np.empty((0, 2), np.float32)
        self._bias: NDArray[np.float64] = np.zeros((0, 2))
        self._ref_orb: tuple[Points, NDArray[np.uint8]] | None = None  # lazily, once per ref
        self._weak: NDArray[np.bool_] = np.zeros(0, dtype=bool)
        self._weak_std: NDArray[np.float32] | None = None  # patch stds, when any is weak

    def use_lens(self, lens: Lens | None) -> None:
        """Map points through ``lens`` from now on (the same camera at another frame size:
        processing px, and so the reference's image and corners, stay what they were)."""
        self._lens = lens
        self._ideal = lens.ideal_proc if lens is not None else _identity

    @property
    def reference_corners(self) -> int:
        return int(self._ref_pts.shape[0])

    @property
    def excluded_corners(self) -> int:
        """Reference corners currently left out of the fit as off the ground plane."""
        return int(np.count_nonzero(self._off_plane(np.arange(len(self._bias)))))

    def set_reference(self, img: Gray) -> None:
        """Make ``img`` the reference; its corners are detected once, here."""
        self._ref = img
        self._ref_pts = detect_corners(img, self._cfg)
        self._bias = np.zeros((len(self._ref_pts), 2))
        self._ref_orb = None
        self._weak = weak_corners(img, self._ref_pts, self._cfg.noise_corners)
        mostly = 2 * int(np.count_nonzero(self._weak)) > len(self._ref_pts)
        self._weak_std = patch_std(img, self._ref_pts, self._cfg.lk_window) if mostly else None

    def _persistent(self, tracks: Tracks) -> Tracks:
        """``tracks`` without those of weak reference corners
        (:func:`~service.engine.tracking.weak_corners`) that do not match their reference
        patch (:func:`~service.engine.tracking.matches_its_patch`): on ground with nothing
        to track the reference's corners are its noise, whose tracks stay near wherever
        they start, so about all of them agree with a fit there (the prediction, the last
        registration), tightly enough to be taken for the ground, and the view follows
        the prediction's drift. Without them such a frame has too few tracks, and the
        direct (ECC) fallback registers it. A weak corner of a fine texture (grass,
        gravel) is there again in the next frame, matches, and counts.

        Only where most of the reference's corners are weak: where most are not, the
        noise's tracks are a minority the robust fit leaves out, while the weak corners
        that are ground but blurred or low in contrast can miss the match and cost the
        fit its support (a real hand-held 320x180 clip with 10 weak corners of 189: two
        frames coasted that were locked)."""
        if self._weak_std is None:
            return tracks
        keep = ~self._weak[tracks.index] | matches_its_patch(tracks, self._weak_std)
        return tracks if bool(keep.all()) else tracks.select(keep)

    def _describe(self, img: Gray) -> tuple[Points, NDArray[np.uint8]] | None:
        # a detector per call (creating one is cheap): no OpenCV object in the engine's
        # state (engine/state.py exports it as plain values), none shared between threads
        kps, desc = cv2.ORB.create(GLOBAL_FEATURES).detectAndCompute(img, None)
        if desc is None or len(kps) < GLOBAL_MIN_MATCHES:
            return None
        pts = np.array([k.pt for k in kps], dtype=np.float32)
        return pts, np.asarray(desc, dtype=np.uint8)

    def global_guess(self, img: Gray) -> NDArray[np.float64] | None:
        """A pose-free estimate of frame -> reference (proc px), or None: ORB descriptors
        matched between the frame and the reference (ratio test), a MAGSAC homography on
        the ideal coordinates. It does not depend on any prediction, so after a blank
        during a gust, a long coast or a lost trajectory it still finds the reference view
        (KLT from it then gives the accurate registration). Costs one ORB pass per call
        (the reference's is computed once)."""
        if self._ref is None:
            return None
        if self._ref_orb is None:
            self._ref_orb = self._describe(self._ref)
        cur = self._describe(img)
        if self._ref_orb is None or cur is None:
            return None
        ref_pts, ref_desc = self._ref_orb
        pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(cur[1], ref_desc, k=2)
        good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < GLOBAL_RATIO * p[1].distance]
        if len(good) < GLOBAL_MIN_MATCHES:
            return None
        src = self._ideal(cur[0][[m.queryIdx for m in good]])
        dst = self._ideal(ref_pts[[m.trainIdx for m in good]])
        m, mask = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, 3.0)
        if m is None or mask is None or int(mask.sum()) < GLOBAL_MIN_MATCHES:
            return None
        return np.asarray(m, dtype=np.float64)

    def learn(self, est: Estimate) -> None:
        """Fold an *accepted* registration's residuals into each reference corner's running
        bias (parallax rejection, ``cfg.parallax_px``): points on a raised plane are
        consistently off the ground homography, in a direction that persists frame after
        frame; noise and passing cars are not."""
        if est.residuals is None or self._cfg.parallax_px <= 0.0:
            return
        index, vectors = est.residuals
        a = PARALLAX_MEMORY
        self._bias[index] = (1.0 - a) * self._bias[index] + a * vectors

    def _off_plane(self, index: NDArray[np.intp]) -> NDArray[np.bool_]:
        """Of the reference corners ``index``, those whose bias marks them off the plane."""
        thr = self._cfg.parallax_px
        if thr <= 0.0 or len(self._bias) == 0:
            return np.zeros(len(index), dtype=bool)
        norm = np.hypot(self._bias[:, 0], self._bias[:, 1])
        limit = max(thr, 3.0 * float(np.median(norm)))
        return np.asarray(norm[index] > limit, dtype=bool)

    def _fit(self, tracks: Tracks) -> tuple[Fit | None, Tracks]:
        """Fit frame -> reference on ``tracks`` without the off-plane corners (unless too few
        would remain); returns the fit and the tracks it used (its inliers index those)."""
        off = self._off_plane(tracks.index)
        used = tracks
        if off.any() and int(np.count_nonzero(~off)) >= max(MIN_FIT_POINTS, len(tracks) // 2):
            used = tracks.select(~off)
        return self._fitter.fit(self._ideal(used.dst), self._ideal(used.src)), used

    @staticmethod
    def _spread(
        residuals: tuple[NDArray[np.intp], NDArray[np.float64]] | None, fit: Fit
    ) -> float | None:
        """:attr:`Estimate.spread` from the fit's residuals over the tracks it used."""
        if residuals is None or len(residuals[1]) != len(fit.inliers) or not fit.inliers.any():
            return None
        r = residuals[1][fit.inliers]
        return float(np.median(np.hypot(r[:, 0], r[:, 1])))

    def _residuals(
        self, m: NDArray[np.float64], tracks: Tracks
    ) -> tuple[NDArray[np.intp], NDArray[np.float64]] | None:
        """Residual vectors of every tracked corner under ``m`` (tracked -> reference)."""
        try:
            r = apply_matrix(m, self._ideal(tracks.dst)) - self._ideal(tracks.src)
        except ValueError:
            return None
        return tracks.index, np.asarray(r, dtype=np.float64)

    def estimate(
        self, img: Gray, guess: NDArray[np.float64] | None, full_pyramid: bool = False
    ) -> Estimate:
        """Register ``img`` to the reference.

        guess: (3, 3) proc-px estimate of frame -> reference, or None (no prior: the
        reference corners start where they are in the reference). full_pyramid: LK on
        all ``cfg.lk_levels`` also for a pre-warped frame (a retry). With
        ``cfg.prewarp`` the frame is first warped by ``guess`` into the reference view, so
        LK sees only the small residual motion with patches of the same orientation and
        scale (robust to yaw turns and altitude changes); the residual fit is composed
        with ``guess``. Without it (the paper), ``guess`` only places the LK initial flow.
        """
        if self._ref is None or self._ref_pts.shape[0] == 0:
            return Estimate(None, 0, 0)
        if guess is not None and self._cfg.prewarp:
            return self._estimate_prewarped(img, guess, full_pyramid)
        init: Points | None = None
        if guess is not None:
            try:
                ideal = apply_matrix(np.linalg.inv(guess), self._ideal(self._ref_pts))
                lens = self._lens
                init = (lens.sensor_proc(ideal) if lens else ideal).astype(np.float32)
            except (ValueError, np.linalg.LinAlgError):
                init = None
            if init is not None and not np.all(np.isfinite(init)):
                init = None
        tracks = self._persistent(self._tracker.track(self._ref, img, self._ref_pts, init))
        tracks = tracks.best(self._cfg.reg_best_points)
        fit, tracks = self._fit(tracks)
        if fit is None:
            return Estimate(None, len(tracks), 0)
        used = (
            tracks
            if fit.inliers.shape[0] == len(tracks)
            else tracks.select(~self._off_plane(tracks.index))
        )
        residuals = self._residuals(fit.matrix, tracks)
        return Estimate(
            fit.matrix,
            len(tracks),
            fit.n_inliers,
            used.dst[fit.inliers],
            residuals,
            self._spread(residuals, fit),
        )

    def _estimate_prewarped(
        self, img: Gray, guess: NDArray[np.float64], full_pyramid: bool
    ) -> Estimate:
        assert self._ref is not None
        h, w = self._ref.shape
        lens = self._lens
        if lens is None:
            warped: Gray = np.asarray(
                cv2.warpPerspective(
                    img, guess, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
                ),
                dtype=np.uint8,
            )
        else:  # into the reference's sensor geometry: ref sensor px -> ideal -> G^-1 -> sensor
            try:
                to_frame = np.asarray(np.linalg.inv(guess), dtype=np.float64)
            except np.linalg.LinAlgError:
                return Estimate(None, 0, 0)
            rmap = lens.remap_map(to_frame, (w, h), proc=True, dst_sensor=True)
            warped = np.asarray(
                cv2.remap(img, rmap, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
                dtype=np.uint8,
            )
        levels = self._cfg.lk_levels if full_pyramid else min(self._cfg.lk_levels, PREWARP_LEVELS)
        tracks = self._persistent(
            self._tracker.track(self._ref, warped, self._ref_pts, None, levels)
        )
        tracks = tracks.best(self._cfg.reg_best_points)
        fit, tracks = self._fit(tracks)  # warped frame -> reference
        if fit is None:
            return Estimate(None, len(tracks), 0)
        m = fit.matrix @ guess
        if not np.all(np.isfinite(m)) or abs(m[2, 2]) < 1e-12:
            return Estimate(None, len(tracks), 0)
        used = (
            tracks
            if fit.inliers.shape[0] == len(tracks)
            else tracks.select(~self._off_plane(tracks.index))
        )
        try:  # inlier positions: warped-frame px -> frame px (ideal, then the lens)
            ideal = apply_matrix(np.linalg.inv(guess), self._ideal(used.dst[fit.inliers]))
            pts = (lens.sensor_proc(ideal) if lens else ideal).astype(np.float32)
        except (ValueError, np.linalg.LinAlgError):
            pts = None
        residuals = self._residuals(fit.matrix, tracks)
        return Estimate(
            m / m[2, 2], len(used), fit.n_inliers, pts, residuals, self._spread(residuals, fit)
        )
