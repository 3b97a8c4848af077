"""Pass 1, frame by frame: SIFT, ratio test, MSAC, the motion to the previous frame.

For frame t (Section IV.A and IV.B): SIFT keypoints on the downscaled grey image, matched
to frame t-1's with Lowe's ratio test; an MSAC homography (OpenCV's USAC framework,
``SCORE_METHOD_MSAC``) rejects outliers; the similarity ``T`` (scale, rotation,
translation) is the least-squares fit to the inliers; each mesh cell's residual motion is
the mean deviation of its matches from ``T``, with the homography's own local motion as a
prior. With completion on, frame t is also matched to t-2, t-3, ... while the match ratio
stays above the threshold (the adaptive temporal range). Only features of the last few
frames are kept, never images.
"""

from __future__ import annotations

import threading
from collections import deque

import numpy as np
from numpy.typing import NDArray

from service.arrays import U8 as Frame
from service.arrays import Matrix as Mat3
from service.emd.config import EmdConfig
from service.emd.features import Features, PairFit, SiftMatcher, proc_size, to_proc_gray
from service.emd.geometry import (
    apply,
    cell_centres,
    cell_of,
    conjugate,
    fit_similarity,
    scale_angle,
    scaling,
)
from service.emd.results import FrameMotion, NeighbourLink
from service.emd.saliency import cell_saliency

#: a frame-to-frame similarity outside these scale bounds is a failed estimate
_SCALE_BOUNDS = (0.67, 1.5)


