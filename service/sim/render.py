"""Per-pixel sensor maps: which ground (or roof) point each sensor pixel sees.

For a sensor pixel (u, v) of frame i: its ideal ray ``(x, y, 1)`` (undistorted once per clip),
its row time ``t_i + t_r v / H`` (rolling shutter, plus a sub-exposure offset for motion
blur), the camera pose at that time (:class:`~service.sim.path.CameraPath`), and the ray's
intersection with the ground plane. The maps are computed exactly on a coarse grid (every
``step`` px, one extra sample beyond each border) and upsampled bilinearly with
``cv2.resize`` (float weights, aligned so every coarse sample lands on its own pixel); the
interpolation error is far below 0.01 px for the smooth maps of a lens and a moving camera
(``tests/sim/test_sensor.py`` measures it against the exact per-pixel map).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

from service.arrays import F32, F64
from service.sim.lens import Distortion, pixels_to_rays
from service.sim.path import CameraPath


def rays_to_plane(path: CameraPath, rays: F64, times: F64, plane_z: float = 0.0) -> tuple[F64, F64]:
    """Points (..., 2) m where ideal rays (..., 2) meet the plane ``Z = plane_z``, and the
    ray parameter (...,) (> 0: in front of the camera). ``times`` (s) has the shape of
    ``rays[..., 0]`` or of a leading part of it (e.g. one time per grid row)."""
    t = np.asarray(times, dtype=np.float64)
    lead = t.shape
    rest = rays.shape[t.ndim : -1]
    tt = t.ravel()
    r = path.rotation(tt)  # (M, 3, 3) world -> camera
    c = path.centre(tt)  # (M, 3)
    rr = rays.reshape(len(tt), -1, 2)
    # world direction R^T (x, y, 1)
    d = r[:, None, 0, :] * rr[..., 0:1] + r[:, None, 1, :] * rr[..., 1:2] + r[:, None, 2, :]
    s = (plane_z - c[:, None, 2]) / d[..., 2]
    xy = c[:, None, :2] + s[..., None] * d[..., :2]
    return xy.reshape(*lead, *rest, 2), s.reshape(*lead, *rest)


class SensorGrid:
    """The coarse grid of sensor samples and their ideal rays (computed once per clip).

    Coarse sample (j, k) sits at sensor px ``(step (j - 1) + (step - 1) / 2, ...)``, so
    ``cv2.resize`` by exactly ``step`` followed by a crop of ``step`` px maps it onto itself.
    """

    def __init__(self, width: int, height: int, k: F64, dist: Distortion, step: int) -> None:
        self.width, self.height, self.step = width, height, step
        gw = math.ceil(width / step) + 2
        gh = math.ceil(height / step) + 2
        self.xs = step * (np.arange(gw) - 1.0) + (step - 1) / 2.0
        self.ys = step * (np.arange(gh) - 1.0) + (step - 1) / 2.0
        grid = np.stack(np.meshgrid(self.xs, self.ys), axis=-1)  # (gh, gw, 2)
        self.rays = pixels_to_rays(grid, k, dist)  # (gh, gw, 2)

    def upsample(self, coarse: NDArray[np.floating]) -> F32:
        """(gh, gw, c) coarse samples -> (H, W, c) float32, bilinear."""
        s = self.step
        gh, gw = coarse.shape[:2]
        big = cv2.resize(
            np.ascontiguousarray(coarse, dtype=np.float32),
            (gw * s, gh * s),
            interpolation=cv2.INTER_LINEAR,
        )
        if big.ndim == 2:
            big = big[..., None]
        return np.ascontiguousarray(big[s : s + self.height, s : s + self.width], np.float32)


class GroundMaps:
    """One sub-exposure of one frame: coarse ground points, full-res texel maps, and the
    per-row camera centre (for the roof planes).

    ``coarse_xy``: (gh, gw, 2) m. ``texel``: (H, W, 2) float32 texture coordinates.
    ``row_centre``: (H, 3) camera centre per sensor row, m.
    """

    def __init__(
        self,
        grid: SensorGrid,
        path: CameraPath,
        t0: float,
        readout_s: float,
        texel_m: float,
        origin: F64,
    ) -> None:
        h = grid.height
        t_rows = t0 + readout_s * grid.ys / h
        self.coarse_xy, _ = rays_to_plane(path, grid.rays, t_rows)
        self.texel = grid.upsample((self.coarse_xy - origin) / texel_m)
        self.coarse_centre = path.centre(t_rows)  # (gh, 3)
        self.row_times = t0 + readout_s * np.arange(h) / h
        self.row_centre = path.centre(self.row_times)
        self.texel_m = texel_m
        self.origin = origin
