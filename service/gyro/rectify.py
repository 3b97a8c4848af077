"""Rolling-shutter rectification, 3D-rotation stabilization and lens undistortion folded
into one ``cv2.remap`` at full resolution (docs/CONVENTIONS.md, "Gyro, rolling shutter and
3D rotation").

The output is a virtual global-shutter pinhole camera (no distortion, focal ``zoom * f``,
the input's principal point) whose orientation is the frame's middle-row pose rotated by
``stab`` (virtual camera -> middle-row camera; identity = rectification only). For an
output pixel ``p`` the input pixel is found as

    d_mid = stab K_out^-1 p                   (direction, middle-row camera)
    y_0 = row of project(d_mid)               (start: the middle row's pose)
    y_k+1 = row of project(M(y_k)^-1 d_mid)   (M(y): row-y camera -> middle-row camera)
    p_in = project(M(y_n)^-1 d_mid)           (project = K and the lens distortion)

``iterations`` fixed-point steps on the input row (each one shrinks the row error by about
``t_r |w| f / h`` ~ 2e-2; one leaves ~0.01 px at 1080p and 0.5 rad/s). The map is
evaluated on a coarse grid of nodes every ``grid_step`` px (one node beyond each image
edge) and upsampled to full resolution by ``cv2.resize`` (bilinear, node-exact), then used
by one remap (3-channel frames as BGRA: OpenCV vectorises the 4-channel remap only).
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial.transform import Rotation

from service.arrays import F32, F64
from service.gyro.camera import CameraModel
from service.gyro.motion import RowRotations

Map = NDArray[np.integer[Any] | np.floating[Any]]  # a cv2.remap map


class RectifyConfig(BaseModel):
    """Grid, iterations and output camera of the rectifying warp."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    grid_step: int = Field(32, ge=2, le=256, description="spacing of the coarse map nodes, px")
    bands: int = Field(
        32, ge=1, le=4096, description="rows sampled for the per-row rotation (motion.py)"
    )
    iterations: int = Field(
        1,
        ge=0,
        le=10,
        description="fixed-point steps on the input row (1: ~0.01 px left at 1080p, 0.5 rad/s)",
    )
    zoom: float = Field(
        1.0, ge=1.0, le=4.0, description="output focal / input focal (> 1 crops the borders)"
    )
    fixed_point: bool = Field(
        False, description="convert the map to OpenCV's fixed-point CV_16SC2 before remap"
    )
    strip_rows: int = Field(
        256,
        ge=0,
        le=16384,
        description="output rows per remap strip (the map stays in cache); 0 = whole frame",
    )
    four_channel: bool = Field(
        True,
        description="remap 3-channel frames as BGRA (OpenCV's 4-channel remap is vectorised, "
        "the 3-channel one is not: ~1.3 instead of ~2.2 x a bare warpPerspective at 1080p; "
        "bit-identical output)",
    )


