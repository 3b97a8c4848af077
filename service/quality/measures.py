"""The paper's quality measures (Section 5.3) of a registered / stabilized video.

All work on output views at processing resolution (:mod:`service.quality.view`):

- **fd** (frame displacement, registration): 200 Shi-Tomasi corners detected once in the
  warped *reference* frame (inside its valid area), tracked to the current warped frame with
  pyramidal Lucas-Kanade; points not found, or landing outside the current valid area, are
  dropped; the 100 best by LK error are kept; fd = median displacement of those points.
  Measured at processing resolution and **reported in full-resolution px** (``px_scale``).
- **mpvd** (mean pixel value difference, stability): mean of |g_i - g_{i-1}| over the pixels
  valid in both consecutive warped grayscale frames; 8-bit values as floats, range 0..255.
- **fgr** (foreground ratio): share of valid pixels that ViBe (published defaults, see
  :mod:`service.quality.vibe`) labels foreground on the warped video, in [0, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from service.arrays import U8, BoolMask
from service.engine.image import to_gray
from service.quality.vibe import ViBe
from service.quality.view import WarpedFrame

_LK_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)


@dataclass(frozen=True, slots=True)
class FdParams:
    """Corner detection and LK tracking of the fd measure (processing-resolution px)."""

    n_corners: int = 200
    n_best: int = 100
    quality_level: float = 0.01
    min_distance: float = 8.0
    lk_window: int = 21
    lk_levels: int = 3


class FrameDisplacement:
    """fd against a fixed (warped) reference frame; corners are detected once.

    reference: (h, w) gray uint8 at processing resolution; reference_valid: (h, w) bool or
    None; ``px_scale``: full-res px per processing px (``1 / s``), applied to the result.
    """

    def __init__(
        self,
        reference: U8,
        reference_valid: BoolMask | None = None,
        *,
        px_scale: float = 1.0,
        params: FdParams | None = None,
    ) -> None:
        self.params = params or FdParams()
        self.px_scale = float(px_scale)
        self._ref = to_gray(reference)
        mask = None
        if reference_valid is not None:
            eroded = cv2.erode(reference_valid.astype(np.uint8), np.ones((7, 7), np.uint8))
            mask = np.asarray(eroded * 255, dtype=np.uint8)
        pts = cv2.goodFeaturesToTrack(
            self._ref,
            maxCorners=self.params.n_corners,
            qualityLevel=self.params.quality_level,
            minDistance=self.params.min_distance,
            mask=mask,
        )
        self._pts = np.zeros((0, 1, 2), np.float32) if pts is None else np.asarray(pts, np.float32)

    @property
    def n_corners(self) -> int:
        """Corners found in the reference (at most ``params.n_corners``)."""
        return len(self._pts)

    def __call__(self, current: U8, current_valid: BoolMask | None = None) -> float:
        """fd of ``current`` ((h, w) gray uint8) in full-res px; NaN when nothing tracked."""
        cur = to_gray(current)
        if len(self._pts) == 0 or cur.shape != self._ref.shape:
            return math.nan
        p = self.params
        nxt, status, err = cv2.calcOpticalFlowPyrLK(
            self._ref,
            cur,
            self._pts,
            None,
            winSize=(p.lk_window, p.lk_window),
            maxLevel=p.lk_levels,
            criteria=_LK_CRITERIA,
        )
        ok = status.ravel() == 1
        q = nxt.reshape(-1, 2)
        finite = np.asarray(np.isfinite(q).all(axis=1), dtype=bool)
        ok &= finite
        q = np.where(finite[:, None], q, 0.0)
        if current_valid is not None:
            h, w = cur.shape
            xi = np.clip(np.rint(q[:, 0]), 0, w - 1).astype(np.intp)
            yi = np.clip(np.rint(q[:, 1]), 0, h - 1).astype(np.intp)
            inside = (q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h - 1)
            ok &= inside & current_valid[yi, xi]
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            return math.nan
        best = idx[np.argsort(err.ravel()[idx], kind="stable")[: p.n_best]]
        disp = np.linalg.norm(q[best] - self._pts.reshape(-1, 2)[best], axis=1)
        return float(np.median(disp)) * self.px_scale


def frame_displacement(
    reference: U8,
    current: U8,
    *,
    reference_valid: BoolMask | None = None,
    current_valid: BoolMask | None = None,
    px_scale: float = 1.0,
    params: FdParams | None = None,
) -> float:
    """fd between two warped gray frames at the same resolution (see the module docstring);
    multiplied by ``px_scale`` (full-res px per px of these images). NaN if nothing tracked."""
    fd = FrameDisplacement(reference, reference_valid, px_scale=px_scale, params=params)
    return fd(current, current_valid)


def mpvd(
    previous: U8,
    current: U8,
    previous_valid: BoolMask | None = None,
    current_valid: BoolMask | None = None,
) -> float:
    """Mean |current - previous| (8-bit gray as float, 0..255) over pixels valid in both.

    previous, current: (h, w) uint8 gray (BGR is converted); masks: (h, w) bool or None (all
    valid). NaN when the two valid areas do not overlap."""
    a, b = to_gray(previous), to_gray(current)
    if a.shape != b.shape:
        raise ValueError(f"frame shapes differ: {a.shape} vs {b.shape}")
    diff = cv2.absdiff(a, b)
    both = np.ones(a.shape, dtype=bool)
    if previous_valid is not None:
        both &= previous_valid
    if current_valid is not None:
        both &= current_valid
    count = int(np.count_nonzero(both))
    if count == 0:
        return math.nan
    if count == both.size:
        return float(diff.mean(dtype=np.float64))
    return float(diff[both].mean(dtype=np.float64))


class RunningMean:
    """Mean of a stream of floats, NaN values ignored (counted in ``skipped``)."""

    def __init__(self) -> None:
        self.total = 0.0
        self.count = 0
        self.skipped = 0

    def add(self, value: float) -> None:
        if math.isfinite(value):
            self.total += value
            self.count += 1
        else:
            self.skipped += 1

    @property
    def mean(self) -> float:
        return self.total / self.count if self.count else math.nan


class StreamingMpvd:
    """Running mpvd of a stream of warped frames (one per feed in the service).

    ``update(gray, valid)`` returns the mpvd against the previous frame (NaN for the first);
    ``mean`` is the average over all updates so far."""

    def __init__(self) -> None:
        self._prev: WarpedFrame | None = None
        self.stats = RunningMean()

    def reset(self) -> None:
        self._prev = None
        self.stats = RunningMean()

    def update(self, gray: U8, valid: BoolMask | None = None) -> float:
        cur = WarpedFrame(to_gray(gray), np.ones(gray.shape[:2], bool) if valid is None else valid)
        prev, self._prev = self._prev, cur
        if prev is None or prev.gray.shape != cur.gray.shape:
            return math.nan
        value = mpvd(prev.gray, cur.gray, prev.valid, cur.valid)
        self.stats.add(value)
        return value

    @property
    def mean(self) -> float:
        return self.stats.mean


class ForegroundRatio:
    """fgr: share of valid pixels ViBe labels foreground, per frame (first frame: NaN, it
    initialises the model). ViBe at its published defaults unless ``vibe`` is given."""

    def __init__(self, vibe: ViBe | None = None) -> None:
        self.vibe = vibe or ViBe()
        self.stats = RunningMean()

    def update(self, gray: U8, valid: BoolMask | None = None) -> float:
        first = not self.vibe.initialized
        fg = self.vibe.apply(gray, valid)
        if first:
            return math.nan
        n_valid = fg.size if valid is None else int(np.count_nonzero(valid))
        value = int(np.count_nonzero(fg)) / n_valid if n_valid else math.nan
        self.stats.add(value)
        return value

    @property
    def mean(self) -> float:
        return self.stats.mean
