"""Lens distortion in the engine: sensor px <-> ideal (undistorted) px (docs/CONVENTIONS.md).

A :class:`Lens` is built once per frame size from the feed's :class:`CameraConfig`. The
trackers keep working on the distorted processing image (its pixels are what KLT sees);
every point set is mapped to ideal coordinates before a model is fitted, so the
estimators, filters and applied warps all live in ideal coordinates. Rendering and the
registration's pre-warp need the inverse direction per pixel: maps are computed exactly
on a coarse grid and upsampled (distortion is smooth), then one ``cv2.remap``.

OpenCV does the lens maths: ``cv2.undistortPoints`` with an iteration criterion (sensor ->
ideal) and
``cv2.projectPoints`` (ideal -> sensor).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from service.arrays import F32, F64, Matrix
from service.camera_model import CameraConfig
from service.engine.geometry import Scaling
from service.engine.warps import apply_matrix

MAP_STEP = 8
"""Grid step (px) of the coarse maps that are upsampled for remap."""
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)


@dataclass(frozen=True)
class Lens:
    """The camera of one feed at one frame size. k: (3, 3) full-res intrinsics; dist: (5,)
    OpenCV coefficients; scaling: full <-> processing resolution."""

    k: Matrix
    dist: F64
    scaling: Scaling
    _cache: dict[tuple[str, tuple[int, int], int], Any] = field(
        default_factory=dict, repr=False, compare=False
    )

    @classmethod
    def of(cls, camera: CameraConfig, scaling: Scaling) -> Lens | None:
        """The lens of ``camera`` at ``scaling``'s full size; None without distortion."""
        if not camera.has_lens:
            return None
        w, h = scaling.full
        return cls(camera.matrix(w, h), np.asarray(camera.distortion, np.float64), scaling)

    # ---------------------------------------------------------------- points
    def ideal(self, pts: F64) -> F64:
        """(N, 2) sensor px (full res) -> ideal px (full res, same K)."""
        if len(pts) == 0:
            return np.empty((0, 2))
        src = np.ascontiguousarray(pts, dtype=np.float64).reshape(-1, 1, 2)
        out = cv2.undistortPoints(
            src, self.k, self.dist, R=None, P=self.k, criteria=_UNDISTORT_CRITERIA
        )
        return np.asarray(out, dtype=np.float64).reshape(-1, 2)

    def sensor(self, pts: F64) -> F64:
        """(N, 2) ideal px (full res) -> sensor px (full res)."""
        if len(pts) == 0:
            return np.empty((0, 2))
        kinv = np.linalg.inv(self.k)
        n = apply_matrix(kinv, np.asarray(pts, dtype=np.float64))
        obj = np.concatenate([n, np.ones((len(n), 1))], axis=1).reshape(-1, 1, 3)
        zero = np.zeros(3)
        out, _ = cv2.projectPoints(obj, zero, zero, self.k, self.dist)
        return np.asarray(out, dtype=np.float64).reshape(-1, 2)

    def ideal_proc(self, pts: F32) -> F32:
        """(N, 2) sensor px at processing resolution -> ideal px at processing resolution."""
        s = self.scaling
        full = apply_matrix(s.a_inv, np.asarray(pts, dtype=np.float64))
        return np.asarray(apply_matrix(s.a, self.ideal(full)), dtype=np.float32)

    def sensor_proc(self, pts: F64) -> F32:
        """(N, 2) ideal px at processing resolution -> sensor px at processing resolution."""
        s = self.scaling
        full = apply_matrix(s.a_inv, np.asarray(pts, dtype=np.float64))
        return np.asarray(apply_matrix(s.a, self.sensor(full)), dtype=np.float32)

    # ---------------------------------------------------------------- maps
    def remap_map(
        self, dst_to_src: Matrix, size: tuple[int, int], *, proc: bool, dst_sensor: bool = False
    ) -> F32:
        """(h, w, 2) float32 map for ``cv2.remap`` of a (w, h) = ``size`` destination drawn
        from a source frame: destination px -> source *sensor* px. ``dst_to_src`` (3, 3)
        takes a destination pixel's ideal coordinates to the source frame's ideal px. The
        destination pixels are ideal px (the undistorted output), or with ``dst_sensor``
        sensor px of the reference image (the registration's pre-warp); ``proc``: both
        images are at processing resolution (else full resolution).

        Exact on a coarse grid of nodes every :data:`MAP_STEP` px at processing resolution
        (twice that at full resolution), with one node ring beyond the image (every pixel is
        interpolated, never extrapolated), upsampled bilinearly by ``cv2.resize``. Measured
        bilinear error of the map at k1 = -0.2, 720p: 0.014 proc px, 0.025 full-res px.
        The map is a view into the upsampled grid (cv2.remap takes strided rows).
        """
        step = MAP_STEP if proc else 2 * MAP_STEP
        grid, shape = self._grid(size, step)
        if dst_sensor:
            grid = self._reference_ideal(size, step) if proc else self.ideal(grid)
        src = apply_matrix(dst_to_src, grid)
        if proc:
            s = self.scaling
            sensor = apply_matrix(s.a, self.sensor(apply_matrix(s.a_inv, src)))
        else:
            sensor = self.sensor(src)
        coarse = sensor.reshape(shape[0], shape[1], 2).astype(np.float32)
        full = (shape[1] * step, shape[0] * step)
        fine = cv2.resize(coarse, full, interpolation=cv2.INTER_LINEAR)
        w, h = size
        return np.asarray(fine[step : step + h, step : step + w], dtype=np.float32)

    def _reference_ideal(self, size: tuple[int, int], step: int) -> F64:
        """Ideal proc-res coordinates of the grid nodes taken as *sensor* pixels of a
        processing image (the reference image's own geometry), cached."""
        key = ("ref", size, step)
        cached = self._cache.get(key)
        if cached is None:
            grid, _ = self._grid(size, step)
            cached = np.asarray(self.ideal_proc(grid.astype(np.float32)), dtype=np.float64)
            self._cache[key] = cached
        return np.asarray(cached)

    def _grid(self, size: tuple[int, int], step: int) -> tuple[F64, tuple[int, int]]:
        """Coarse grid nodes (M, 2) px for a (w, h) image and the grid's (rows, cols), cached.

        Node (r, c) sits at pixel ``((c - 1) * step + (step - 1) / 2, (r - 1) * step + ...)``:
        where ``cv2.resize`` by ``step`` puts the centre of coarse cell (r, c), so the
        resized map cropped by one cell is the bilinear interpolation of the nodes."""
        key = ("grid", size, step)
        cached = self._cache.get(key)
        if cached is None:
            w, h = size
            cols, rows = -(-w // step) + 2, -(-h // step) + 2
            xs = (np.arange(cols) - 1.0) * step + (step - 1) / 2.0
            ys = (np.arange(rows) - 1.0) * step + (step - 1) / 2.0
            gx, gy = np.meshgrid(xs, ys)
            cached = (np.column_stack([gx.ravel(), gy.ravel()]), (rows, cols))
            self._cache[key] = cached
        grid, shape = cached
        return np.asarray(grid), shape
