"""The clip's IMU: a gyro (and accelerometer) rigidly mounted with the camera.

Clocks (docs/CONVENTIONS.md): frame i's timestamp ``t_i = i / fps`` is in the camera clock;
a gyro sample stamped ``tau`` (gyro clock) measures the motion at camera time
``tau - t_d`` (``t_d = gyro_delay_s``), so the row time of pixel row y of frame i in the
gyro clock is ``t_i + t_d + t_r y / H``. Samples are at ``tau_k = k / imu_rate_hz`` for
every k whose camera time lies in [0, last row of the last frame].

Model, per sample (IMU axes; ``R_cam_from_gyro`` the fixed mounting rotation):

    gyro  = R_cam_from_gyro^T omega_cam(tau - t_d) + b_g(tau) + n_g
    accel = R_cam_from_gyro^T R (a(tau - t_d) - g) + b_a(tau) + n_a

``omega_cam`` is the camera's exact angular velocity in camera axes
(:meth:`CameraPath.angular_velocity`), ``a`` the camera centre's acceleration in world
axes, ``g = (0, 0, 9.80665)`` m/s^2 (world Z points down), ``R`` world -> camera; the IMU
sits at the camera centre (no lever arm). Biases start at ``N(0, bias_std)`` and walk
(``b(tau + dt) = b(tau) + N(0, walk^2 dt)``); white noise has std
``noise_density * sqrt(rate)``. Every draw has a fixed shape, so switching a term on or off
never changes the others.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from service.arrays import F64

if TYPE_CHECKING:
    from service.sim.synthetic import SyntheticClip

GRAVITY = 9.80665
_CHUNK = 1 << 16


@dataclass(frozen=True)
class ImuLog:
    """``t`` (N,) gyro-clock stamps s; ``gyro`` (N, 3) rad/s and ``accel`` (N, 3) m/s^2 in
    IMU axes; ``gyro_bias``, ``accel_bias`` (N, 3) the true biases; ``omega_cam`` (N, 3)
    the true angular velocity in camera axes at camera time ``t - t_d``."""

    t: F64
    gyro: F64
    accel: F64
    gyro_bias: F64
    accel_bias: F64
    omega_cam: F64


@dataclass(frozen=True)
class Calibration:
    """The clip's true calibration. ``k`` (3, 3) px; ``distortion`` OpenCV (k1, k2, p1, p2,
    k3); ``readout_s`` t_r; ``gyro_delay_s`` t_d; ``cam_from_gyro`` (3, 3) R_cam_from_gyro
    (maps IMU-axes vectors to camera axes) and its quaternion (w, x, y, z)."""

    k: F64
    distortion: tuple[float, float, float, float, float]
    width: int
    height: int
    fps: float
    readout_s: float
    exposure_s: float
    gyro_delay_s: float
    imu_rate_hz: float
    cam_from_gyro: F64
    cam_from_gyro_wxyz: tuple[float, float, float, float]

    @classmethod
    def of(cls, clip: SyntheticClip) -> Calibration:
        cfg = clip.config
        return cls(
            np.array(clip.intrinsics),
            clip.distortion,
            cfg.width,
            cfg.height,
            cfg.fps,
            cfg.readout_s,
            cfg.exposure_s,
            cfg.gyro_delay_s,
            cfg.imu_rate_hz,
            cam_from_gyro(cfg.cam_from_gyro_wxyz),
            cfg.cam_from_gyro_wxyz,
        )


def cam_from_gyro(wxyz: tuple[float, float, float, float]) -> F64:
    """(3, 3) rotation of a unit quaternion given as (w, x, y, z)."""
    w, x, y, z = wxyz
    return np.asarray(Rotation.from_quat([x, y, z, w]).as_matrix(), dtype=np.float64)


def _walk(rng: np.random.Generator, n: int, std0: float, walk: float, dt: float) -> F64:
    start = rng.standard_normal(3) * std0
    steps = rng.standard_normal((n, 3)) * (walk * math.sqrt(dt))
    steps[0] = 0.0
    return np.asarray(start + np.cumsum(steps, axis=0), dtype=np.float64)


def simulate_imu(clip: SyntheticClip, rng: np.random.Generator) -> ImuLog:
    """The IMU log of a clip (vectorised; chunked over samples)."""
    cfg = clip.config
    rate, td = cfg.imu_rate_hz, cfg.gyro_delay_s
    last = (cfg.n_frames - 1) / cfg.fps + cfg.readout_s * (cfg.height - 1) / cfg.height
    k0 = math.ceil(td * rate - 1e-9)
    k1 = math.floor((last + td) * rate + 1e-9)
    tau = np.arange(k0, k1 + 1) / rate
    n = len(tau)
    dt = 1.0 / rate
    r_cg = cam_from_gyro(cfg.cam_from_gyro_wxyz)
    omega = np.empty((n, 3))
    force = np.empty((n, 3))
    g = np.array([0.0, 0.0, GRAVITY])
    for a in range(0, n, _CHUNK):
        tc = tau[a : a + _CHUNK] - td
        omega[a : a + _CHUNK] = clip.path.angular_velocity(tc)
        acc = clip.path.centre(tc, nu=2)
        force[a : a + _CHUNK] = np.einsum("nij,nj->ni", clip.path.rotation(tc), acc - g)
    b_g = _walk(rng, n, cfg.gyro_bias_std, cfg.gyro_bias_walk, dt)
    b_a = _walk(rng, n, cfg.accel_bias_std, cfg.accel_bias_walk, dt)
    n_g = rng.standard_normal((n, 3)) * (cfg.gyro_noise * math.sqrt(rate))
    n_a = rng.standard_normal((n, 3)) * (cfg.accel_noise * math.sqrt(rate))
    gyro = omega @ r_cg + b_g + n_g  # rows: (R^T w)^T = w^T R
    accel = force @ r_cg + b_a + n_a
    return ImuLog(tau, gyro, accel, b_g, b_a, omega)
