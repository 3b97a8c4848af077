"""Synthetic ground truth for the gyro stack: a rolling-shutter camera on a vibrating rig.

At the level of rotations and point tracks (no images): a known camera orientation
trajectory (slow motion plus 8-20 Hz vibration), a translation, a rolling-shutter pinhole
camera with known ``f, c, t_r`` observing 3D points, and a gyro with white noise, a bias
random walk, a delay and a camera-gyro rotation. Conventions: docs/CONVENTIONS.md ("Gyro,
rolling shutter and 3D rotation"). The world clock is the gyro clock; frame ``i`` is
stamped ``t_i = 1 + i / fps`` on the camera clock and its row ``y`` is exposed at gyro time
``t_i + t_d + t_r y / h``.

Every random quantity is drawn from the seed, so the same spec gives identical data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from service.arrays import F64
from service.gyro.calibration import TrackPair
from service.gyro.camera import CameraModel
from service.gyro.imu import ImuBatch

T_START = 1.0  # s, timestamp of frame 0 (camera clock); the gyro starts 0.5 s earlier


def _default_camera() -> CameraModel:
    return CameraModel(
        width=1280,
        height=720,
        focal_px=960.0,
        cx=652.0,
        cy=351.0,
        readout_s=0.024,
        gyro_delay_s=0.012,
        gyro_bias=(0.012, -0.008, 0.005),
        cam_from_gyro=tuple(Rotation.from_euler("xyz", [1.5, -2.0, 1.0], degrees=True).as_quat()),
    )


@dataclass(frozen=True)
class RigSpec:
    """The true rig. Angles in degrees, times in s, lengths in m, rates in Hz.

    camera: the true camera model (what calibration should recover).
    vibration: (frequency Hz, amplitude deg) per component; each component rotates about
    a random axis with a random phase. slow_deg / slow_hz: slow wander about each axis.
    velocity_m_s: camera translation (0 = pure rotation, e.g. a hovering drone).
    depth_m: range of the depths of the observed points.
    """

    camera: CameraModel = field(default_factory=_default_camera)
    fps: float = 30.0
    duration_s: float = 20.0
    gyro_rate_hz: float = 400.0
    gyro_noise_density: float = 2e-4  # rad/s/sqrt(Hz), white noise
    bias_walk: float = 2e-5  # rad/s^2/sqrt(Hz), bias random walk
    vibration: tuple[tuple[float, float], ...] = ((9.0, 0.25), (13.0, 0.15), (17.5, 0.08))
    slow_deg: float = 4.0
    slow_hz: float = 0.15
    velocity_m_s: tuple[float, float, float] = (0.8, 0.2, 0.3)
    depth_m: tuple[float, float] = (4.0, 30.0)
    points_per_pair: int = 90
    pixel_noise_px: float = 0.3
    seed: int = 7


class SyntheticRig:
    """Deterministic ground truth from a :class:`RigSpec`."""

    def __init__(self, spec: RigSpec | None = None) -> None:
        self.spec = spec if spec is not None else RigSpec()
        s = self.spec
        rng = np.random.default_rng(s.seed)
        self._vib_axes = _unit(rng.normal(size=(len(s.vibration), 3)))
        self._vib_phase = rng.uniform(0, 2 * math.pi, size=len(s.vibration))
        self._slow_phase = rng.uniform(0, 2 * math.pi, size=3)
        self._slow_scale = rng.uniform(0.5, 1.0, size=3) * np.array([1.0, 1.0, 0.5])
        # gyro samples on the gyro clock, covering every row of every frame with margin
        cam = s.camera
        t_lo = T_START + min(0.0, cam.gyro_delay_s) - 0.5
        t_hi = T_START + s.duration_s + abs(cam.gyro_delay_s) + cam.readout_s + 0.5
        n = int((t_hi - t_lo) * s.gyro_rate_hz) + 1
        self.gyro_t = t_lo + np.arange(n) / s.gyro_rate_hz
        dt = 1.0 / s.gyro_rate_hz
        walk = rng.normal(size=(n, 3)) * s.bias_walk * math.sqrt(dt)
        self.bias_t = cam.bias + np.cumsum(walk, axis=0) - walk[0]
        w_cam = self.angular_velocity(self.gyro_t)
        w_gyro = cam.r_cg.inv().apply(w_cam)
        noise = rng.normal(size=(n, 3)) * s.gyro_noise_density * math.sqrt(s.gyro_rate_hz)
        self.gyro = w_gyro + self.bias_t + noise
        self._rng_tracks = np.random.SeedSequence(s.seed + 1)

    # -- truth ------------------------------------------------------------------------

    @property
    def n_frames(self) -> int:
        return int(self.spec.duration_s * self.spec.fps)

    def frame_time(self, i: int) -> float:
        """Timestamp of frame i, s, camera clock."""
        return T_START + i / self.spec.fps

    def rotvec(self, t: F64) -> F64:
        """(N, 3) rotation vector of the camera orientation at gyro times t (N,)."""
        s = self.spec
        t = np.asarray(t, dtype=np.float64).reshape(-1, 1)
        slow = (
            np.radians(s.slow_deg)
            * self._slow_scale
            * np.sin(2 * math.pi * s.slow_hz * t * np.array([1.0, 0.73, 0.51]) + self._slow_phase)
        )
        vib = np.zeros_like(slow)
        for (freq, amp), axis, ph in zip(s.vibration, self._vib_axes, self._vib_phase, strict=True):
            vib += np.radians(amp) * np.sin(2 * math.pi * freq * t + ph) * axis
        return np.asarray(slow + vib, dtype=np.float64)

    def orientation(self, t: F64) -> Rotation:
        """R_wc(t): camera axes -> world, at gyro times t (N,)."""
        return Rotation.from_rotvec(self.rotvec(t))

    def position(self, t: F64) -> F64:
        """(N, 3) camera centre, m, world frame."""
        t = np.asarray(t, dtype=np.float64).reshape(-1, 1)
        return np.asarray(t * np.asarray(self.spec.velocity_m_s), dtype=np.float64)

    def angular_velocity(self, t: F64, eps: float = 1e-5) -> F64:
        """(N, 3) body-frame camera rate, rad/s: R(t)^T dR/dt = [w]x (central difference)."""
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        r0 = self.orientation(t - eps)
        r1 = self.orientation(t + eps)
        return np.asarray((r0.inv() * r1).as_rotvec() / (2 * eps), dtype=np.float64)

    # -- sensors ----------------------------------------------------------------------

    def imu_batch(self, t0: float, t1: float) -> ImuBatch:
        """Gyro samples with t0 <= t < t1 (gyro clock), as the transport would deliver them."""
        k = (self.gyro_t >= t0) & (self.gyro_t < t1)
        return ImuBatch(t=self.gyro_t[k].copy(), gyro=self.gyro[k].copy())

    def all_imu(self) -> ImuBatch:
        return ImuBatch(t=self.gyro_t.copy(), gyro=self.gyro.copy())

    def row_rotation_truth(self, i: int, ys: F64) -> Rotation:
        """True rotations of rows ys of frame i relative to its middle row:
        ``R_wc(t_mid)^-1 R_wc(t_y)`` (row-y camera -> mid-row camera)."""
        cam = self.spec.camera
        t = self.frame_time(i)
        r_mid = self.orientation(np.array([cam.mid_time(t)]))
        return r_mid.inv() * self.orientation(cam.row_time(t, ys))

    def tracks(self, i: int, j: int | None = None) -> TrackPair:
        """Feature tracks from frame i to frame j (default i + 1), RS-projected, with noise."""
        j = i + 1 if j is None else j
        s = self.spec
        cam = s.camera
        rng = np.random.default_rng([s.seed + 1, i, j])
        n = s.points_per_pair * 2
        margin = 0.04 * cam.width
        u = np.stack(
            [
                rng.uniform(margin, cam.width - margin, n),
                rng.uniform(margin, cam.height - margin, n),
            ],
            axis=1,
        )
        depth = rng.uniform(*s.depth_m, n)
        ti = cam.row_time(self.frame_time(i), u[:, 1])
        rays = self.orientation(ti).apply(cam.normalize(u))
        pts = self.position(ti) + rays * depth[:, None]
        v = self._project_rs(pts, self.frame_time(j))
        ok = np.isfinite(v).all(axis=1)
        ok &= (v[:, 0] >= 0) & (v[:, 0] <= cam.width - 1) & (v[:, 1] >= 0)
        ok &= v[:, 1] <= cam.height - 1
        idx = np.nonzero(ok)[0][: s.points_per_pair]
        p0 = u[idx] + rng.normal(size=(idx.shape[0], 2)) * s.pixel_noise_px
        p1 = v[idx] + rng.normal(size=(idx.shape[0], 2)) * s.pixel_noise_px
        return TrackPair(t0=self.frame_time(i), t1=self.frame_time(j), p0=p0, p1=p1)

    def _project_rs(self, pts: F64, t_frame: float, iters: int = 6) -> F64:
        """World points (N, 3) -> distorted pixels (N, 2) in the RS frame stamped t_frame:
        the fixed point of ``y = proj(R(t(y))^T (X - c(t(y))))_y``."""
        cam = self.spec.camera
        y = np.full(pts.shape[0], 0.5 * cam.height)
        p = np.full((pts.shape[0], 2), np.nan)
        for _ in range(iters):
            t = cam.row_time(t_frame, y)
            d = self.orientation(t).inv().apply(pts - self.position(t))
            front = d[:, 2] > 1e-3
            p = np.full((pts.shape[0], 2), np.nan)
            p[front] = cam.project(d[front])
            y = np.where(np.isfinite(p[:, 1]), np.clip(p[:, 1], -cam.height, 2 * cam.height), y)
        return p


def _unit(v: F64) -> F64:
    return np.asarray(v / np.linalg.norm(v, axis=-1, keepdims=True), dtype=np.float64)