class Rectifier:
    """Builds the one-pass map and warps frames for one camera model."""

    def __init__(self, camera: CameraModel, cfg: RectifyConfig | None = None) -> None:
        self.camera = camera
        self.cfg = cfg if cfg is not None else RectifyConfig()
        w, h, s = camera.width, camera.height, self.cfg.grid_step
        self._nx = math.ceil(w / s) + 2
        self._ny = math.ceil(h / s) + 2
        gx = (np.arange(self._nx) - 0.5) * s - 0.5
        gy = (np.arange(self._ny) - 0.5) * s - 0.5
        xx, yy = np.meshgrid(gx, gy)
        self._nodes = np.stack([xx.ravel(), yy.ravel(), np.ones(xx.size)], axis=1)
        self.k_out = output_matrix(camera, self.cfg.zoom)
        self._rays = self._nodes @ np.linalg.inv(self.k_out).T  # (n, 3) virtual camera

    def source_points(self, points: F64, rows: RowRotations, stab: Rotation | None) -> F64:
        """Input pixels (N, 2) seen by output pixels ``points`` (N, 2); NaN behind the camera."""
        p = np.concatenate(
            [np.asarray(points, np.float64).reshape(-1, 2), np.ones((len(points), 1))], 1
        )
        return self._source(p @ np.linalg.inv(self.k_out).T, rows, stab)

    def _source(self, rays: F64, rows: RowRotations, stab: Rotation | None) -> F64:
        cam = self.camera
        d_mid = rays if stab is None else rays @ stab.as_matrix().T
        d = d_mid
        out = np.full((rays.shape[0], 2), np.nan)
        for it in range(self.cfg.iterations + 1):
            front = d[:, 2] > 1e-6
            out[:] = np.nan
            out[front] = cam.project(d[front])
            if it == self.cfg.iterations:
                break
            y = np.where(front, np.nan_to_num(out[:, 1], nan=0.5 * cam.height), 0.5 * cam.height)
            y = np.clip(y, 0.0, cam.height - 1.0)
            m = rows.at(y)  # row camera -> mid camera; its inverse is the transpose
            d = np.einsum("nji,nj->ni", m, d_mid)
        return out

    def coarse_map(self, rows: RowRotations, stab: Rotation | None) -> F32:
        """(ny, nx, 2) float32 input coordinates at the grid nodes (-1e4 where invalid)."""
        src = self._source(self._rays, rows, stab)
        src = np.where(np.isfinite(src), src, -1e4)
        return np.asarray(src.reshape(self._ny, self._nx, 2), dtype=np.float32)

    def maps(self, rows: RowRotations, stab: Rotation | None) -> tuple[Map, Map | None]:
        """Full-resolution remap maps: (H, W, 2) float32 and None, or CV_16SC2 + CV_16UC1."""
        coarse = self.coarse_map(rows, stab)
        s = self.cfg.grid_step
        big = cv2.resize(coarse, (self._nx * s, self._ny * s), interpolation=cv2.INTER_LINEAR)
        full = big[s : s + self.camera.height, s : s + self.camera.width]
        if self.cfg.fixed_point:
            m1, m2 = cv2.convertMaps(full, None, cv2.CV_16SC2)  # type: ignore[call-overload]
            return np.asarray(m1), np.asarray(m2)
        return full, None

    def warp(
        self,
        frame: NDArray[np.uint8],
        rows: RowRotations,
        stab: Rotation | None = None,
        border: int = cv2.BORDER_CONSTANT,
    ) -> NDArray[np.uint8]:
        """frame: (H, W[, C]) uint8 -> the rectified (and stabilised) frame, same shape.

        One remap over the pixels, done in horizontal strips of about ``strip_rows`` output
        rows: each strip's full-resolution map is upsampled from the coarse one just before
        its remap, so it is read from cache instead of memory (same output bit for bit)."""
        cam = self.camera
        s = self.cfg.grid_step
        coarse = self.coarse_map(rows, stab)
        four = self.cfg.four_channel and frame.ndim == 3 and frame.shape[2] == 3
        src = cv2.cvtColor(frame, cv2.COLOR_BGR2BGRA) if four else frame
        out = np.empty_like(frame)
        cells = self._ny - 2 if self.cfg.strip_rows == 0 else max(1, self.cfg.strip_rows // s)
        tmp = np.empty((cells * s, cam.width, 4), np.uint8) if four else None
        for j in range(0, self._ny - 2, cells):
            y0 = j * s
            if y0 >= cam.height:
                break
            j1 = min(j + cells, self._ny - 2)
            y1 = min(j1 * s, cam.height)
            big = cv2.resize(
                coarse[j : j1 + 2], (self._nx * s, (j1 - j + 2) * s), interpolation=cv2.INTER_LINEAR
            )
            m1: Map = big[s : s + y1 - y0, s : s + cam.width]
            m2: Map | None = None
            if self.cfg.fixed_point:
                c1, c2 = cv2.convertMaps(m1, None, cv2.CV_16SC2)  # type: ignore[call-overload]
                m1, m2 = np.asarray(c1), np.asarray(c2)
            if tmp is not None:
                part = tmp[: y1 - y0]
                cv2.remap(src, m1, m2, cv2.INTER_LINEAR, dst=part, borderMode=border)
                cv2.cvtColor(part, cv2.COLOR_BGRA2BGR, dst=out[y0:y1])
            else:
                cv2.remap(src, m1, m2, cv2.INTER_LINEAR, dst=out[y0:y1], borderMode=border)
        return out


def output_matrix(camera: CameraModel, zoom: float = 1.0) -> F64:
    """(3, 3) K of the virtual output camera: focal ``zoom * f``, the input's principal point."""
    k = camera.K.copy()
    k[0, 0] *= zoom
    k[1, 1] *= zoom
    return k
