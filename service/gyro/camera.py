"""The per-feed camera model: intrinsics, lens distortion, rolling shutter, gyro calibration.

One frozen pydantic model, JSON round-trippable, meant to be persisted with the feed. Every
length is in full-resolution pixels, every time in seconds, every angle in radians unless
the field name says otherwise. Axes, clocks, the direction of ``cam_from_gyro`` and the
sign of ``gyro_delay_s`` are in docs/CONVENTIONS.md ("Gyro, rolling shutter and 3D
rotation"):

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
from typing import Self

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from scipy.spatial.transform import Rotation

from service.arrays import Matrix


def focal_from_hfov(width: int, hfov_deg: float) -> float:
    """Focal length (px) of a pinhole of horizontal field of view ``hfov_deg`` over ``width`` px."""
    return 0.5 * width / math.tan(0.5 * math.radians(hfov_deg))


class CameraModel(BaseModel):
    """Intrinsics, lens distortion, rolling shutter and camera-gyro calibration of one feed."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    width: int = Field(..., ge=16, le=16384, description="full-resolution frame width, px")
    height: int = Field(..., ge=16, le=16384, description="full-resolution frame height, px")
    focal_px: float | None = Field(
        None,
        gt=1.0,
        le=1e6,
        description="focal length, full-res px (square pixels); null = from nominal_hfov_deg",
    )
    nominal_hfov_deg: float = Field(
        70.0,
        gt=1.0,
        lt=179.0,
        description="nominal horizontal field of view, degrees; used only while focal_px is null",
    )
    cx: float | None = Field(
        None, description="principal point x, full-res px; null = the image centre (W - 1) / 2"
    )
    cy: float | None = Field(
        None, description="principal point y, full-res px; null = the image centre (H - 1) / 2"
    )
    distortion: tuple[float, float, float, float, float] = Field(
        (0.0, 0.0, 0.0, 0.0, 0.0),
        description="OpenCV lens distortion (k1, k2, p1, p2, k3) on normalised coordinates",
    )
    readout_s: float = Field(
        0.0,
        ge=0.0,
        le=0.2,
        description="rolling-shutter readout time t_r, s: first to last row; 0 = global shutter",
    )
    gyro_delay_s: float = Field(
        0.0,
        ge=-2.0,
        le=2.0,
        description="t_d, s: gyro-clock time of row 0 minus the frame's timestamp",
    )
    gyro_bias: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="gyro bias b_g, rad/s, gyro axes (subtracted from readings)"
    )
    cam_from_gyro: tuple[float, float, float, float] = Field(
        (0.0, 0.0, 0.0, 1.0),
        description="rotation q_c, v_cam = R_cg v_gyro, unit quaternion (x, y, z, w)",
    )

    @field_validator("distortion", "gyro_bias")
    @classmethod
    def _finite(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if not all(math.isfinite(x) for x in v):
            raise ValueError("non-finite value")
        return v

    @field_validator("cam_from_gyro")
    @classmethod
    def _unit_quaternion(
        cls, q: tuple[float, float, float, float]
    ) -> tuple[float, float, float, float]:
        a = np.asarray(q, dtype=np.float64)
        n = float(np.linalg.norm(a))
        if not math.isfinite(n) or n < 1e-6:
            raise ValueError("cam_from_gyro must be a non-zero finite quaternion")
        a = a / n
        if a[3] < 0.0:  # canonical sign: w >= 0
            a = -a
        return (float(a[0]), float(a[1]), float(a[2]), float(a[3]))

    @model_validator(mode="after")
    def _principal_point_finite(self) -> Self:
        for v in (self.cx, self.cy):
            if v is not None and not math.isfinite(v):
                raise ValueError("principal point must be finite")
        return self

    # -- resolved values -------------------------------------------------------------

    @property
    def f(self) -> float:
        """Focal length, px (``focal_px``, else from ``nominal_hfov_deg``)."""
        if self.focal_px is not None:
            return self.focal_px
        return focal_from_hfov(self.width, self.nominal_hfov_deg)

    @property
    def principal_point(self) -> tuple[float, float]:
        """(cx, cy), full-res px."""
        cx = self.cx if self.cx is not None else 0.5 * (self.width - 1)
        cy = self.cy if self.cy is not None else 0.5 * (self.height - 1)
        return cx, cy

    @property
    def K(self) -> Matrix:
        """(3, 3) float64 pinhole matrix: camera-frame direction -> homogeneous pixel."""
        cx, cy = self.principal_point
        return np.array([[self.f, 0.0, cx], [0.0, self.f, cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> NDArray[np.float64]:
        """(5,) float64 OpenCV distortion coefficients (k1, k2, p1, p2, k3)."""
        return np.asarray(self.distortion, dtype=np.float64)

    @property
    def has_distortion(self) -> bool:
        return any(c != 0.0 for c in self.distortion)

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
    def nominal(cls, width: int, height: int, hfov_deg: float = 70.0) -> CameraModel:
        """A rough start: focal from a nominal field of view, centred principal point,
        no distortion, global shutter, no delay, no bias, camera and gyro axes aligned."""
        return cls(width=width, height=height, nominal_hfov_deg=hfov_deg)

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
