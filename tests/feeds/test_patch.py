"""``apply_patch``: a feed PATCH deep-merges into the definition; an adopted calibration's
uncertainties (``engine.camera.calibration_std``) stay only while the values they describe
do."""

from __future__ import annotations

from typing import Any

import pytest

from service.camera_model import CALIBRATED_FIELDS, CalibrationPrior, CameraConfig
from service.engine import EngineConfig, Method
from service.feeds.models import FeedPatch, FeedSpec, apply_patch

PRIOR = CalibrationPrior(f_px=3.0, c_px=5.0, readout_s=1e-4, delay_s=5e-5, bias=2e-3, rot_deg=0.2)
ADOPTED = CameraConfig(
    focal_px=1650.0, cx=955.0, cy=541.0, readout_s=0.03, gyro_delay_s=0.004, calibration_std=PRIOR
)


def _spec() -> FeedSpec:
    return FeedSpec(id="cam", engine=EngineConfig(method=Method.COMBI_PER_GYRO, camera=ADOPTED))


def _patched(engine: dict[str, Any]) -> CameraConfig:
    return apply_patch(_spec(), FeedPatch.model_validate({"engine": engine})).engine.camera


@pytest.mark.parametrize(
    "change",
    [
        {"focal_px": 1700.0},
        {"readout_s": 0.02},
        {"gyro_delay_s": 0.0},
        {"cam_from_gyro": [0.0, 0.0, 0.0436194, 0.9990482]},
        {"gyro_bias": [0.01, 0.0, 0.0]},
        {"cx": None},
    ],
)
def test_a_calibrated_value_entered_by_hand_clears_the_uncertainties(
    change: dict[str, Any],
) -> None:
    assert _patched({"camera": change}).calibration_std is None


@pytest.mark.parametrize(
    "engine",
    [
        {"method": "combi-per"},  # another part of the engine
        {"camera": {"distortion": [-0.1, 0.0, 0.0, 0.0, 0.0]}},  # the lens is not calibrated
        {"camera": {"focal_px": 1650.0}},  # the same value again
        {"gyro": {"freeze": True}},
    ],
)
def test_other_changes_keep_them(engine: dict[str, Any]) -> None:
    assert _patched(engine).calibration_std == PRIOR


def test_a_patch_that_gives_them_sets_them() -> None:
    """What adopting the online calibration sends: new values with their uncertainties."""
    other = PRIOR.model_copy(update={"f_px": 2.0})
    camera = _patched(
        {"camera": {"focal_px": 1660.0, "calibration_std": other.model_dump(mode="json")}}
    )
    assert camera.focal_px == 1660.0 and camera.calibration_std == other
    assert _patched({"camera": {"calibration_std": None}}).calibration_std is None


def test_the_calibrated_fields_are_camera_fields() -> None:
    assert set(CALIBRATED_FIELDS) < set(CameraConfig.model_fields)
    assert "distortion" not in CALIBRATED_FIELDS and "calibration_std" not in CALIBRATED_FIELDS
