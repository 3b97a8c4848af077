"""SIFT keypoints on a downscaled grey image, ratio-test matching, MSAC homographies.

Everything here works at the processing resolution (proc px); :mod:`service.emd.motion`
moves the results to full resolution.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from service.arrays import U8 as Frame
from service.arrays import U8 as Gray
from service.arrays import Matrix as Mat3
from service.emd.config import MotionConfig


def proc_size(width: int, height: int, proc_width: int) -> tuple[int, int]:
    """(w, h) of the processing image of a (width, height) frame; never upsampled."""
    w = min(proc_width, width)
    return w, max(1, round(height * w / width))


def to_proc_gray(frame: Frame, size: tuple[int, int]) -> Gray:
    """(H, W, 3) uint8 BGR (or (H, W) grey) -> (h, w) uint8 grey at ``size`` (INTER_AREA)."""
    gray = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    if (gray.shape[1], gray.shape[0]) != size:
        gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
    return np.asarray(gray, dtype=np.uint8)


@dataclass(frozen=True, slots=True)
class Features:
    """SIFT keypoints of one image, strongest first. points: (N, 2) float32 proc px;
    descriptors: (N, 128) float32."""

    points: NDArray[np.float32]
    descriptors: NDArray[np.float32]

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def strongest(self, n: int) -> Features:
        """The n strongest keypoints (detect() sorts them by SIFT response)."""
        return Features(self.points[:n], self.descriptors[:n])


@dataclass(frozen=True, slots=True)
class PairFit:
    """An MSAC homography between two feature sets, ``a`` -> ``b`` (proc px).

    matches: ratio-test matches. src, dst: (M, 2) float64 matched points in a and b.
    inlier: (M,) bool, within the MSAC threshold. homography: None when fewer than
    ``min_inliers`` survive.
    """

    matches: int
    src: NDArray[np.float64]
    dst: NDArray[np.float64]
    inlier: NDArray[np.bool_]
    homography: Mat3 | None

    @property
    def inliers(self) -> int:
        return int(self.inlier.sum())

    @property
    def ratio(self) -> float:
        """Share of the ratio-test matches that agree with the homography (0 when none)."""
        return self.inliers / self.matches if self.matches else 0.0


class SiftMatcher:
    """SIFT detection and matching with one configuration (not thread-safe)."""

    def __init__(self, cfg: MotionConfig) -> None:
        self.cfg = cfg
        self._sift = cv2.SIFT_create(nfeatures=cfg.max_features)  # type: ignore[attr-defined]
        self._bf = cv2.BFMatcher(cv2.NORM_L2)
        p = cv2.UsacParams()
        p.score = cv2.SCORE_METHOD_MSAC
        p.sampler = cv2.SAMPLING_UNIFORM
        p.threshold = cfg.msac_threshold
        p.confidence = cfg.msac_confidence
        p.maxIterations = cfg.msac_max_iters
        p.isParallel = False
        p.randomGeneratorState = 0  # deterministic: the same clip gives the same path
        self._usac = p

    def detect(self, gray: Gray, mask: NDArray[np.uint8] | None = None) -> Features:
        """SIFT keypoints of ``gray`` (at most ``max_features``), inside ``mask`` if given."""
        kps, desc = self._sift.detectAndCompute(gray, mask)
        if desc is None or not kps:
            return Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32))
        order = np.argsort([-k.response for k in kps], kind="stable")  # strongest first
        pts = np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 2)[order]
        return Features(pts, np.asarray(desc, dtype=np.float32)[order])

    def match(self, a: Features, b: Features) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """Indices (ia, ib) of the matches a -> b passing Lowe's ratio test."""
        if len(a) < 2 or len(b) < 2:
            empty = np.zeros(0, np.intp)
            return empty, empty
        pairs = self._bf.knnMatch(a.descriptors, b.descriptors, k=2)
        ia, ib = [], []
        for m in pairs:
            if len(m) == 2 and m[0].distance < self.cfg.ratio * m[1].distance:
                ia.append(m[0].queryIdx)
                ib.append(m[0].trainIdx)
        return np.asarray(ia, np.intp), np.asarray(ib, np.intp)

    def fit(self, a: Features, b: Features) -> PairFit:
        """Match ``a`` to ``b`` and fit the homography a -> b with MSAC (USAC framework)."""
        ia, ib = self.match(a, b)
        src = a.points[ia].astype(np.float64)
        dst = b.points[ib].astype(np.float64)
        n = len(ia)
        none = PairFit(n, src, dst, np.zeros(n, bool), None)
        if n < max(4, self.cfg.min_inliers):
            return none
        h, mask = cv2.findHomography(src, dst, self._usac)
        if h is None or mask is None or not np.all(np.isfinite(h)):
            return none
        inl = mask.ravel().astype(bool)
        if int(inl.sum()) < self.cfg.min_inliers:
            return PairFit(n, src, dst, inl, None)
        return PairFit(n, src, dst, inl, np.asarray(h / h[2, 2], dtype=np.float64))
