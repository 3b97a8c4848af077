"""The IMU stream: exact angular velocity of the continuous path, delay, bias, mounting."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from service.sim.imu import GRAVITY, cam_from_gyro
from service.sim.synthetic import SceneConfig, SyntheticClip

BASE = {"width": 320, "height": 180, "n_frames": 50, "seed": 4, "n_cars": 0}


def _clip(**kw: object) -> SyntheticClip:
    return SyntheticClip(SceneConfig.windy(**{**BASE, **kw}))


def test_integrated_gyro_reproduces_the_relative_rotations() -> None:
    """Noise-free gyro (no bias, no delay, identity mount) at 2 kHz, integrated with the
    midpoint product of exponentials, gives R(t_b) R(t_a)^T of the path. The tolerance is
    the Magnus bound of the midpoint rule, per step h^3 (max|w''| / 24 + max|w| max|w'| / 12),
    summed over the steps (derivatives from the samples), times 2."""
    clip = _clip(
        imu_rate_hz=2000.0, readout_s=0.02, vibration_px=(2.0, 4.0), vibration_hz=(8.0, 20.0)
    )
    log = clip.imu()
    h = 1.0 / clip.config.imu_rate_hz
    first, count = 100, 2000  # 1 s of samples
    omega = log.gyro[first : first + count]
    assert np.array_equal(log.gyro, log.omega_cam)  # ideal IMU
    rel = Rotation.identity()
    for w in omega:  # R(t + h) = exp(-[w h]) R(t)
        rel = Rotation.from_rotvec(-w * h) * rel
    t_a = log.t[first] - h / 2
    t_b = log.t[first + count - 1] + h / 2
    r_a, r_b = clip.path.rotation(np.array([t_a, t_b]))
    truth = Rotation.from_matrix(r_b @ r_a.T)
    err = (rel * truth.inv()).magnitude()
    d1 = np.linalg.norm(np.diff(omega, axis=0), axis=1).max() / h
    d2 = np.linalg.norm(np.diff(omega, 2, axis=0), axis=1).max() / h**2
    bound = 2.0 * count * h**3 * (d2 / 24 + np.linalg.norm(omega, axis=1).max() * d1 / 12)
    assert truth.magnitude() > 0.01  # the path really turns
    assert err < bound, (err, bound)
    assert bound < 1e-3  # and the check is tight (0.06 degrees over a 1 s integration)


def test_angular_velocity_is_the_derivative_of_the_rotation() -> None:
    clip = _clip(vibration_px=(2.0, 4.0))
    t = np.linspace(0.1, 1.8, 37)
    eps = 1e-6
    r0, r1 = clip.path.rotation(t - eps), clip.path.rotation(t + eps)
    # R(t + e) = exp(-[w] 2e) R(t - e)  =>  w = -log(R1 R0^T) / 2e
    w = -Rotation.from_matrix(r1 @ np.transpose(r0, (0, 2, 1))).as_rotvec() / (2 * eps)
    assert np.abs(w - clip.path.angular_velocity(t)).max() < 1e-6


def test_delay_bias_and_mounting_are_applied_as_stated() -> None:
    wxyz = (math.cos(0.2), 0.0, math.sin(0.2) * 0.6, math.sin(0.2) * 0.8)
    kw = {"gyro_delay_s": 0.012, "cam_from_gyro_wxyz": wxyz, "imu_rate_hz": 300.0}
    clip = _clip(**kw, gyro_bias_std=0.02, gyro_bias_walk=0.001)
    log = clip.imu()
    r = cam_from_gyro(wxyz)
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-12)
    # the sample stamped tau measures the camera at tau - t_d, in IMU axes, plus the bias
    omega = clip.path.angular_velocity(log.t - 0.012)
    assert np.allclose(log.omega_cam, omega, atol=1e-12, rtol=0)
    assert np.allclose(log.gyro, omega @ r + log.gyro_bias, atol=1e-12, rtol=0)
    assert np.allclose(r @ (log.gyro - log.gyro_bias)[5], omega[5], atol=1e-12)
    # stamps: k / rate, covering camera times [0, last row of the last frame]
    assert np.allclose(np.diff(log.t), 1 / 300.0)
    assert log.t[0] - 0.012 >= 0.0 and log.t[0] - 0.012 < 1 / 300.0
    assert log.t[-1] - 0.012 <= clip.row_times(49)[-1] + 1e-12
    # bias: a random walk of the stated size (increments ~ N(0, walk^2 dt))
    inc = np.diff(log.gyro_bias, axis=0)
    assert inc.std() == pytest.approx(0.001 * math.sqrt(1 / 300.0), rel=0.1)
    cal = clip.calibration
    assert cal.gyro_delay_s == 0.012 and np.allclose(cal.cam_from_gyro, r)
    assert np.array_equal(cal.k, clip.intrinsics)


def test_noise_density_and_accelerometer() -> None:
    clip = _clip(imu_rate_hz=400.0, gyro_noise=0.004, accel_noise=0.03)
    log = clip.imu()
    noise = log.gyro - log.omega_cam - log.gyro_bias
    assert noise.std() == pytest.approx(0.004 * math.sqrt(400.0), rel=0.05)
    tc = log.t - clip.config.gyro_delay_s
    force = np.einsum(
        "nij,nj->ni", clip.path.rotation(tc), clip.path.centre(tc, 2) - [0.0, 0.0, GRAVITY]
    )
    accel_noise = log.accel - log.accel_bias - force  # identity mount
    assert accel_noise.std() == pytest.approx(0.03 * math.sqrt(400.0), rel=0.05)
    # a still hover reads +g upwards, i.e. -z of a nadir camera (the OU wind of the legacy
    # processes takes white-noise steps at frame rate: its splined accelerations are rough)
    still = SyntheticClip(
        SceneConfig.calm(**{**BASE, "drift_m": 0.0, "altitude_std_m": 0.0, "gusts": 0})
    )
    mean = still.imu().accel.mean(axis=0)
    assert mean == pytest.approx([0.0, 0.0, -GRAVITY], abs=0.05)
    # the noise draws do not move the bias path or the truth
    quiet = _clip(imu_rate_hz=400.0).imu()
    assert np.array_equal(quiet.omega_cam, log.omega_cam)
    assert np.array_equal(quiet.gyro_bias, log.gyro_bias)


def test_imu_is_deterministic_and_long_clips_are_cheap_to_log() -> None:
    a = _clip(gyro_noise=0.01).imu()
    b = _clip(gyro_noise=0.01).imu()
    assert np.array_equal(a.gyro, b.gyro) and np.array_equal(a.accel, b.accel)
    long = SyntheticClip(SceneConfig.long_haul(width=160, height=90, n_frames=15000))
    log = long.imu()  # 10 min at 200 Hz: 120k samples, vectorised
    last = long.row_times(14999)[-1]
    assert len(log.t) == math.floor(last * 200) + 1
    assert np.isfinite(log.gyro).all()
