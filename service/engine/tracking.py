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


_BLOCK = 7
"""Shi-Tomasi's neighbourhood (px), with OpenCV's 3x3 Sobel derivatives."""
_FLOOR_STEP = 3
"""The median response (:func:`weak_corners`) reads every third row and column."""


def detect_corners(img: Gray, cfg: TrackerConfig, max_corners: int | None = None) -> Points:
    """Shi-Tomasi corners, (N, 2) float32 with N <= max_corners (default cfg.max_corners)."""
    pts = cv2.goodFeaturesToTrack(
        img,
        maxCorners=max_corners or cfg.max_corners,
        qualityLevel=cfg.quality_level,
        minDistance=cfg.min_distance,
        blockSize=_BLOCK,
    )
    if pts is None:
        return np.empty((0, 2), np.float32)
    return np.asarray(pts.reshape(-1, 2), dtype=np.float32)


def weak_corners(img: Gray, pts: Points, factor: float) -> NDArray[np.bool_]:
    """Which of ``pts`` (corners of ``img`` from :func:`detect_corners`, integer
    positions) respond less than ``factor`` x the image's median Shi-Tomasi response.

    OpenCV's threshold is relative to the strongest response, so on ground with nothing
    to track the detector returns the image's noise. On such ground the median response
    is the noise's own (in the detector's units, whatever the noise's level and its
    spatial correlation after the downscaling), and noise alone reaches 2.8-5.0 x its
    median over the processing image (texture-poor synthetic ground with noise of 1-12
    grey levels, 640x360 to 1920x1080: none left at 5 of 200). The corners of textured
    views stand far above their median (all 200 at 5, every real clip and every clip of
    the synthetic sweep). A fine random texture (grass, gravel) is as weak by this
    measure as noise, and one image cannot tell them apart: whether a weak corner is the
    ground or its noise shows only in whether it is there again in the next frame
    (:func:`matches_its_patch`)."""
    if factor <= 0.0 or len(pts) == 0:
        return np.zeros(len(pts), dtype=bool)
    eig = cv2.cornerMinEigenVal(img, _BLOCK, ksize=3)  # goodFeaturesToTrack's response
    floor = factor * float(np.median(eig[::_FLOOR_STEP, ::_FLOOR_STEP]))
    y, x = _pixels(pts, img.shape)
    return np.asarray(eig[y, x] < floor, dtype=bool)


def _pixels(pts: Points, shape: tuple[int, ...]) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """(rows, columns) of the pixels nearest ``pts`` in an image of ``shape``."""
    h, w = shape[:2]
    x = np.clip(np.rint(pts[:, 0]).astype(np.intp), 0, w - 1)
    y = np.clip(np.rint(pts[:, 1]).astype(np.intp), 0, h - 1)
    return y, x


def patch_std(img: Gray, pts: Points, window: int) -> NDArray[np.float32]:
    """Standard deviation of the grey levels of ``img`` in the ``window`` x ``window``
    patch around each of ``pts`` (what LK matches): (N,) float32."""
    if len(pts) == 0:
        return np.empty(0, np.float32)
    g = img.astype(np.float32)
    mean = cv2.boxFilter(g, -1, (window, window), borderType=cv2.BORDER_REFLECT)
    sq = cv2.boxFilter(g * g, -1, (window, window), borderType=cv2.BORDER_REFLECT)
    y, x = _pixels(pts, img.shape)
    var = sq[y, x] - mean[y, x] ** 2
    return np.asarray(np.sqrt(np.maximum(var, 0.0)), dtype=np.float32)


MATCH_RATIO = 0.5
"""A track matches its patch when LK's error (the mean absolute grey-level difference
over the window) is at most this share of the patch's own standard deviation. A track
of a noise corner into another frame compares two draws of the noise: 0.87 of the std
(median; 0.58 at the 10th percentile, 200 corners of texture-poor ground with noise of
3 grey levels, 30 frames); the tracks of the ground's corners, even of a fine random
texture, 0.05-0.43 (median; 0.23-0.3 at the 90th percentile on the synthetic clips)."""


def matches_its_patch(tracks: Tracks, std: NDArray[np.float32]) -> NDArray[np.bool_]:
    """Which ``tracks`` match their source patch (:data:`MATCH_RATIO`), ``std`` the patch
    std of every point that was tracked (indexed by ``tracks.index``)."""
    return np.asarray(tracks.err <= MATCH_RATIO * std[tracks.index], dtype=bool)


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
