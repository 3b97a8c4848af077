"""Lens distortion: OpenCV's model (k1, k2, p1, p2, k3) and its exact inverse.

The forward model maps ideal normalised coordinates ``(x, y) = (X/Z, Y/Z)`` to distorted
ones (``cv2.projectPoints``' formula)::

    r2 = x^2 + y^2,  a = 1 + k1 r2 + k2 r2^2 + k3 r2^3
    xd = x a + 2 p1 x y + p2 (r2 + 2 x^2)
    yd = y a + p1 (r2 + 2 y^2) + 2 p2 x y

and sensor pixels are ``K @ (xd, yd, 1)``. The inverse (sensor pixel -> ideal ray) is solved
by Newton's method with the analytic Jacobian to ~1e-14 (``cv2.undistortPoints`` iterates a
fixed-point scheme and agrees to its tolerance).
"""

from __future__ import annotations

import numpy as np

from service.arrays import F64

Distortion = tuple[float, float, float, float, float]
NO_DISTORTION: Distortion = (0.0, 0.0, 0.0, 0.0, 0.0)


def distort(xy: F64, dist: Distortion) -> F64:
    """Ideal normalised (..., 2) -> distorted normalised (..., 2)."""
    k1, k2, p1, p2, k3 = dist
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    a = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * a + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * a + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def _jacobian(xy: F64, dist: Distortion) -> tuple[F64, F64, F64, F64]:
    k1, k2, p1, p2, k3 = dist
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    a = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    da = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d a / d r2
    jxx = a + 2.0 * x * x * da + 2.0 * p1 * y + 6.0 * p2 * x
    jxy = 2.0 * x * y * da + 2.0 * p1 * x + 2.0 * p2 * y
    jyx = 2.0 * x * y * da + 2.0 * p1 * x + 2.0 * p2 * y
    jyy = a + 2.0 * y * y * da + 6.0 * p1 * y + 2.0 * p2 * x
    return jxx, jxy, jyx, jyy


def undistort(xy_d: F64, dist: Distortion, iterations: int = 30) -> F64:
    """Distorted normalised (..., 2) -> ideal normalised (..., 2): Newton on ``distort``."""
    if not any(dist):
        return np.array(xy_d, dtype=np.float64)
    xy = np.array(xy_d, dtype=np.float64)
    for _ in range(iterations):
        res = distort(xy, dist) - xy_d
        jxx, jxy, jyx, jyy = _jacobian(xy, dist)
        det = jxx * jyy - jxy * jyx
        dx = (jyy * res[..., 0] - jxy * res[..., 1]) / det
        dy = (jxx * res[..., 1] - jyx * res[..., 0]) / det
        xy[..., 0] -= dx
        xy[..., 1] -= dy
        if max(float(np.abs(dx).max(initial=0.0)), float(np.abs(dy).max(initial=0.0))) < 1e-15:
            break
    return xy


def pixels_to_rays(pts: F64, k: F64, dist: Distortion) -> F64:
    """Sensor pixels (..., 2) -> ideal normalised coordinates (..., 2) (``z = 1`` rays)."""
    xd = (pts[..., 0] - k[0, 2]) / k[0, 0]
    yd = (pts[..., 1] - k[1, 2]) / k[1, 1]
    return undistort(np.stack([xd, yd], axis=-1), dist)


def rays_to_pixels(xy: F64, k: F64, dist: Distortion) -> F64:
    """Ideal normalised coordinates (..., 2) -> sensor pixels (..., 2)."""
    d = distort(xy, dist) if any(dist) else xy
    return np.stack([d[..., 0] * k[0, 0] + k[0, 2], d[..., 1] * k[1, 1] + k[1, 2]], axis=-1)


def is_monotone(k: F64, dist: Distortion, width: int, height: int) -> bool:
    """True when the model is invertible over the sensor (positive Jacobian determinant on
    a grid reaching 10% past the image border)."""
    if not any(dist):
        return True
    u = np.linspace(-0.1 * width, 1.1 * width, 41)
    v = np.linspace(-0.1 * height, 1.1 * height, 41)
    grid = np.stack(np.meshgrid(u, v), axis=-1)
    xy = np.stack([(grid[..., 0] - k[0, 2]) / k[0, 0], (grid[..., 1] - k[1, 2]) / k[1, 1]], axis=-1)
    jxx, jxy, jyx, jyy = _jacobian(xy * 1.3, dist)  # ideal rays reach further than distorted
    return bool(np.all(jxx * jyy - jxy * jyx > 0.05))
