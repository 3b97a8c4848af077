"""Small geometry helpers for the evaluation: grid distances, warp decomposition, motion fits.

Conventions follow ``docs/CONVENTIONS.md``: pixel coordinates (x, y), homogeneous column
vectors, ``H @ [x, y, 1]^T``. Every matrix here is (3, 3) float64. Points are mapped by
``service.engine.warps.apply_matrix`` on the grid of ``service.quality.grid_points``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from service.arrays import Matrix
from service.engine.image import Gray, to_gray
from service.engine.warps import apply_matrix
from service.quality.registration import grid_points


def grid_displacement(h: Matrix, width: int, height: int, nx: int = 16, ny: int = 9) -> float:
    """Mean displacement in px of a (nx x ny) frame grid under ``h`` against the identity."""
    pts = grid_points(width, height, nx, ny)
    return float(np.mean(np.linalg.norm(apply_matrix(h, pts) - pts, axis=1)))


def grid_distance(
    a: Matrix, b: Matrix, width: int, height: int, nx: int = 16, ny: int = 9
) -> float:
    """Mean distance in px between the images of a frame grid under ``a`` and under ``b``."""
    pts = grid_points(width, height, nx, ny)
    d = apply_matrix(a, pts) - apply_matrix(b, pts)
    return float(np.mean(np.linalg.norm(d, axis=1)))


@dataclass(frozen=True, slots=True)
class Similarity:
    """Translation, rotation and scale read off the affine part of a homography.

    tx, ty: px. angle: radians, counter-clockwise in image axes (y down), from
    ``atan2(h[1, 0], h[0, 0])`` (the sin and cos entries of the first column; using
    ``h[0, 1]`` instead flips the sign). scale: ``sqrt(h00^2 + h10^2)``.
    """

    tx: float
    ty: float
    angle: float
    scale: float


def decompose(h: Matrix) -> Similarity:
    """Similarity part of a (3, 3) homography normalised to ``h[2, 2] == 1``."""
    hn = h / h[2, 2]
    return Similarity(
        tx=float(hn[0, 2]),
        ty=float(hn[1, 2]),
        angle=float(np.arctan2(hn[1, 0], hn[0, 0])),
        scale=float(np.hypot(hn[0, 0], hn[1, 0])),
    )


def affine_singular_values(h: Matrix) -> tuple[float, float]:
    """Singular values (largest, smallest) of the 2x2 linear part of ``h`` (normalised).

    Singular values, not eigenvalues: eigenvalues of a rotated linear part are complex and
    their ratio does not measure anisotropic scaling.
    """
    hn = h / h[2, 2]
    sv = np.linalg.svd(hn[:2, :2], compute_uv=False)
    return float(sv[0]), float(sv[1])


def valid_mask(frame: NDArray[np.uint8], erode_px: int = 2) -> NDArray[np.bool_]:
    """Pixels that carry content: not pure black, eroded by ``erode_px`` to drop the
    interpolated seam along warped borders. (H, W) bool.

    Every method in the evaluation renders black borders (peers are configured so), so the
    same rule serves all of them.
    """
    g = to_gray(frame)
    m = (g > 0).astype(np.uint8)
    if erode_px > 0:
        k = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8)
        m = np.asarray(cv2.erode(m, k), dtype=np.uint8)
    return m.astype(bool)


def estimate_motion(
    src: Gray,
    dst: Gray,
    src_mask: NDArray[np.bool_] | None = None,
    max_corners: int = 300,
) -> Matrix | None:
    """Homography mapping ``src`` pixels to ``dst`` pixels from KLT tracks and RANSAC.

    src, dst: (H, W) uint8 gray of the same size. Returns (3, 3) float64, or None when
    fewer than 12 points survive. Used for image-based measures only (Liu et al.'s
    inter-frame motion of an output video; input -> output fits for peers).
    """
    mask8 = None if src_mask is None else src_mask.astype(np.uint8) * 255
    pts = cv2.goodFeaturesToTrack(
        src, maxCorners=max_corners, qualityLevel=0.01, minDistance=7, mask=mask8
    )
    if pts is None or len(pts) < 12:
        return None
    nxt, status, _ = cv2.calcOpticalFlowPyrLK(src, dst, pts, None, winSize=(21, 21), maxLevel=3)
    if nxt is None:
        return None
    ok = status.ravel() == 1
    if int(ok.sum()) < 12:
        return None
    h, inl = cv2.findHomography(pts[ok], nxt[ok], cv2.RANSAC, 2.0)
    if h is None or inl is None or int(inl.sum()) < 12:
        return None
    return np.asarray(h / h[2, 2], dtype=np.float64)
