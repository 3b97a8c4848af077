"""Corner detection and pyramidal Lucas-Kanade tracking.

Everything here works at the processing resolution (docs/CONVENTIONS.md): a grayscale
image of width ``TrackerConfig.proc_width`` (``service.engine.image.prepare``). Points are
(N, 2) float32 arrays in processing-resolution pixels, the layout OpenCV's KLT functions use.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from service.arrays import Points
from service.engine.config import TrackerConfig
from service.engine.image import Gray

_LK_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)


def detect_corners(img: Gray, cfg: TrackerConfig, max_corners: int | None = None) -> Points:
    """Shi-Tomasi corners, (N, 2) float32 with N <= max_corners (default cfg.max_corners)."""
    pts = cv2.goodFeaturesToTrack(
        img,
        maxCorners=max_corners or cfg.max_corners,
        qualityLevel=cfg.quality_level,
        minDistance=cfg.min_distance,
        blockSize=7,
    )
    if pts is None:
        return np.empty((0, 2), np.float32)
    return np.asarray(pts.reshape(-1, 2), dtype=np.float32)


@dataclass(frozen=True, slots=True)
class Tracks:
    """Result of tracking ``src`` points from one image into another.

    src, dst: (N, 2) float32 corresponding points (only successfully tracked ones);
    err: (N,) float32 LK matching error (mean absolute intensity difference per window px);
    index: (N,) intp position of each track in the point set that was tracked.
    """

    src: Points
    dst: Points
    err: NDArray[np.float32]
    index: NDArray[np.intp]

    def __len__(self) -> int:
        return int(self.src.shape[0])

    def select(self, keep: NDArray[np.bool_]) -> Tracks:
        """The tracks where ``keep`` ((N,) bool) is true."""
        return Tracks(self.src[keep], self.dst[keep], self.err[keep], self.index[keep])

    def best(self, n: int) -> Tracks:
        """The ``n`` tracks with the lowest LK error (stable order: ties keep index order)."""
        if len(self) <= n:
            return self
        keep = np.sort(np.argsort(self.err, kind="stable")[:n])
        return Tracks(self.src[keep], self.dst[keep], self.err[keep], self.index[keep])


class FeatureTracker(Protocol):
    """Tracks points from ``prev`` into ``nxt``; ``guess`` is the predicted position."""

    def track(
        self,
        prev: Gray,
        nxt: Gray,
        pts: Points,
        guess: Points | None = None,
        levels: int | None = None,
    ) -> Tracks: ...


@dataclass(frozen=True, slots=True)
class LKTracker:
    """Pyramidal Lucas-Kanade (cv2.calcOpticalFlowPyrLK) with optional initial flow."""

    cfg: TrackerConfig

    def track(
        self,
        prev: Gray,
        nxt: Gray,
        pts: Points,
        guess: Points | None = None,
        levels: int | None = None,
    ) -> Tracks:
        """Track ``pts`` from ``prev`` into ``nxt``; ``levels`` overrides cfg.lk_levels."""
        if pts.shape[0] == 0:
            empty = np.empty((0, 2), np.float32)
            return Tracks(empty, empty, np.empty(0, np.float32), np.empty(0, np.intp))
        win = (self.cfg.lk_window, self.cfg.lk_window)
        flags = 0
        init = None
        if guess is not None:
            init = np.ascontiguousarray(guess, dtype=np.float32).reshape(-1, 1, 2)
            flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        p0 = np.ascontiguousarray(pts, dtype=np.float32).reshape(-1, 1, 2)
        p1, status, err = cv2.calcOpticalFlowPyrLK(
            prev,
            nxt,
            p0,
            init,
            winSize=win,
            maxLevel=self.cfg.lk_levels if levels is None else levels,
            criteria=_LK_CRITERIA,
            flags=flags,
        )
        p1 = p1.reshape(-1, 2)
        err = err.reshape(-1)
        h, w = nxt.shape
        ok = (
            (status.reshape(-1) == 1)
            & np.isfinite(p1).all(axis=1)
            & (p1[:, 0] >= 0)
            & (p1[:, 1] >= 0)
            & (p1[:, 0] <= w - 1)
            & (p1[:, 1] <= h - 1)
        )
        return Tracks(
            pts[ok],
            np.asarray(p1[ok], np.float32),
            np.asarray(err[ok], np.float32),
            np.flatnonzero(ok).astype(np.intp),
        )
