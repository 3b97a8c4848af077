"""Direct (intensity-based) registration to the reference: the fallback for texture-poor
ground, where too few corners exist for KLT (docs/CONVENTIONS.md, "Estimators").

ECC (the enhanced correlation coefficient of ``cv2.findTransformECC``, homography motion,
solved inverse-compositionally against the fixed reference: :mod:`service.engine.ecc`)
aligns the frame's grey image to the reference's at a low resolution
(``DirectConfig.width``), starting from a guess, coarse to fine over two levels; ECC
maximises the correlation coefficient, so a global gain or offset of the light does not
bias it. Moving objects are masked: pixels whose difference to the reference under the
starting guess is an outlier (beyond 4 robust sigmas, at least 8 grey levels, dilated) are
left out from the start, and the finest level is solved again with the mask of the
solution. The result is a registration like KLT's (frame px -> reference px, at
processing resolution); its quality is the final correlation coefficient. The reference's
ECC templates and its blurred image for the movers' mask are derived once per reference
(``__derived__``: left out of an exported state, rebuilt at the first use).

Measured on a texture-poor synthetic clip (smooth ground, 3-5 corners, KLT finds no
registration), with OpenCV's solver: 0.88 px mean at 576 px, 1.5 at 288, 2.5 at 144. With
the inverse-compositional solver (2026-12-25, SYNTHETIC 1280x720 featureless ground with
noise of 3 grey levels, 10 s): 0.275 px mean instead of 0.465, and the direct estimate of a
frame about 21 ms instead of 62.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import cv2
import numpy as np

from service.arrays import F32, U8, Matrix
from service.engine.config import DirectConfig
from service.engine.ecc import EccTemplate, align
from service.engine.geometry import Scaling
from service.engine.image import Gray, proc_size

_LEVELS = 2
EPS = 1e-4
"""ECC stops when an iteration changes the correlation coefficient by less than this."""
PROBE_MARGIN = 0.1
"""A start whose coarse level ends this far below ``min_cc`` is given up there: its finer
levels (three quarters of its cost) are not run. The coarse correlation is no bound on
the fine one (movers masked under the solution raised 0.785 at the coarse level to 0.982
on the real hand-held close-up clip), but every start that reached ``min_cc`` there began
at 0.78 or more, and the starts on a view that is gone end at 0.2-0.6."""


@dataclass(frozen=True, slots=True)
class DirectEstimate:
    """matrix: (3, 3) proc px frame -> reference, or None; cc: correlation coefficient of
    the final solution (-1 when it failed); support: share of pixels used (movers masked)."""

    matrix: Matrix | None
    cc: float
    support: float


class DirectRegistration:
    """ECC registration of processing images to a fixed reference (one per reference)."""

    __derived__: ClassVar[frozenset[str]] = frozenset({"_templates", "_ref_blurred"})
    """Rebuilt from the reference pyramid when None (engine/state.py leaves them out)."""

    def __init__(self, cfg: DirectConfig) -> None:
        self._cfg = cfg
        # uint8 (what the resize of a uint8 image gives): a quarter of the float32 bytes in
        # an exported state (failover), converted per estimate
        self._ref: list[U8] = []
        self._scalings: list[Scaling] = []
        self._templates: list[EccTemplate] | None = None  # per level, built at first use
        self._ref_blurred: F32 | None = None  # the finest level, for the movers' mask

    def set_reference(self, gray: Gray) -> None:
        """``gray``: the reference's (h, w) uint8 grey processing image."""
        h, w = gray.shape
        size = proc_size(w, h, self._cfg.width)
        self._scalings = []
        self._ref = []
        self._templates = None
        self._ref_blurred = None
        for lv in range(_LEVELS):
            f = 2 ** (_LEVELS - 1 - lv)
            lw, lh = max(16, size[0] // f), max(16, size[1] // f)
            self._scalings.append(Scaling((w, h), (lw, lh)))
            small = cv2.resize(gray, (lw, lh), interpolation=cv2.INTER_AREA)
            self._ref.append(np.asarray(small, np.uint8))

    def estimate(self, gray: Gray, guess: Matrix | None) -> DirectEstimate:
        """Register ``gray`` ((h, w) uint8, processing resolution) to the reference from
        ``guess`` (proc px frame -> reference, None: the identity)."""
        if not self._ref:
            return DirectEstimate(None, -1.0, 0.0)
        r = np.eye(3) if guess is None else np.asarray(guess, dtype=np.float64)
        try:
            warp: Matrix = np.asarray(np.linalg.inv(r), dtype=np.float64)  # ref px -> frame px
            imgs = [
                np.asarray(cv2.resize(gray, s.proc, interpolation=cv2.INTER_AREA), np.float32)
                for s in self._scalings
            ]
            fine = self._scalings[-1]
            finest = _LEVELS - 1
            # movers first: outliers of the difference under the start, then under each
            # solution (a car covering a quarter of a low-texture view otherwise wins)
            mask = self._movers(imgs[-1], fine.to_proc(warp))
            cc = -1.0
            for lv, (img, s) in enumerate(zip(imgs, self._scalings, strict=True)):
                level_mask = None
                if mask is not None:
                    level_mask = np.asarray(
                        cv2.resize(mask, s.proc, interpolation=cv2.INTER_NEAREST), np.uint8
                    )
                cc, w_small = self._ecc(lv, img, s.to_proc(warp), level_mask)
                warp = s.to_full(w_small)
                if lv < finest and cc < self._cfg.min_cc - PROBE_MARGIN:
                    return DirectEstimate(None, float(cc), 0.0)  # no finer level reaches it
            refined = self._movers(imgs[-1], fine.to_proc(warp))
            support = 1.0 if refined is None else float(np.count_nonzero(refined)) / refined.size
            if refined is not None:
                cc, w_small = self._ecc(finest, imgs[-1], fine.to_proc(warp), refined)
                warp = fine.to_full(w_small)
            m = np.linalg.inv(warp)
        except (cv2.error, np.linalg.LinAlgError):
            return DirectEstimate(None, -1.0, 0.0)
        if not np.all(np.isfinite(m)) or abs(m[2, 2]) < 1e-12:
            return DirectEstimate(None, -1.0, 0.0)
        return DirectEstimate(np.asarray(m / m[2, 2], dtype=np.float64), float(cc), support)

    def _ecc(self, level: int, img: F32, warp: Matrix, mask: U8 | None) -> tuple[float, Matrix]:
        """ECC of ``img`` against the reference's ``level`` (0: coarsest) from ``warp``
        (reference px -> frame px at that level): (correlation, warp)."""
        cfg = self._cfg
        iters = cfg.iterations
        if level < _LEVELS - 1:
            iters = max(10, iters // 2)
        if self._templates is None:
            self._templates = [EccTemplate.of(ref) for ref in self._ref]
        cc, m = align(self._templates[level], img, warp, mask, iters, EPS)
        if not cfg.min_cc - PROBE_MARGIN <= cc < cfg.strong_cc:
            return cc, m
        # Not strong: OpenCV's forward-additive solver goes on from there. It re-linearises
        # at the frame on every iteration, where the inverse-compositional step keeps the
        # reference's Jacobian, and converges in fewer iterations far from the reference
        # (a real hand-held close-up, corners 30-55 px from the start: 0.82 where the
        # inverse compositional reached 0.77 in the same 40 iterations).
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iters, EPS)
        full = np.full(img.shape, 255, np.uint8) if mask is None else mask
        ref = np.asarray(self._ref[level], np.float32)
        try:
            cc2, m2 = cv2.findTransformECC(
                ref, img, m.astype(np.float32), cv2.MOTION_HOMOGRAPHY, crit, full, 3
            )
        except cv2.error:
            return cc, m
        return (float(cc2), np.asarray(m2, np.float64)) if cc2 > cc else (cc, m)

    def _movers(self, img: F32, warp: Matrix) -> U8 | None:
        """uint8 mask (255 = static background) in frame coordinates, or None when nothing
        moves: outliers of |reference - frame warped into the reference| (at the finest
        level), dilated."""
        if self._ref_blurred is None:
            ref = np.asarray(self._ref[-1], np.float32)
            self._ref_blurred = np.asarray(cv2.GaussianBlur(ref, (0, 0), 3.0), np.float32)
        h, w = self._ref_blurred.shape
        inverse = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        back = cv2.warpPerspective(img, warp, (w, h), flags=inverse)
        nearest = cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP
        covered = cv2.warpPerspective(np.ones(img.shape, np.uint8), warp, (w, h), flags=nearest)
        keep = covered > 0
        if int(keep.sum()) < 64:
            return None
        # blurred, so that a few px of misalignment of fine texture do not look like movers
        d = np.asarray(cv2.GaussianBlur(np.asarray(back, np.float32), (0, 0), 3.0), np.float32)
        d -= self._ref_blurred
        # robust statistics of every other row and column: a quarter of the pixels, about
        # the same median and deviation (the field is smooth at the blur's scale)
        sample = d[::2, ::2][keep[::2, ::2]]
        if sample.size < 16:
            return None
        med = float(np.median(sample))
        mad = float(np.median(np.abs(sample - med)))
        d -= med
        thr = max(8.0, 4.0 * 1.4826 * mad)
        out_ref = ((np.abs(d) > thr) & keep).astype(np.uint8)
        if not 0.002 <= out_ref.mean() <= 0.5:  # nothing moves, or the guess is far off
            return None
        grown = cv2.dilate(out_ref, np.ones((5, 5), np.uint8))
        # into frame coordinates: the mask ECC takes is the input image's
        movers = cv2.warpPerspective(
            grown, warp, (img.shape[1], img.shape[0]), flags=cv2.INTER_NEAREST
        )
        return np.asarray(np.where(movers > 0, 0, 255), dtype=np.uint8)