class MotionAnalyzer:
    """Estimates :class:`FrameMotion` for the frames of one clip, in order.

    width, height: the clip's full-resolution size, px.
    """

    def __init__(self, cfg: EmdConfig, width: int, height: int) -> None:
        self.cfg = cfg
        self.size = (width, height)
        self.proc = proc_size(width, height, cfg.motion.proc_width)
        self._a = scaling(self.size, self.proc)
        self._a_inv: Mat3 = np.asarray(np.linalg.inv(self._a), dtype=np.float64)
        self._matcher = SiftMatcher(cfg.motion)
        self._local = threading.local()
        mesh = cfg.mesh
        self._centres = cell_centres(width, height, mesh.rows, mesh.cols)
        depth = cfg.completion.max_range if cfg.completion.enabled else 1
        self._history: deque[Features] = deque(maxlen=depth)
        self._index = -1
        self._last_fit: PairFit | None = None

    def prepare(self, frame: Frame) -> tuple[Features, NDArray[np.float64]]:
        """The per-frame part of :meth:`add` that needs no other frame: SIFT keypoints and
        cell saliency of ``frame``. Thread-safe (one SIFT detector per thread), so frames
        can be prepared ahead on a pool while :meth:`add_prepared` runs in order."""
        mesh = self.cfg.mesh
        gray = to_proc_gray(frame, self.proc)
        matcher = getattr(self._local, "matcher", None)
        if matcher is None:
            matcher = self._local.matcher = SiftMatcher(self.cfg.motion)
        feats = matcher.detect(gray)
        return feats, cell_saliency(gray, mesh.rows, mesh.cols, mesh.saliency_size)

    def add(self, frame: Frame) -> FrameMotion:
        """The motion of the next frame ((H, W, 3) uint8 BGR of the clip's size)."""
        return self.add_prepared(*self.prepare(frame))

    def add_prepared(self, feats: Features, sal: NDArray[np.float64]) -> FrameMotion:
        """The motion of the next frame from its :meth:`prepare` (frames in order)."""
        self._index += 1
        mesh = self.cfg.mesh
        zero = np.zeros((mesh.rows, mesh.cols, 2))
        motion = FrameMotion(self._index, False, np.eye(3), np.eye(3), zero, sal, len(feats))
        if self._history:
            motion = self._consecutive(feats, self._history[-1], sal)
            if self.cfg.completion.enabled:
                links = self._links(feats, motion)
                motion = _with_links(motion, links)
        self._history.append(feats)
        return motion

    # -- helpers -----------------------------------------------------------------------
    def _to_full(self, pts: NDArray[np.float64]) -> NDArray[np.float64]:
        return apply(self._a_inv, pts)

    def _consecutive(
        self, feats: Features, prev: Features, sal: NDArray[np.float64]
    ) -> FrameMotion:
        mesh = self.cfg.mesh
        zero = np.zeros((mesh.rows, mesh.cols, 2))
        fit = self._matcher.fit(feats, prev)
        self._last_fit = fit
        fail = FrameMotion(
            self._index, False, np.eye(3), np.eye(3), zero, sal, len(feats), fit.matches,
            fit.inliers,
        )  # fmt: skip
        if fit.homography is None:
            return fail
        h_full = conjugate(fit.homography, self._a)
        src, dst = self._to_full(fit.src), self._to_full(fit.dst)
        sim = fit_similarity(src[fit.inlier], dst[fit.inlier])
        scale, _ = scale_angle(sim)
        if not (_SCALE_BOUNDS[0] < scale < _SCALE_BOUNDS[1]) or not np.all(np.isfinite(sim)):
            return fail
        residual = self._cell_residual(fit, src, dst, sim, h_full)
        return FrameMotion(
            self._index, True, sim, h_full, residual, sal, len(feats), fit.matches, fit.inliers
        )

    def _cell_residual(
        self,
        fit: PairFit,
        src: NDArray[np.float64],
        dst: NDArray[np.float64],
        sim: Mat3,
        h_full: Mat3,
    ) -> NDArray[np.float64]:
        """Per-cell mean of ``dst - sim(src)`` over matches near the homography, shrunk
        towards the homography's own local deviation ``H(c_i) - sim(c_i)``."""
        cfg, mesh = self.cfg.motion, self.cfg.mesh
        h_proc = fit.homography
        assert h_proc is not None
        near = np.linalg.norm(apply(h_proc, fit.src) - fit.dst, axis=1) < cfg.cell_threshold
        w, h = self.size
        n_cells = mesh.rows * mesh.cols
        res = dst[near] - apply(sim, src[near])
        cells = cell_of(src[near], w, h, mesh.rows, mesh.cols)
        count = np.bincount(cells, minlength=n_cells).astype(np.float64)
        sx = np.bincount(cells, weights=res[:, 0], minlength=n_cells)
        sy = np.bincount(cells, weights=res[:, 1], minlength=n_cells)
        # the homography's local deviation is a prior only where it is plausible: a cell's
        # residual is bounded like its matches' (cell_threshold, in full px); a degenerate
        # homography (an occluded or blurred frame) can put a cell centre anywhere
        bound = cfg.cell_threshold / self._a[0, 0]
        prior = _clip_norm(apply(h_full, self._centres) - apply(sim, self._centres), bound)
        k = cfg.cell_prior
        denom = np.maximum(count + k, 1e-9)
        rx = np.where(count + k > 0, (sx + k * prior[:, 0]) / denom, prior[:, 0])
        ry = np.where(count + k > 0, (sy + k * prior[:, 1]) / denom, prior[:, 1])
        out = _clip_norm(np.stack([rx, ry], axis=1), bound)
        return out.reshape(mesh.rows, mesh.cols, 2)

    def _links(self, feats: Features, motion: FrameMotion) -> tuple[NeighbourLink, ...]:
        """Neighbours t-1, t-2, ... while the match ratio holds (adaptive temporal range)."""
        comp = self.cfg.completion
        links: list[NeighbourLink] = []
        history = list(self._history)
        for k in range(1, len(history) + 1):
            last = self._last_fit if k == 1 else None
            n = comp.range_features
            fit = (
                last
                if last is not None
                else self._matcher.fit(feats.strongest(n), history[-k].strongest(n))
            )
            if fit.homography is None or fit.inliers < comp.min_matches:
                break
            if fit.ratio < comp.match_ratio:
                break
            links.append(NeighbourLink(-k, fit.ratio, conjugate(fit.homography, self._a)))
        return tuple(links)


def _clip_norm(v: NDArray[np.float64], bound: float) -> NDArray[np.float64]:
    """Rows of v (N, 2) scaled down to at most ``bound`` in length."""
    n = np.linalg.norm(v, axis=1, keepdims=True)
    return np.asarray(v * np.minimum(1.0, bound / np.maximum(n, 1e-12)), dtype=np.float64)


def _with_links(m: FrameMotion, links: tuple[NeighbourLink, ...]) -> FrameMotion:
    return FrameMotion(
        m.index, m.ok, m.to_previous, m.homography, m.cell_residual, m.saliency, m.features,
        m.matches, m.inliers, links,
    )  # fmt: skip
