"""Image-based residual of an output frame against the clean reference view.

For a peer stabilizer the applied warps are unknown, so its registration error is measured
on the images: ``cv2.findTransformECC`` (MOTION_HOMOGRAPHY, coarse to fine) aligns each
output frame to the clean reference view (frame 0 rendered without cars or noise), with the
output's black borders masked. The result is the residual homography
``R: output px -> reference px``; a perfectly registered output has ``R = I`` and its
registration error is the mean grid displacement of ``R``.

The estimator is validated against Stillpoint's known warps in every run (the report's
"ECC disagreement"), and in ``tests/evaluation/test_ecc.py`` against constructed warps.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from service.arrays import Matrix
from service.engine.geometry import Scaling
from service.engine.image import to_gray
from service.evaluation.geometry import valid_mask


@dataclass(frozen=True, slots=True)
class EccEstimate:
    """residual: (3, 3) float64, output full-res px -> reference full-res px.

    ok: ECC converged with correlation >= the estimator's ``min_cc``. cc: the final
    enhanced correlation coefficient (1.0 = identical images up to gain and offset).
    """

    residual: Matrix
    ok: bool
    cc: float


class EccResidualEstimator:
    """Aligns output frames to a fixed clean reference view.

    reference: (H, W, 3) uint8 BGR or (H, W) uint8, full resolution, the view a perfect
    registration reproduces. work_width: width in px of the finest ECC level. levels:
    pyramid levels (each halves the width). border_px: extra erosion of the output's valid
    area at full resolution, px. min_cc: correlation below which a result is not ok.
    retry_below: correlation below which the feature-based initialisation is tried.
    foreground_refine: re-solve the finest level with outlier (moving-object) pixels masked.
    """

    def __init__(
        self,
        reference: NDArray[np.uint8],
        work_width: int = 512,
        levels: int = 3,
        iterations: int = 30,
        eps: float = 1e-3,
        border_px: int = 6,
        min_cc: float = 0.6,
        retry_below: float = 0.85,
        foreground_refine: bool = True,
    ) -> None:
        gray = to_gray(reference)
        self.height, self.width = gray.shape
        self.scale = min(1.0, work_width / self.width)
        self.levels = max(1, levels)
        self.iterations = iterations
        self.eps = eps
        self.border_px = border_px
        self.min_cc = min_cc
        self.retry_below = retry_below
        self.foreground_refine = foreground_refine
        self._ref = self._pyramid(gray)

    def _size(self, level: int) -> tuple[int, int]:
        f = self.scale / (2 ** (self.levels - 1 - level))
        return max(16, round(self.width * f)), max(16, round(self.height * f))

    def _scaling(self, level: int) -> Scaling:
        """Full resolution <-> pyramid level (cv2.resize INTER_AREA, pixel-centre exact)."""
        return Scaling((self.width, self.height), self._size(level))

    def _pyramid(self, gray: NDArray[np.uint8]) -> list[NDArray[np.float32]]:
        out = []
        for lv in range(self.levels):
            small = cv2.resize(gray, self._size(lv), interpolation=cv2.INTER_AREA)
            out.append(small.astype(np.float32))
        return out

    def estimate(self, frame: NDArray[np.uint8], init: Matrix | None = None) -> EccEstimate:
        """Residual of one output frame (same size as the reference).

        init: a residual guess (e.g. the previous frame's), output -> reference, full res.
        When ECC from ``init`` fails or ends below ``retry_below`` correlation (a wrong
        local optimum), it is rerun from an ORB + RANSAC initialisation and the better
        correlation wins.
        """
        gray = to_gray(frame)
        if gray.shape != (self.height, self.width):
            want = (self.height, self.width)
            raise ValueError(f"frame {gray.shape} differs from reference {want}")
        mask = valid_mask(gray, erode_px=self.border_px)
        pyr = self._pyramid(gray)
        m8 = mask.astype(np.uint8)
        masks: list[NDArray[np.uint8]] = [
            np.asarray(cv2.resize(m8, self._size(lv), interpolation=cv2.INTER_NEAREST), np.uint8)
            for lv in range(self.levels)
        ]
        start = np.eye(3) if init is None else init
        est = self._run(pyr, masks, start)
        if est.cc < self.retry_below:
            guess = self._feature_init(gray, mask)
            if guess is not None:
                alt = self._run(pyr, masks, guess)
                if alt.cc > est.cc:
                    est = alt
        if est.ok and self.foreground_refine:
            est = self._refine_without_foreground(pyr[-1], masks[-1], est)
        return est

    def _refine_without_foreground(
        self, out: NDArray[np.float32], mask: NDArray[np.uint8], est: EccEstimate
    ) -> EccEstimate:
        """Re-run the finest level with moving objects masked.

        Cars and other foreground are absent from the clean reference and pull ECC off by a
        fraction of a pixel. With the first estimate, the reference is warped into the
        output frame; pixels whose difference is an outlier (beyond 4 robust sigmas of the
        difference, at least 8 gray levels, dilated by 2 px) are masked and the finest level
        is solved again from that estimate.
        """
        lv = self.levels - 1
        scaling = self._scaling(lv)
        size = self._size(lv)
        w = scaling.to_proc(np.asarray(np.linalg.inv(est.residual), np.float64))
        ref_in_out = cv2.warpPerspective(self._ref[lv], w, size, flags=cv2.INTER_LINEAR)
        ones = np.full(out.shape, 255, np.uint8)
        covered = cv2.warpPerspective(ones, w, size, flags=cv2.INTER_NEAREST) > 0
        keep = (mask > 0) & covered
        if int(keep.sum()) < 64:
            return est
        d = out - np.asarray(ref_in_out, np.float32)
        d -= np.median(d[keep])
        mad = float(np.median(np.abs(d[keep])))
        thr = max(8.0, 4.0 * 1.4826 * mad)
        fg = (np.abs(d) > thr).astype(np.uint8)
        if fg[keep].mean() < 0.002:
            return est
        grown = cv2.dilate(fg, np.ones((5, 5), np.uint8))
        new_mask = (keep & (grown == 0)).astype(np.uint8)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, self.iterations, self.eps)
        try:
            cc, w_out = cv2.findTransformECC(
                self._ref[lv], out, w.astype(np.float32), cv2.MOTION_HOMOGRAPHY, crit, new_mask, 3
            )
        except cv2.error:
            return est
        res = np.linalg.inv(scaling.to_full(np.asarray(w_out, dtype=np.float64)))
        return EccEstimate(residual=res / res[2, 2], ok=bool(cc >= self.min_cc), cc=float(cc))

    def _run(
        self, pyr: list[NDArray[np.float32]], masks: list[NDArray[np.uint8]], residual: Matrix
    ) -> EccEstimate:
        # ECC's warp maps template (reference) coordinates to input (output) coordinates.
        warp_full: Matrix = np.asarray(np.linalg.inv(residual), dtype=np.float64)
        cc = -1.0
        try:
            for lv in range(self.levels):
                scaling = self._scaling(lv)
                w = scaling.to_proc(warp_full).astype(np.float32)
                iters = self.iterations if lv == self.levels - 1 else max(10, self.iterations // 2)
                crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iters, self.eps)
                cc, w_out = cv2.findTransformECC(
                    self._ref[lv], pyr[lv], w, cv2.MOTION_HOMOGRAPHY, crit, masks[lv], 3
                )
                warp_full = scaling.to_full(np.asarray(w_out, dtype=np.float64))
        except cv2.error:
            return EccEstimate(residual=residual, ok=False, cc=-1.0)
        res = np.linalg.inv(warp_full)
        res = res / res[2, 2]
        return EccEstimate(residual=res, ok=bool(cc >= self.min_cc), cc=float(cc))

    def _feature_init(self, gray: NDArray[np.uint8], mask: NDArray[np.bool_]) -> Matrix | None:
        size = self._size(self.levels - 1)
        ref = self._ref[-1].astype(np.uint8)
        out = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
        m = cv2.resize(mask.astype(np.uint8) * 255, size, interpolation=cv2.INTER_NEAREST)
        orb = cv2.ORB.create(2000)
        k1, d1 = orb.detectAndCompute(out, m)
        k2, d2 = orb.detectAndCompute(ref, None)
        if d1 is None or d2 is None or len(k1) < 12 or len(k2) < 12:
            return None
        matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(d1, d2)
        if len(matches) < 12:
            return None
        src = np.array([k1[m_.queryIdx].pt for m_ in matches], dtype=np.float32)
        dst = np.array([k2[m_.trainIdx].pt for m_ in matches], dtype=np.float32)
        h, inl = cv2.findHomography(src, dst, cv2.RANSAC, 3.0)
        if h is None or inl is None or int(inl.sum()) < 12:
            return None
        return self._scaling(self.levels - 1).to_full(h.astype(np.float64))
