"""The camera model at a frame size: the engine's per-feed :class:`CameraConfig` (the one
camera model: intrinsics, lens distortion, rolling shutter, gyro calibration; persisted with
the feed) plus the full-resolution frame size the engine learns from the first frame.

Every length is in full-resolution pixels, every time in seconds, every angle in radians
unless the field name says otherwise. Axes, clocks, the direction of ``cam_from_gyro`` and
the sign of ``gyro_delay_s`` are in docs/CONVENTIONS.md ("Camera model"; "Gyro, rolling
shutter and 3D rotation"):

- camera axes: x right, y down, z along the optical axis (OpenCV);
- the pinhole ``K = [[f, 0, cx], [0, f, cy], [0, 0, 1]]`` (square pixels, one focal);
- lens distortion: OpenCV's radial-tangential model ``(k1, k2, p1, p2, k3)`` on the
  normalised coordinates ``(x / z, y / z)``;
- row time: the row ``y`` of the frame stamped ``t`` (camera clock) is exposed at gyro-clock
  time ``t + gyro_delay_s + readout_s * y / height``;
- ``cam_from_gyro``: ``v_cam = R_cg @ v_gyro`` (scalar-last quaternion ``(x, y, z, w)``, the
  order of ``scipy.spatial.transform.Rotation.from_quat``).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import Field
from scipy.spatial.transform import Rotation

from service.arrays import Matrix
from service.camera_model import NOMINAL_FOV_DEG, CameraConfig


def focal_from_hfov(width: int, hfov_deg: float) -> float:
    """Focal length (px) of a pinhole of horizontal field of view ``hfov_deg`` over ``width`` px."""
    return 0.5 * width / math.tan(0.5 * math.radians(hfov_deg))


class CameraModel(CameraConfig):
    """A :class:`CameraConfig` at a frame size (every field is the config's; only the size
    is added)."""

    width: int = Field(..., ge=16, le=16384, description="full-resolution frame width, px")
    height: int = Field(..., ge=16, le=16384, description="full-resolution frame height, px")

    @classmethod
    def of(cls, camera: CameraConfig, width: int, height: int) -> CameraModel:
        """The feed's camera at a (width, height) frame size."""
        sized = camera.at(width, height)
        return cls.model_validate({**sized.model_dump(), "width": width, "height": height})

    @property
    def config(self) -> CameraConfig:
        """The size-free camera model (what the feed persists)."""
        return CameraConfig.model_validate(self.model_dump(exclude={"width", "height"}))

    # -- resolved values -------------------------------------------------------------

    @property
    def f(self) -> float:
        """Focal length, px (``focal_px``, else from ``fov_deg``)."""
        return self.focal(self.width)

    @property
    def principal_point(self) -> tuple[float, float]:
        """(cx, cy), full-res px."""
        cx = self.cx if self.cx is not None else 0.5 * (self.width - 1)
        cy = self.cy if self.cy is not None else 0.5 * (self.height - 1)
        return cx, cy

    @property
    def K(self) -> Matrix:
        """(3, 3) float64 pinhole matrix: camera-frame direction -> homogeneous pixel."""
        return self.matrix(self.width, self.height)

    @property
    def dist(self) -> NDArray[np.float64]:
        """(5,) float64 OpenCV distortion coefficients (k1, k2, p1, p2, k3)."""
        return np.asarray(self.distortion, dtype=np.float64)

    @property
    def has_distortion(self) -> bool:
        return self.has_lens

    @property
    def bias(self) -> NDArray[np.float64]:
        """(3,) float64 gyro bias, rad/s, gyro axes."""
        return np.asarray(self.gyro_bias, dtype=np.float64)

    @property
    def r_cg(self) -> Rotation:
        """``cam_from_gyro`` as a scipy Rotation: ``r_cg.apply(v_gyro) = v_cam``."""
        return Rotation.from_quat(self.cam_from_gyro)

    # -- time ------------------------------------------------------------------------

    def row_time(self, t_frame: float, y: NDArray[np.float64] | float) -> NDArray[np.float64]:
        """Gyro-clock time (s) at which row ``y`` (full-res px, any shape) of the frame
        stamped ``t_frame`` (camera clock, s) was exposed: ``t + t_d + t_r * y / h``."""
        y_arr = np.asarray(y, dtype=np.float64)
        return np.asarray(
            t_frame + self.gyro_delay_s + self.readout_s * y_arr / self.height, dtype=np.float64
        )

    def mid_time(self, t_frame: float) -> float:
        """Gyro-clock time of the middle row ``y = (h - 1) / 2``: the frame's reference pose."""
        return float(self.row_time(t_frame, 0.5 * (self.height - 1)))

    # -- projection ------------------------------------------------------------------

    def project(self, d: NDArray[np.float64]) -> NDArray[np.float64]:
        """Camera-frame directions ``d`` (N, 3), z > 0 -> distorted pixels (N, 2) float64."""
        d = np.asarray(d, dtype=np.float64).reshape(-1, 3)
        xy = d[:, :2] / d[:, 2:3]
        if not self.has_distortion:
            cx, cy = self.principal_point
            return np.asarray(xy * self.f + np.array([cx, cy]), dtype=np.float64)
        pts = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        return cv2_project(pts, self.K, self.dist)

    def normalize(self, p: NDArray[np.float64]) -> NDArray[np.float64]:
        """Distorted pixels ``p`` (N, 2) -> undistorted camera-frame directions (N, 3), z = 1."""
        p = np.asarray(p, dtype=np.float64).reshape(-1, 2)
        if not self.has_distortion:
            cx, cy = self.principal_point
            xy = (p - np.array([cx, cy])) / self.f
        else:
            xy = cv2_undistort(p, self.K, self.dist)
        return np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)

    # -- construction ----------------------------------------------------------------

    @classmethod
    def nominal(cls, width: int, height: int, hfov_deg: float = NOMINAL_FOV_DEG) -> CameraModel:
        """A rough start: focal from a nominal field of view, centred principal point,
        no distortion, global shutter, no delay, no bias, camera and gyro axes aligned."""
        return cls(width=width, height=height, fov_deg=hfov_deg)

    def with_calibration(
        self,
        *,
        f: float,
        cx: float,
        cy: float,
        readout_s: float,
        gyro_delay_s: float,
        gyro_bias: NDArray[np.float64],
        cam_from_gyro: Rotation,
    ) -> CameraModel:
        """A copy with the estimated parameters, clipped to the fields' ranges (an estimate
        that ran away must not make the model invalid) and validated again."""
        q = cam_from_gyro.as_quat()

        def clip(v: float, lo: float, hi: float, default: float) -> float:
            return float(min(max(v, lo), hi)) if math.isfinite(v) else default

        data = self.model_dump()
        data.update(
            focal_px=clip(f, 1.0 + 1e-9, 1e6, self.f),
            cx=clip(cx, -1e6, 1e6, self.principal_point[0]),
            cy=clip(cy, -1e6, 1e6, self.principal_point[1]),
            readout_s=clip(readout_s, 0.0, 0.2, 0.0),
            gyro_delay_s=clip(gyro_delay_s, -2.0, 2.0, 0.0),
            gyro_bias=tuple(clip(float(b), -1e3, 1e3, 0.0) for b in gyro_bias),
            cam_from_gyro=tuple(float(c) for c in q)
            if np.isfinite(q).all()
            else self.cam_from_gyro,
        )
        return CameraModel.model_validate(data)


def cv2_project(
    xy1: NDArray[np.float64], k: Matrix, dist: NDArray[np.float64]
) -> NDArray[np.float64]:
    """OpenCV distortion + pinhole: normalised points (N, 3) with z = 1 -> pixels (N, 2)."""
    zero = np.zeros(3)
    out, _ = cv2.projectPoints(xy1.reshape(-1, 1, 3), zero, zero, k, dist)
    return np.asarray(out.reshape(-1, 2), dtype=np.float64)


def cv2_undistort(
    p: NDArray[np.float64], k: Matrix, dist: NDArray[np.float64]
) -> NDArray[np.float64]:
    """OpenCV's iterative undistortion: distorted pixels (N, 2) -> normalised (N, 2)."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-12)
    out = cv2.undistortPoints(p.reshape(-1, 1, 2), k, dist, None, None, None, crit)
    return np.asarray(out.reshape(-1, 2), dtype=np.float64)
