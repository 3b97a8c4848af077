"""Video completion: fill what the stabilized view lost from other images (Section V.C).

The target is an output frame rendered from its own source (``own``) through a dense
sampling map ``base`` (output px -> base px; the own source and every other
:class:`CompletionSource` carry a homography base px -> their px and an optional validity
mask). Only the *work set* is touched: the output pixels that read outside the own source or
lie within ``seam_px`` of such a pixel (a few per cent of the frame), gathered into one
flat array, so every step costs in proportion to the hole, not the frame:

0. the work set is the hole dilated by ``seam_px`` (the frame's pixels that a seam may
   touch);
1. the sources are tried in the caller's priority order (for the offline stabilizer: the
   frames of the adaptive temporal range, nearest first) until the hole is covered; each
   is read with bicubic interpolation (Eq. 6-10: the 16 neighbours of the sample;
   OpenCV's kernel has a = -0.75 where Eq. 10 has a = -1);
2. what no source covers is extrapolated smoothly (push-pull normalised convolution at a
   quarter of the resolution) when enabled, else left black;
3. the layers are composited back to front, each with an alpha that ramps up smoothly
   (cubic smoothstep) over ``seam_px`` from the edge of its source, so every seam,
   the one along the frame's own border included, is a blend rather than a cut.

For the live service the same call completes a frame from "a registered background image +
its validity mask": one source whose ``to_source`` is the background's registration.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from service.arrays import F32
from service.arrays import U8 as Image
from service.arrays import U8 as Mask  # (H, W) uint8, 255 = valid
from service.arrays import Matrix as Mat3
from service.emd.config import CompletionConfig
from service.emd.render import DenseMap

#: push-pull runs at 1 / _PP_SCALE of the resolution (the fill is smooth anyway)
_PP_SCALE = 4
#: row width of the flat work set when it is read through cv2.remap
_ROW = 4096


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


def push_pull_field(image: Image, known: Mask) -> NDArray[np.float32]:
    """Push-pull interpolation (normalised convolution over a Gaussian pyramid) of the known
    pixels (``known > 0``) of ``image``, at 1 / _PP_SCALE of its resolution: an
    (h / 4, w / 4, C) float32 field, defined everywhere."""
    h, w = known.shape
    small = (max(1, w // _PP_SCALE), max(1, h // _PP_SCALE))
    pre = cv2.bitwise_and(image, image, mask=known)  # premultiplied by the 0/1 weight
    cs: list[F32] = [cv2.resize(pre, small, interpolation=cv2.INTER_AREA).astype(np.float32)]
    w0 = cv2.resize(known, small, interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    ws: list[F32] = [np.asarray(w0, dtype=np.float32)]
    while min(cs[-1].shape[:2]) > 2 and float(ws[-1].min()) <= 1e-3:
        cs.append(np.asarray(cv2.pyrDown(cs[-1]), dtype=np.float32))
        ws.append(np.asarray(cv2.pyrDown(ws[-1]), dtype=np.float32))
    est = cs[-1] / np.maximum(ws[-1], 1e-6)[..., None]
    for lvl in range(len(cs) - 2, -1, -1):
        size = (cs[lvl].shape[1], cs[lvl].shape[0])
        up = cv2.pyrUp(est, dstsize=size).reshape(cs[lvl].shape)
        a = np.clip(ws[lvl] * 4.0, 0.0, 1.0)[..., None]  # trust a level once it is 1/4 known
        own = cs[lvl] / np.maximum(ws[lvl], 1e-6)[..., None]
        est = a * own + (1.0 - a) * up
    return np.asarray(est, dtype=np.float32)


def push_pull(image: Image, known: Mask) -> Image:
    """``image`` with its unknown pixels (``known == 0``) filled by push-pull interpolation.
    Known pixels are returned unchanged."""
    h, w = known.shape
    field = np.clip(push_pull_field(image, known), 0, 255).astype(np.uint8)
    full = cv2.resize(field, (w, h), interpolation=cv2.INTER_LINEAR).reshape(image.shape)
    out = image.copy()
    hole = known == 0
    out[hole] = full[hole]
    return out


def edge_distance(pos: NDArray[np.float32], width: int, height: int) -> NDArray[np.float32]:
    """Distance (px) of positions (N, 2) from the edge of a (width, height) image, negative
    outside (0 on the outermost pixel centres)."""
    x, y = pos[:, 0], pos[:, 1]
    d = np.minimum(np.minimum(x, width - 1 - x), np.minimum(y, height - 1 - y))
    return np.asarray(d, dtype=np.float32)


def _project(h: Mat3, pos: NDArray[np.float32]) -> NDArray[np.float32]:
    if np.array_equal(h, np.eye(3)):
        return pos
    out = cv2.perspectiveTransform(pos.reshape(-1, 1, 2), h)
    return np.asarray(out, dtype=np.float32).reshape(-1, 2)


def _read(image: NDArray[np.uint8], pos: NDArray[np.float32], interpolation: int) -> NDArray[
    np.uint8
]:  # fmt: skip
    """Values of ``image`` at positions (N, 2): (N, C) uint8. Reads are only made inside
    the image; its edge is replicated for the kernel's outer taps (a bicubic read at the
    edge would otherwise mix in black). cv2.remap needs maps narrower than 32767 px, so
    the positions are laid out in rows of _ROW."""
    n = pos.shape[0]
    rows = -(-n // _ROW)
    grid = np.full((rows * _ROW, 2), -10.0, np.float32)
    grid[:n] = pos
    out = cv2.remap(
        image, grid.reshape(rows, _ROW, 2), None, interpolation, borderMode=cv2.BORDER_REPLICATE
    )
    channels = 1 if image.ndim == 2 else image.shape[2]
    return np.asarray(out, dtype=np.uint8).reshape(-1, channels)[:n]


@dataclass(frozen=True, slots=True)
class _Layer:
    values: NDArray[np.uint8]  # (N, 3)
    alpha: NDArray[np.float32]  # (N,)
    cover: NDArray[np.bool_]  # (N,)


class Completer:
    """Fills the holes of output frames (any size; ``cfg``: seam width, extrapolation)."""

    def __init__(self, cfg: CompletionConfig) -> None:
        self.cfg = cfg

    def _layer(
        self,
        src: CompletionSource,
        base_pos: NDArray[np.float32],
    ) -> tuple[NDArray[np.float32], NDArray[np.bool_], NDArray[np.float32]]:
        """(positions in src, coverage, alpha) of the work set in one source."""
        pos = _project(src.to_source, base_pos)
        h, w = src.image.shape[:2]
        ed = edge_distance(pos, w, h)
        cover = ed >= 0
        if src.valid is not None:
            cover &= _read(src.valid, pos, cv2.INTER_NEAREST)[:, 0] > 0
        if self.cfg.seam_px > 0:
            alpha = smoothstep(ed / np.float32(self.cfg.seam_px)) * cover
        else:
            alpha = cover.astype(np.float32)
        return pos, cover, np.asarray(alpha, dtype=np.float32)

    def complete(
        self,
        rendered: Image,
        base: DenseMap,
        own: CompletionSource,
        sources: Sequence[CompletionSource],
    ) -> Completion:
        """Complete ``rendered`` ((H, W, 3) uint8, read from ``own`` through ``base``, black
        outside) from ``sources`` in priority order. base: (H, W, 2) float32 output px ->
        base px."""
        h, w = rendered.shape[:2]
        oh, ow = own.image.shape[:2]
        if np.array_equal(own.to_source, np.eye(3)):
            inside = cv2.inRange(base, (0.0, 0.0), (ow - 1.0, oh - 1.0))
            size = 2 * self.cfg.seam_px + 1
            near = cv2.dilate(255 - inside, np.ones((size, size), np.uint8))
        else:
            near = np.full((h, w), 255, np.uint8)  # no shortcut: every pixel is examined
        idx = np.flatnonzero(near.ravel())
        if idx.size == 0:
            return Completion(rendered, 0.0, 0.0, 0)
        base_pos = base.reshape(-1, 2)[idx]
        _, own_cover, own_alpha = self._layer(own, base_pos)
        hole = ~own_cover
        n_hole = int(hole.sum())
        if n_hole == 0:
            return Completion(rendered, 0.0, 0.0, 0)
        own_vals = rendered.reshape(-1, rendered.shape[2])[idx]
        remaining = hole.copy()
        layers: list[_Layer] = []
        for src in sources:
            pos, cover, alpha = self._layer(src, base_pos)
            if not (remaining & cover).any():
                continue
            layers.append(_Layer(_read(src.image, pos, cv2.INTER_CUBIC), alpha, cover))
            remaining &= ~cover
            if not remaining.any():
                break
        n_px = h * w
        n_left = int(remaining.sum())
        filled = (n_hole - n_left) / n_px

        # the hard composite (priority order) feeds the extrapolation of what is left
        hard = own_vals.copy()
        known = own_cover.copy()
        for layer in layers:
            new = layer.cover & ~known
            hard[new] = layer.values[new]
            known |= layer.cover
        extrapolated = 0.0
        if n_left and self.cfg.extrapolate:
            full = rendered.copy()
            flat = full.reshape(-1, full.shape[2])
            flat[idx] = hard
            mask = np.full(n_px, 255, np.uint8)
            mask[idx[~known]] = 0
            field = np.clip(push_pull_field(full, mask.reshape(h, w)), 0, 255).astype(np.uint8)
            lost = idx[~known]
            # full px -> field px, the same pixel-centre map as cv2.resize samples
            xy = np.stack([lost % w, lost // w], axis=1).astype(np.float64)
            at = ((xy + 0.5) / _PP_SCALE - 0.5).astype(np.float32)
            hard[~known] = _read(field, at, cv2.INTER_LINEAR)
            extrapolated = n_left / n_px
        if not layers and not extrapolated:
            return Completion(rendered, 0.0, 0.0, 0)

        # back to front: extrapolation, farthest source ... nearest source, the frame itself
        out = hard.astype(np.float32)
        for vals, alpha in [
            *((ly.values, ly.alpha) for ly in reversed(layers)),
            (own_vals, own_alpha),
        ]:
            a = alpha[:, None]
            out = a * vals.astype(np.float32) + (1.0 - a) * out
        result = rendered.copy()
        result.reshape(-1, result.shape[2])[idx] = np.clip(out + 0.5, 0, 255).astype(np.uint8)
        return Completion(result, filled, extrapolated, len(layers))
