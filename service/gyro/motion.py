"""Camera rotation from the gyro: per-row rotations of a rolling-shutter frame and the
camera's orientation at successive frames (docs/CONVENTIONS.md, "Gyro, rolling shutter
and 3D rotation").

The gyro rotation ``G`` (gyro axes, imu.py) becomes a camera rotation by conjugation with
``R_cg``: ``C = R_cg G R_cg^-1``. Bias and delay come from the camera model: the gyro
readings are corrected by ``b_g`` and row ``y`` of the frame stamped ``t`` is looked up at
gyro time ``t + t_d + t_r y / h``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from service.arrays import F64
from service.gyro.camera import CameraModel
from service.gyro.imu import ImuBuffer


@dataclass(frozen=True, slots=True)
class RowRotations:
    """Rotations of the rows of one frame relative to its middle row.

    ys: (M,) float64 ascending row coordinates, full-res px (0 and h - 1 included).
    mats: (M, 3, 3) float64; ``mats[k]`` maps camera-frame vectors at the exposure of row
    ``ys[k]`` to the camera frame at the exposure of the middle row (``R_mid^-1 R_y``).
    """

    ys: F64
    mats: F64

    @classmethod
    def identity(cls, height: int) -> RowRotations:
        """A global-shutter frame (or no IMU): every row has the middle row's pose."""
        ys = np.array([0.0, float(height - 1)])
        return cls(ys, np.repeat(np.eye(3)[None], 2, axis=0))

    def at(self, y: F64) -> F64:
        """(N, 3, 3) rotations at rows y (N,), linear in the matrix entries between samples
        (the rotation between neighbouring samples is a small fraction of a degree; the
        error is second order in it)."""
        y = np.asarray(y, dtype=np.float64).reshape(-1)
        k = np.clip(np.searchsorted(self.ys, y, side="right") - 1, 0, self.ys.shape[0] - 2)
        w = np.clip((y - self.ys[k]) / (self.ys[k + 1] - self.ys[k]), 0.0, 1.0)[:, None, None]
        return np.asarray(self.mats[k] * (1.0 - w) + self.mats[k + 1] * w, dtype=np.float64)


def camera_rotations(
    imu: ImuBuffer, camera: CameraModel, times: F64, t_ref: float, lowpass_hz: float = 0.0
) -> Rotation | None:
    """Camera rotations ``R_c(t_ref)^-1 R_c(t)`` for gyro-clock times (M,): camera frame
    at ``times[k]`` -> camera frame at ``t_ref``, from the rates low-passed at
    ``lowpass_hz`` (0: as read; ``ImuBuffer.orientations``). None when the IMU does not
    cover them."""
    g = imu.orientations(times, camera.bias, t_ref, lowpass_hz)
    if g is None:
        return None
    r_cg = camera.r_cg
    return r_cg * g * r_cg.inv()


def row_rotations(
    imu: ImuBuffer, camera: CameraModel, t_frame: float, bands: int = 32
) -> RowRotations | None:
    """Rotations of ``bands + 1`` evenly spaced rows of the frame stamped ``t_frame``
    (camera clock, s) relative to its middle row. None when the IMU does not cover the
    frame's exposure (the caller falls back to :meth:`RowRotations.identity`)."""
    ys = np.linspace(0.0, camera.height - 1.0, max(int(bands), 1) + 1)
    c = camera_rotations(imu, camera, camera.row_time(t_frame, ys), camera.mid_time(t_frame))
    if c is None:
        return None
    return RowRotations(ys, np.asarray(c.as_matrix(), dtype=np.float64))


@dataclass(frozen=True, slots=True)
class FrameMotion:
    """The gyro's view of one frame.

    orientation: R_wc at the frame's middle row (camera axes -> world).
    rows: the per-row rotations, or None when the IMU did not cover the frame.
    ok: whether the orientation chain advanced through this frame.
    """

    orientation: Rotation
    rows: RowRotations | None
    ok: bool


class OrientationTracker:
    """The camera's orientation at the middle row of successive frames, chained from the
    gyro: ``R_i = R_{i-1} C(t_mid,i-1 -> t_mid,i)``. World frame: the camera at the first
    frame's middle row. A frame the IMU does not cover keeps the last orientation
    (``ok=False`` from :meth:`update`); the chain continues from there."""

    def __init__(self) -> None:
        self._r = Rotation.identity()
        self._t_mid: float | None = None

    def reset(self) -> None:
        self._r = Rotation.identity()
        self._t_mid = None

    @property
    def orientation(self) -> Rotation:
        """R_wc at the last frame's middle row (camera axes -> world)."""
        return self._r

    def advance(
        self, imu: ImuBuffer, camera: CameraModel, t_frame: float, bands: int = 32
    ) -> FrameMotion:
        """:meth:`update` and :func:`row_rotations` of the same frame from one integration
        of the gyro (the rows and the previous middle row relative to this middle row)."""
        ys = np.linspace(0.0, camera.height - 1.0, max(int(bands), 1) + 1)
        t_mid = camera.mid_time(t_frame)
        times = camera.row_time(t_frame, ys)
        first = self._t_mid is None
        if not first:
            times = np.concatenate([times, [self._t_mid]])
        c = camera_rotations(imu, camera, times, t_mid)
        self._t_mid = t_mid
        if c is None:
            return FrameMotion(self._r, None, first)
        rows = RowRotations(ys, np.asarray(c[: ys.shape[0]].as_matrix(), dtype=np.float64))
        if not first:  # c[-1]: previous middle row -> this middle row; R_i = R_{i-1} c[-1]^-1
            self._r = self._r * c[-1].inv()
        return FrameMotion(self._r, rows, True)

    def update(self, imu: ImuBuffer, camera: CameraModel, t_frame: float) -> tuple[Rotation, bool]:
        """Advance to the frame stamped ``t_frame``; (orientation, whether the IMU covered it)."""
        t_mid = camera.mid_time(t_frame)
        if self._t_mid is None:
            self._t_mid = t_mid
            return self._r, True
        c = camera_rotations(imu, camera, np.array([t_mid]), self._t_mid)
        self._t_mid = t_mid
        if c is None:
            return self._r, False
        self._r = self._r * c[0]
        return self._r, True
