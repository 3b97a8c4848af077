"""Rendering through the mesh: one ``cv2.remap`` per image, maps built on a coarse grid.

A *sampling map* gives, for every output pixel, the source pixel it reads (output px ->
source px, the paper's B_t). It is evaluated exactly on a coarse grid every ``step`` px
(the mesh's bilinear interpolation, and any homography composed after it), then upsampled
bilinearly with ``cv2.resize``. The coarse grid extends one step beyond the frame on every
side so the upsampled map is a true linear interpolation up to the image edges (resize
clamps only in the outer half step, which is cropped away).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

from service.arrays import F32, F64
from service.arrays import U8 as Image

CoarseMap = F64  # (ny, nx, 2) source px at the grid's coarse points
DenseMap = F32  # (H, W, 2) source px of every output px, for cv2.remap

_PAD = 1  # coarse steps beyond the frame on each side


def _linear_weights(pos: NDArray[np.float64], knots: NDArray[np.float64]) -> NDArray[np.float64]:
    """(len(pos), len(knots)) weights of piecewise-linear interpolation on sorted ``knots``,
    extrapolated linearly beyond the first and last interval."""
    n = knots.shape[0]
    w = np.zeros((pos.shape[0], n))
    if n == 1:
        w[:, 0] = 1.0
        return w
    idx = np.clip(np.searchsorted(knots, pos, side="right") - 1, 0, n - 2)
    frac = (pos - knots[idx]) / (knots[idx + 1] - knots[idx])
    rows = np.arange(pos.shape[0])
    w[rows, idx] = 1.0 - frac
    w[rows, idx + 1] = frac
    return w


def sample_mesh(
    samples: NDArray[np.float64],
    vertices: NDArray[np.float64],
    xs: NDArray[np.float64],
    ys: NDArray[np.float64],
) -> NDArray[np.float64]:
    """A mesh's map (vertex samples (R+1, C+1, 2) at the regular grid ``vertices``)
    evaluated bilinearly at the grid of columns ``xs`` x rows ``ys`` (output px), linear
    beyond the mesh: (len(ys), len(xs), 2)."""
    wx = _linear_weights(xs, np.asarray(vertices[0, :, 0], dtype=np.float64))
    wy = _linear_weights(ys, np.asarray(vertices[:, 0, 1], dtype=np.float64))
    out = np.stack([wy @ samples[..., k] @ wx.T for k in range(2)], axis=2)
    return np.asarray(out, dtype=np.float64)


class MapGrid:
    """The coarse grid of one output size. width, height: px; step: px between points."""

    def __init__(self, width: int, height: int, step: int) -> None:
        self.width, self.height, self.step = width, height, step
        nx = math.ceil(width / step) + 2 * _PAD
        ny = math.ceil(height / step) + 2 * _PAD
        self.xs: NDArray[np.float64] = (np.arange(nx, dtype=np.float64) - _PAD + 0.5) * step - 0.5
        self.ys: NDArray[np.float64] = (np.arange(ny, dtype=np.float64) - _PAD + 0.5) * step - 0.5
        gx, gy = np.meshgrid(self.xs, self.ys)
        #: (ny, nx, 2) output px of the coarse points
        self.positions = np.stack([gx, gy], axis=2)

    def identity(self) -> CoarseMap:
        """The map of an output that reads the source at the same pixel."""
        return self.positions.copy()

    def from_mesh(self, samples: NDArray[np.float64], vertices: NDArray[np.float64]) -> CoarseMap:
        """Bilinear interpolation of a mesh's vertex samples at the coarse points.

        samples: (R+1, C+1, 2) source px of the output vertices ``vertices`` (R+1, C+1, 2),
        a regular grid (see ``geometry.mesh_vertices``). Cells beyond the mesh extrapolate
        the outer cells linearly.
        """
        return sample_mesh(samples, vertices, self.xs, self.ys)

    def upsample(self, coarse: CoarseMap) -> DenseMap:
        """(H, W, 2) float32 map for cv2.remap, linear between the coarse points (a view of
        a slightly larger array: not C-contiguous)."""
        ny, nx = coarse.shape[:2]
        s = self.step
        big = cv2.resize(
            coarse.astype(np.float32), (nx * s, ny * s), interpolation=cv2.INTER_LINEAR
        )
        o = _PAD * s
        # a view (cv2.remap takes strided maps): copying the crop cost 10 % of a 720p remap
        return np.asarray(big[o : o + self.height, o : o + self.width], dtype=np.float32)


def remap(image: Image, dense: DenseMap, interpolation: int = cv2.INTER_LINEAR) -> Image:
    """The image read through ``dense``; black (0) where the map leaves the image."""
    out = cv2.remap(image, dense, None, interpolation, borderMode=cv2.BORDER_CONSTANT)
    return np.asarray(out, dtype=np.uint8)


def border_reads_outside(dense: DenseMap, width: int, height: int) -> bool:
    """Whether any pixel on the output's border reads outside a (width, height) source.

    For the near-similarity maps of a stabilizer the region that reads outside is
    connected to the output's border, so this decides whether there is a hole at all
    (the coarse estimate can miss a strip narrower than the grid step).
    """
    edges = np.concatenate([dense[0], dense[-1], dense[:, 0], dense[:, -1]])
    x, y = edges[:, 0], edges[:, 1]
    return bool(((x < 0) | (x > width - 1) | (y < 0) | (y > height - 1)).any())


def coarse_missing(coarse: CoarseMap, width: int, height: int) -> float:
    """Share of the frame's coarse points (padding excluded) that read outside the source."""
    core = coarse[_PAD:-_PAD, _PAD:-_PAD]
    x, y = core[..., 0], core[..., 1]
    out = (x < 0) | (x > width - 1) | (y < 0) | (y > height - 1)
    return float(out.mean())
