"""CameraModel: JSON round trip, resolved defaults, row times, projection round trip."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.spatial.transform import Rotation

from service.gyro.camera import CameraModel, focal_from_hfov


def _full() -> CameraModel:
    q = Rotation.from_euler("xyz", [1.0, -2.0, 0.5], degrees=True).as_quat()
    return CameraModel(
        width=1920,
        height=1080,
        focal_px=1400.0,
        cx=955.0,
        cy=545.0,
        distortion=(-0.2, 0.05, 0.001, -0.0005, 0.0),
        readout_s=0.03,
        gyro_delay_s=-0.012,
        gyro_bias=(0.01, -0.02, 0.003),
        cam_from_gyro=tuple(q),
    )


def test_json_round_trip() -> None:
    cam = _full()
    again = CameraModel.model_validate_json(cam.model_dump_json())
    assert again == cam
    assert np.allclose(again.K, cam.K)


def test_nominal_defaults() -> None:
    cam = CameraModel.nominal(1280, 720, hfov_deg=90.0)
    assert cam.f == pytest.approx(640.0)
    assert cam.principal_point == (639.5, 359.5)
    assert cam.readout_s == 0.0 and cam.gyro_delay_s == 0.0
    assert focal_from_hfov(1000, 60.0) == pytest.approx(500.0 / math.tan(math.radians(30.0)))


def test_quaternion_normalised_and_rejected() -> None:
    cam = CameraModel(width=64, height=48, cam_from_gyro=(0.0, 0.0, 0.0, -0.8))
    assert cam.cam_from_gyro == (0.0, 0.0, 0.0, 1.0)  # normalised, canonical sign w >= 0
    cam = CameraModel(width=64, height=48, cam_from_gyro=(0.0, 0.0, 0.7071, 0.7071))
    assert np.allclose(cam.cam_from_gyro, (0.0, 0.0, 2**-0.5, 2**-0.5), atol=1e-12)
    for bad in [(0.0, 0.0, 0.0, 0.0), (0.1, 0.2, 0.3, 0.4), (0.0, 0.0, 0.0, -2.0)]:
        with pytest.raises(ValidationError):  # no unit quaternion: every |q| < 0.5, or > 1
            CameraModel(width=64, height=48, cam_from_gyro=bad)
    with pytest.raises(ValidationError):
        CameraModel(width=64, height=48, readout_s=-0.01)


def test_row_time_formula() -> None:
    cam = _full()
    t = cam.row_time(10.0, np.array([0.0, 540.0, 1080.0]))
    assert np.allclose(t, [10.0 - 0.012, 10.0 - 0.012 + 0.015, 10.0 - 0.012 + 0.03])
    assert cam.mid_time(10.0) == pytest.approx(10.0 - 0.012 + 0.03 * 539.5 / 1080)


def test_project_normalize_round_trip() -> None:
    cam = _full()
    rng = np.random.default_rng(0)
    p = np.stack([rng.uniform(0, 1919, 200), rng.uniform(0, 1079, 200)], axis=1)
    back = cam.project(cam.normalize(p))
    assert np.abs(back - p).max() < 1e-6


def test_a_model_given_at_another_size_is_scaled_with_its_uncertainties() -> None:
    """``CameraModel.of`` a config given at 1920x1080 for 1280x720 frames: focal, principal
    point (about pixel centres) and the calibration's px uncertainties scaled by 2/3, the
    size-free values kept, and the result at its own size (a calibration's later update of
    focal_px is not scaled again)."""
    from service.camera_model import CalibrationPrior, CameraConfig

    prior = CalibrationPrior(
        f_px=3.0, c_px=1.5, readout_s=1e-4, delay_s=1e-4, bias=1e-3, rot_deg=0.1
    )
    given = CameraConfig(
        focal_px=1500.0, cx=959.5, cy=539.5, readout_s=0.03, distortion=(-0.1, 0, 0, 0, 0),
        size=(1920, 1080), calibration_std=prior,
    )  # fmt: skip
    cam = CameraModel.of(given, 1280, 720)
    s = 1280 / 1920
    assert abs(cam.f - 1000.0) < 1e-9
    assert np.allclose(cam.principal_point, (639.5, 359.5), atol=1e-9, rtol=0.0)
    assert cam.size == (1280, 720) and cam.config.size == (1280, 720)
    assert cam.readout_s == 0.03 and cam.distortion == given.distortion
    assert cam.calibration_std is not None
    assert abs(cam.calibration_std.f_px - 3.0 * s) < 1e-12
    assert abs(cam.calibration_std.c_px - 1.5 * s) < 1e-12
    moved = cam.model_copy(update={"focal_px": 1010.0})
    assert moved.f == 1010.0
    # without a size the values hold at whatever size comes (as before)
    plain = CameraModel.of(given.model_copy(update={"size": None}), 1280, 720)
    assert plain.f == 1500.0
