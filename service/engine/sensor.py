"""The applied map as a value: what the engine knows about one frame's sensor geometry
(docs/CONVENTIONS.md, "Camera model" and "The applied map").

A frame's sensor pixel ``s`` (full res) reaches the output through

    q = lens.ideal(s)            ideal (undistorted) px of the row's own pose
    q' = rows(s_y) q             ideal px of the frame's pose (rolling shutter corrected)
    r = W q'                     the applied warp, ``FrameResult.warp``
    o = post(r_y) r              the reference's own rolling shutter removed (image-only RS)

Each stage may be absent (identity). ``rows`` and ``post`` are :class:`RowMaps`:
homographies sampled at a few rows and interpolated linearly between them, indexed by the
row of the point they are applied to (the sensor row for ``rows``: a row's exposure time
is set by where the sensor read it). :meth:`Geometry.map_points` is the forward chain; the
renderer, the registration's pre-warp and the rectified processing image use the inverse
chain (:meth:`Geometry.source_points`: the row-indexed stages inverted by a fixed point on
the row), evaluated exactly on a coarse grid of nodes and upsampled to a ``cv2.remap``
map. Without ``rows`` and ``post`` the chain is the lens alone and the maps are the lens's
own (``Lens.remap_map``), so a feed without rolling shutter renders as before.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from service.arrays import F32, F64, U8, Matrix
from service.engine.bands import BAND_POOL, scratch
from service.engine.lens import Lens
from service.engine.warps import apply_matrix

FIXED_POINT_STEPS = 2
"""Fixed-point steps on the row when inverting a row-indexed stage: each shrinks the row
error by the stage's row-to-row change (``t_r |w| f / h``, about 1e-2 at 1080p and
0.5 rad/s): two leave well under 1e-3 px."""

RENDER_STEP = 16
"""Grid step (full-res px) of the coarse render map with rolling shutter and a lens;
twice that without a lens (the row homographies are smooth: bilinear error < 0.01 px)."""

Map = NDArray[np.integer[Any] | np.floating[Any]]


@dataclass(frozen=True, slots=True)
class RowMaps:
    """Per-row homographies of one frame: ``mats[k]`` (3, 3) maps ideal px of a point in
    row ``ys[k]`` to ideal px of the frame's pose; linear in the entries between rows (the
    change between neighbouring samples is a small fraction of a pixel), constant beyond
    the ends. ys: (M,) ascending full-res rows, M >= 2; mats: (M, 3, 3) float64."""

    ys: F64
    mats: F64

    def at(self, y: F64) -> F64:
        """(N, 3, 3) homographies at rows y (N,)."""
        y = np.asarray(y, dtype=np.float64).reshape(-1)
        k = np.clip(np.searchsorted(self.ys, y, side="right") - 1, 0, self.ys.shape[0] - 2)
        w = np.clip((y - self.ys[k]) / (self.ys[k + 1] - self.ys[k]), 0.0, 1.0)[:, None, None]
        return np.asarray(self.mats[k] * (1.0 - w) + self.mats[k + 1] * w, dtype=np.float64)

    def apply(self, pts: F64, rows: F64 | None = None) -> F64:
        """(N, 2) points through the homography of their row (``rows``, default their y)."""
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        m = self.at(p[:, 1] if rows is None else rows)
        return _apply_each(m, p)

    def invert(self, pts: F64, to_row: Any = None, steps: int = FIXED_POINT_STEPS) -> F64:
        """The points ``p`` with ``apply(p, rows=to_row(p)) = pts``: a fixed point on the row,
        started at the points' own rows. ``to_row`` maps a candidate (N, 2) to the row that
        indexes it (default: its y)."""
        q = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        inv = self.inverse()
        row = q[:, 1]
        p = q
        for _ in range(steps + 1):
            p = _apply_each(inv.at(np.nan_to_num(row)), q)
            row = p[:, 1] if to_row is None else to_row(p)
        return p

    def inverse(self) -> RowMaps:
        """The inverses at the same rows (interpolating them is as good: near-identity)."""
        return RowMaps(self.ys, np.asarray(np.linalg.inv(self.mats), dtype=np.float64))

    @property
    def is_identity(self) -> bool:
        return bool(np.allclose(self.mats, np.eye(3), rtol=0.0, atol=1e-12))

    @classmethod
    def identity(cls, height: int) -> RowMaps:
        return cls(np.array([0.0, float(height - 1)]), np.repeat(np.eye(3)[None], 2, axis=0))


def _apply_each(m: F64, p: F64) -> F64:
    """Each point through its own homography: m (N, 3, 3), p (N, 2) -> (N, 2)."""
    ones = np.concatenate([p, np.ones((p.shape[0], 1))], axis=1)
    hom = np.matmul(m, ones[:, :, None])[:, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.asarray(hom[:, :2] / hom[:, 2:3], dtype=np.float64)


@dataclass(frozen=True, slots=True)
class Geometry:
    """One frame's sensor geometry: lens, rolling-shutter rows, the reference's own rolling
    shutter (``post``). size: the full-res (W, H)."""

    size: tuple[int, int]
    lens: Lens | None = None
    rows: RowMaps | None = None
    post: RowMaps | None = None

    @property
    def plain(self) -> bool:
        """No rolling-shutter stage: the chain is the lens (or nothing)."""
        return self.rows is None and self.post is None

    # ---------------------------------------------------------------- points
    def ideal(self, sensor: F64) -> F64:
        """(N, 2) sensor px -> ideal px of the frame's pose (lens, then rows)."""
        s = np.asarray(sensor, dtype=np.float64).reshape(-1, 2)
        q = s if self.lens is None else self.lens.ideal(s)
        return q if self.rows is None else self.rows.apply(q, rows=s[:, 1])

    def sensor(self, ideal: F64) -> F64:
        """Inverse of :meth:`ideal`: ideal px of the frame's pose -> sensor px."""
        q = np.asarray(ideal, dtype=np.float64).reshape(-1, 2)
        lens = self.lens
        if self.rows is None:
            return q if lens is None else lens.sensor(q)
        if lens is None:
            return self.rows.invert(q)
        inv = self.rows.inverse()
        s = lens.sensor(q)
        for _ in range(FIXED_POINT_STEPS):
            s = lens.sensor(_apply_each(inv.at(np.nan_to_num(s[:, 1])), q))
        return s

    def map_points(self, warp: Matrix, sensor: F64) -> F64:
        """(N, 2) sensor px -> output px under the applied ``warp`` (the module chain)."""
        r = apply_matrix(warp, self.ideal(sensor))
        return r if self.post is None else self.post.apply(r)

    def source_points(self, warp: Matrix, out: F64) -> F64:
        """(N, 2) output px -> the sensor px they show (the inverse chain)."""
        o = np.asarray(out, dtype=np.float64).reshape(-1, 2)
        r = o if self.post is None else self.post.invert(o)
        return self.sensor(apply_matrix(np.linalg.inv(warp), r))

    # ---------------------------------------------------------------- maps
    @property
    def render_step(self) -> int:
        return RENDER_STEP if self.lens is not None else 2 * RENDER_STEP

    def remap_map(self, warp: Matrix, step: int | None = None) -> F32:
        """(H, W, 2) float32 ``cv2.remap`` map of the full-res output under ``warp``."""
        step = self.render_step if step is None else step
        if self.plain and self.lens is not None:
            inv = np.asarray(np.linalg.inv(warp), dtype=np.float64)
            return self.lens.remap_map(inv, self.size, proc=False)
        coarse = self.coarse_map(warp, step)
        w, h = self.size
        big = cv2.resize(
            coarse, (coarse.shape[1] * step, coarse.shape[0] * step), interpolation=cv2.INTER_LINEAR
        )
        return np.asarray(big[step : step + h, step : step + w], dtype=np.float32)

    def proc_map(self, warp: Matrix, a: Matrix, size: tuple[int, int], step: int = 8) -> F32:
        """(h, w, 2) float32 remap map of the output at processing resolution (``size``
        (w, h), ``a``: full -> proc px) into the downsized input: the measures' view of the
        applied map (``service.quality.view``)."""
        w, h = size
        grid, shape = node_grid(size, step)
        a_inv = np.linalg.inv(a)
        src = apply_matrix(a, self.source_points(warp, apply_matrix(a_inv, grid)))
        src = np.where(np.isfinite(src), src, -1e4)
        coarse = np.asarray(src.reshape(shape[0], shape[1], 2), dtype=np.float32)
        big = cv2.resize(coarse, (shape[1] * step, shape[0] * step), interpolation=cv2.INTER_LINEAR)
        return np.asarray(big[step : step + h, step : step + w], dtype=np.float32)

    def coarse_map(self, warp: Matrix, step: int) -> F32:
        """(rows, cols, 2) float32 source px at the nodes of a grid every ``step`` px with
        one node beyond each edge (``node_grid``); far outside where undefined."""
        grid, shape = node_grid(self.size, step)
        src = self.source_points(warp, grid)
        src = np.where(np.isfinite(src), src, -1e4)
        return np.asarray(src.reshape(shape[0], shape[1], 2), dtype=np.float32)

    def render(
        self, frame: U8, warp: Matrix, border: int, dst: U8 | None = None, step: int | None = None
    ) -> U8:
        """``frame`` (H, W[, C]) uint8 under the chain, one remap (in strips, see
        :func:`remap_coarse`); ``dst`` (BORDER_TRANSPARENT): drawn onto it."""
        step = self.render_step if step is None else step
        return remap_coarse(frame, self.coarse_map(warp, step), step, border, dst)


