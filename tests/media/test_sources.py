"""The streamed synthetic camera (service/media/sources.py): its drone moves as a real one
does, so a feed's online calibration recovers the clip's true camera from its frames and
IMU, as it would from a real drone's."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.camera_model import CameraConfig
from service.engine import EngineConfig, Method, Stabilizer
from service.engine.config import GyroConfig
from service.gyro.imu import ImuBuffer, ImuBufferConfig
from service.media.sources import SYNTHETIC_PRESETS, SyntheticSource
from service.sim.imu import GRAVITY
from service.sim.synthetic import SceneConfig


@pytest.mark.parametrize("preset", SYNTHETIC_PRESETS)
def test_a_streamed_synthetic_drone_accelerates_as_a_real_one_does(preset: str) -> None:
    """The accelerometer of every streamed preset stays within half a g of gravity (RMS):
    0.2-2.0 m/s^2 at 640x360 over 10 s. The legacy presets' raw wind drift, which the
    streamed clips used before, reads 125-395 m/s^2: a drone that jumps every frame."""
    accel = SyntheticSource(preset, 640, 360, 250, 25.0, 0).imu().accel
    assert accel is not None
    excess = np.linalg.norm(accel, axis=1) - GRAVITY
    assert math.sqrt(float(np.mean(excess**2))) < 0.5 * GRAVITY


def test_the_online_calibration_finds_the_demo_clips_camera() -> None:
    """The demo's clip (windy, here at 640x360: 12 s) streamed with its IMU into a gyro
    feed's engine, from the nominal start: the calibration keeps f within 2 % and t_d
    within 1 ms of the truth (measured: f +0.6 %, t_d -0.04 ms). The raw drift took f to
    +27 % (706 px for 554) and t_d to +6 ms."""
    w, h, n, fps = 640, 360, 300, 25.0
    src = SyntheticSource("windy", w, h, n, fps, 0)
    stab = Stabilizer(EngineConfig(method=Method.COMBI_PER_GYRO, gyro=GyroConfig(calibrate=True)))
    buf = ImuBuffer(ImuBufferConfig(retention_s=3600.0))
    buf.push(src.imu())
    stab.attach_imu(buf)
    res = None
    for i in range(n):
        frame = src.read()
        assert frame is not None
        res = stab.process(frame, render=False, ts=i / fps)
    assert res is not None and res.calibration is not None
    cam = res.calibration.camera
    truth = SceneConfig.windy(width=w, height=h)
    f_true = CameraConfig(fov_deg=truth.fov_deg).focal(w)
    assert abs(cam.f / f_true - 1.0) < 0.02
    assert abs(cam.gyro_delay_s - truth.gyro_delay_s) < 1e-3
    assert res.calibration.updates > 200
