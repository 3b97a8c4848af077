"""Video completion: fill what the stabilized view lost from other images (Section V.C).

The target is an output frame with a validity mask (where its own input covers it) and its
coarse sampling map ``base`` (output px -> *base* px). Every :class:`CompletionSource` is
an image with an optional validity mask and a homography from base px to its own px; the
sources are tried in the caller's priority order (for the offline stabilizer: the frames of
the adaptive temporal range, nearest first) until the hole is covered:

1. each source is read through ``to_source o base`` with bicubic interpolation (Eq. 6-10:
   16 neighbours; OpenCV's kernel has a = -0.75 where Eq. 10 has a = -1);
2. what no source covers is extrapolated smoothly (push-pull normalised convolution at a
   quarter of the resolution) when enabled, else left black;
3. the layers are composited back to front, each with an alpha that ramps up smoothly
   (cubic smoothstep) over ``seam_px`` inside its own coverage, so every seam, including
   the one along the frame's own border, is a blend rather than a cut.

For the live service the same function completes a frame from "a registered background
image + its validity mask": one source with ``to_source`` the background's registration.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from service.emd.config import CompletionConfig
from service.emd.geometry import Mat3
from service.emd.render import CoarseMap, Image, MapGrid, compose, inside, remap

Mask = NDArray[np.uint8]  # (H, W) uint8, 255 = valid

#: bicubic reads 2 px on each side of the sample; stay 1.5 px inside a source
_CUBIC_MARGIN = 1.5
#: push-pull runs at 1 / _PP_SCALE of the resolution (the fill is smooth anyway)
_PP_SCALE = 4


@dataclass(frozen=True, slots=True)
class CompletionSource:
    """An image that may fill the target's holes.

    image: (h, w, 3) uint8 BGR. to_source: (3, 3) float64, base px -> image px.
    valid: (h, w) uint8, 255 where ``image`` has content; None = all of it.
    """

    image: Image
    to_source: Mat3
    valid: Mask | None = None


@dataclass(frozen=True, slots=True)
class Completion:
    """The completed frame. filled / extrapolated: shares of the frame's pixels filled from
    sources / by extrapolation. used: sources that contributed."""

    image: Image
    filled: float
    extrapolated: float
    used: int


def smoothstep(x: NDArray[np.float32]) -> NDArray[np.float32]:
    """3x^2 - 2x^3 on [0, 1] (0 and 1 outside): the blend profile across a seam."""
    c = np.clip(x, 0.0, 1.0)
    return np.asarray(c * c * (3.0 - 2.0 * c), dtype=np.float32)


def push_pull(image: Image, known: Mask) -> Image:
    """``image`` with its unknown pixels (``known == 0``) filled by push-pull interpolation
    (normalised convolution over a Gaussian pyramid). Known pixels are returned unchanged."""
    h, w = known.shape
    small = (max(1, w // _PP_SCALE), max(1, h // _PP_SCALE))
    m = known.astype(np.float32) / 255.0
    c = image.astype(np.float32) * m[..., None]
    cs = [cv2.resize(c, small, interpolation=cv2.INTER_AREA)]
    ws = [cv2.resize(m, small, interpolation=cv2.INTER_AREA)]
    while min(cs[-1].shape[:2]) > 2 and float(ws[-1].min()) <= 1e-3:
        cs.append(cv2.pyrDown(cs[-1]))
        ws.append(cv2.pyrDown(ws[-1]))
    est = cs[-1] / np.maximum(ws[-1], 1e-6)[..., None]
    for lvl in range(len(cs) - 2, -1, -1):
        size = (cs[lvl].shape[1], cs[lvl].shape[0])
        up = cv2.pyrUp(est, dstsize=size)
        a = np.clip(ws[lvl] * 4.0, 0.0, 1.0)[..., None]  # trust a level once it is 1/4 known
        own = cs[lvl] / np.maximum(ws[lvl], 1e-6)[..., None]
        est = a * own + (1.0 - a) * up
    full = cv2.resize(est, (w, h), interpolation=cv2.INTER_LINEAR)
    out = image.copy()
    hole = known == 0
    out[hole] = np.clip(full[hole], 0, 255).astype(np.uint8)
    return out


class Completer:
    """Fills holes of output frames of one size (the grid's)."""

    def __init__(self, cfg: CompletionConfig, grid: MapGrid) -> None:
        self.cfg = cfg
        self.grid = grid

    def _alpha(self, mask: Mask) -> NDArray[np.float32]:
        if self.cfg.seam_px == 0:
            return (mask > 0).astype(np.float32)
        dist = cv2.distanceTransform(mask, cv2.DIST_L2, 3)
        return smoothstep(dist / np.float32(self.cfg.seam_px))

    def complete(
        self, image: Image, valid: Mask, base: CoarseMap, sources: Sequence[CompletionSource]
    ) -> Completion:
        """Complete ``image`` ((H, W, 3) uint8, ``valid`` its (H, W) uint8 mask) from
        ``sources`` in priority order; ``base``: the output's coarse map (output px ->
        base px) on this completer's grid."""
        hole = valid == 0
        n_px = hole.size
        n_hole = int(hole.sum())
        if n_hole == 0:
            return Completion(image, 0.0, 0.0, 0)
        remaining = hole.copy()
        layers: list[tuple[Image, Mask]] = []
        for src in sources:
            dense = self.grid.upsample(compose(src.to_source, base))
            sh, sw = src.image.shape[:2]
            cov = inside(dense, sw, sh, _CUBIC_MARGIN)
            if src.valid is not None:
                got = remap(src.valid, dense, cv2.INTER_NEAREST)
                cov = np.asarray(cv2.bitwise_and(cov, got), dtype=np.uint8)
            take = remaining & (cov > 0)
            if not take.any():
                continue
            layers.append((remap(src.image, dense, cv2.INTER_CUBIC), cov))
            remaining &= cov == 0
            if not remaining.any():
                break
        n_left = int(remaining.sum())
        filled = (n_hole - n_left) / n_px

        # the hard composite (priority order) feeds the extrapolation of what is left
        hard = image.copy()
        known = valid.copy()
        for img, cov in layers:
            new = (cov > 0) & (known == 0)
            hard[new] = img[new]
            known[new] = 255
        extrapolated = 0.0
        if n_left and self.cfg.extrapolate:
            hard = push_pull(hard, known)
            extrapolated = n_left / n_px
        if not layers and not extrapolated:
            return Completion(image, 0.0, 0.0, 0)

        # back to front: extrapolation, farthest source ... nearest source, the frame itself
        out = hard
        for img, cov in [*reversed(layers), (image, valid)]:
            a = self._alpha(cov)
            out = np.asarray(cv2.blendLinear(img, out, a, 1.0 - a), dtype=np.uint8)
        return Completion(out, filled, extrapolated, len(layers))