def rectify_proc(gray: U8, geometry: Geometry, a: Matrix, step: int = 8) -> U8:
    """The processing image ``gray`` (h, w) redrawn in ideal coordinates of the frame's pose
    (lens and rows removed; ``a``: full -> proc, docs/CONVENTIONS.md): what the estimators
    see on a feed whose rows are corrected before estimation (the gyro's). Border pixels are
    replicated (no false corners on a black edge)."""
    h, w = gray.shape[:2]
    grid, shape = node_grid((w, h), step)
    a_inv = np.linalg.inv(a)
    src = apply_matrix(a, geometry.sensor(apply_matrix(a_inv, grid)))
    src = np.where(np.isfinite(src), src, -1e4)
    coarse = np.asarray(src.reshape(shape[0], shape[1], 2), dtype=np.float32)
    big = cv2.resize(coarse, (shape[1] * step, shape[0] * step), interpolation=cv2.INTER_LINEAR)
    m = big[step : step + h, step : step + w]
    out = cv2.remap(gray, m, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out, dtype=np.uint8)


def node_grid(size: tuple[int, int], step: int) -> tuple[F64, tuple[int, int]]:
    """Nodes (M, 2) px of a coarse grid over a (w, h) image and its (rows, cols): node
    (r, c) at ``((c - 1) * step + (step - 1) / 2, (r - 1) * step + (step - 1) / 2)``, where
    ``cv2.resize`` by ``step`` puts coarse cell (r, c)'s centre (one node ring beyond the
    image: every pixel is interpolated, never extrapolated)."""
    w, h = size
    cols, rows = -(-w // step) + 2, -(-h // step) + 2
    xs = (np.arange(cols) - 1.0) * step + (step - 1) / 2.0
    ys = (np.arange(rows) - 1.0) * step + (step - 1) / 2.0
    gx, gy = np.meshgrid(xs, ys)
    return np.column_stack([gx.ravel(), gy.ravel()]), (rows, cols)


STRIP_ROWS = 256
"""Output rows per remap strip: each strip's full-res map is upsampled from the coarse one
just before its remap, so it is read from cache (the same output bit for bit)."""


def remap_coarse(
    frame: U8, coarse: F32, step: int, border: int, dst: U8 | None = None, strip: int = STRIP_ROWS
) -> U8:
    """One ``cv2.remap`` of ``frame`` by the coarse map (``node_grid`` layout), upsampled
    node-exactly by ``cv2.resize`` strip by strip; 3-channel frames are remapped as BGRA
    (OpenCV vectorises the 4-channel remap only). ``dst``: transparent border target."""
    h, w = frame.shape[:2]
    squeeze = frame.ndim == 3 and frame.shape[2] == 1
    src = frame[:, :, 0] if squeeze else frame
    four = dst is None and src.ndim == 3 and src.shape[2] == 3
    src4 = src
    if four:
        src4 = scratch("bgra", (h, w, 4))
        cv2.cvtColor(src, cv2.COLOR_BGR2BGRA, dst=src4)
    out = np.empty_like(src) if dst is None else dst.reshape(src.shape)
    ny, nx = coarse.shape[:2]
    cells = max(1, strip // step)

    def draw(j: int) -> None:
        y0, j1 = j * step, min(j + cells, ny - 2)
        y1 = min(j1 * step, h)
        size = (nx * step, (j1 - j + 2) * step)
        big = scratch("map", (size[1], size[0], 2), np.float32)
        cv2.resize(coarse[j : j1 + 2], size, dst=big, interpolation=cv2.INTER_LINEAR)
        m = big[step : step + y1 - y0, step : step + w]
        if four:
            part = scratch("band", (y1 - y0, w, 4))
            cv2.remap(src4, m, None, cv2.INTER_LINEAR, dst=part, borderMode=border)
            cv2.cvtColor(part, cv2.COLOR_BGRA2BGR, dst=out[y0:y1])
        else:
            cv2.remap(src4, m, None, cv2.INTER_LINEAR, dst=out[y0:y1], borderMode=border)

    # the strips are independent: the band pool draws them side by side
    BAND_POOL.run([partial(draw, j) for j in range(0, ny - 2, cells) if j * step < h])
    return np.asarray(out, dtype=np.uint8).reshape(frame.shape)


def homography_rows(k: Matrix, rotations: F64) -> F64:
    """(M, 3, 3) ``K R K^-1`` of camera rotations (M, 3, 3): the ideal-px homographies a
    rotation induces."""
    kinv = np.linalg.inv(k)
    return np.asarray(k @ rotations @ kinv, dtype=np.float64)  # matmul broadcasts


def scaled(maps: RowMaps, factor: float) -> RowMaps:
    """``maps`` with every homography's deviation from the identity scaled (first order;
    used for the reference's running mean)."""
    eye = np.eye(3)[None]
    return RowMaps(maps.ys, eye + factor * (maps.mats - eye))


__all__ = [
    "FIXED_POINT_STEPS",
    "RENDER_STEP",
    "Geometry",
    "RowMaps",
    "homography_rows",
    "node_grid",
    "rectify_proc",
    "remap_coarse",
    "scaled",
]
