"""Small geometry of the offline stabilizer: similarities, scaling, the mesh's points.

Every matrix is (3, 3) float64 acting on homogeneous column vectors ``[x, y, 1]^T``; points
are (N, 2) float64 (x right, y down, origin at the centre of the top-left pixel). Directions
of the transforms that use these helpers: docs/CONVENTIONS.md, "Offline stabilizer".
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from service.arrays import F64
from service.arrays import Matrix as Mat3

Points = F64  # (N, 2) float64 px


def scaling(full: tuple[int, int], proc: tuple[int, int]) -> Mat3:
    """The map full-resolution px -> processing px that ``cv2.resize`` samples with.

    full, proc: (width, height). Pixel-centre exact:
    ``[[sx, 0, sx/2 - 1/2], [0, sy, sy/2 - 1/2], [0, 0, 1]]``, ``sx = w / W``, ``sy = h / H``.
    """
    sx, sy = proc[0] / full[0], proc[1] / full[1]
    return np.array([[sx, 0.0, sx / 2 - 0.5], [0.0, sy, sy / 2 - 0.5], [0.0, 0.0, 1.0]])


def conjugate(m_proc: Mat3, a: Mat3) -> Mat3:
    """A transform estimated between processing images, as one between full-res images.

    ``M_full = A^-1 @ M_proc @ A`` with ``a`` from :func:`scaling`.
    """
    out = np.linalg.inv(a) @ m_proc @ a
    return np.asarray(out / out[2, 2], dtype=np.float64)


def apply(m: Mat3, pts: Points) -> Points:
    """``m`` applied to points (N, 2); returns (N, 2) float64."""
    homo = pts @ m[:2, :2].T + m[:2, 2]
    w = pts @ m[2, :2] + m[2, 2]
    w = np.where(np.abs(w) < 1e-12, 1e-12, w)
    return np.asarray(homo / w[:, None], dtype=np.float64)


def fit_similarity(src: Points, dst: Points) -> Mat3:
    """Least-squares similarity (scale, rotation, translation) mapping ``src`` onto ``dst``.

    src, dst: (N, 2), N >= 2, not all coincident. Closed form (Umeyama without reflection).
    """
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    s, d = src - ms, dst - md
    var = float((s**2).sum())
    if var < 1e-12:
        out = np.eye(3)
        out[:2, 2] = md - ms
        return out
    a = float((s * d).sum())  # sum of dot products
    b = float((s[:, 0] * d[:, 1] - s[:, 1] * d[:, 0]).sum())  # sum of cross products
    lin = np.array([[a, -b], [b, a]]) / var
    out = np.eye(3)
    out[:2, :2] = lin
    out[:2, 2] = md - lin @ ms
    return out


def similarity(scale: float, angle: float, centre: Points, shift: Points) -> Mat3:
    """The similarity ``p -> scale R(angle) (p - centre) + centre + shift``.

    centre, shift: (2,) px. angle: radians, counter-clockwise in image axes (y down).
    """
    c, s = math.cos(angle) * scale, math.sin(angle) * scale
    lin = np.array([[c, -s], [s, c]])
    out = np.eye(3)
    out[:2, :2] = lin
    out[:2, 2] = centre + shift - lin @ centre
    return out


def scale_angle(m: Mat3) -> tuple[float, float]:
    """(scale, angle in radians) of the linear part of a similarity (first column)."""
    return float(math.hypot(m[0, 0], m[1, 0])), float(math.atan2(m[1, 0], m[0, 0]))


def cell_centres(width: int, height: int, rows: int, cols: int) -> Points:
    """Centres of the mesh's cells, (rows * cols, 2) px, row-major (row 0 at the top).

    The cells tile the image area ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``.
    """
    xs = (np.arange(cols) + 0.5) * width / cols - 0.5
    ys = (np.arange(rows) + 0.5) * height / rows - 0.5
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def mesh_vertices(width: int, height: int, rows: int, cols: int) -> NDArray[np.float64]:
    """Vertices of the mesh, (rows + 1, cols + 1, 2) px: the cells' corners."""
    xs = np.arange(cols + 1) * width / cols - 0.5
    ys = np.arange(rows + 1) * height / rows - 0.5
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx, gy], axis=2)


def cell_of(pts: Points, width: int, height: int, rows: int, cols: int) -> NDArray[np.intp]:
    """Row-major cell index of each point (N, 2) px; points outside go to the nearest cell."""
    cx = np.clip(((pts[:, 0] + 0.5) * cols / width).astype(np.intp), 0, cols - 1)
    cy = np.clip(((pts[:, 1] + 0.5) * rows / height).astype(np.intp), 0, rows - 1)
    return np.asarray(cy * cols + cx, dtype=np.intp)
