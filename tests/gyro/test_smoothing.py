"""Online rotation smoothers: the crop stays inside the frame on every frame, checked
independently through the rectifier's own mapping, and the jitter goes down."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from service.gyro.camera import CameraModel
from service.gyro.motion import RowRotations
from service.gyro.rectify import Rectifier, RectifyConfig
from service.gyro.smoothing import (
    BorderConstraint,
    SlerpConfig,
    SlerpSmoother,
    UkfConfig,
    UkfSmoother,
)
from service.gyro.synthetic import RigSpec, SyntheticRig

ZOOM = 1.06


def _measured(n: int = 240) -> tuple[CameraModel, Rotation]:
    rig = SyntheticRig(RigSpec(duration_s=n / 30.0))
    cam = rig.spec.camera.model_copy(update={"distortion": (-0.1, 0.01, 0.0, 0.0, 0.0)})
    t = np.array([cam.mid_time(rig.frame_time(i)) for i in range(n)])
    return cam, rig.orientation(t)


def _jitter(r: Rotation) -> float:
    """rms angle of the second difference of the trajectory, rad: the high-frequency part."""
    d = (r[:-1].inv() * r[1:]).as_rotvec()
    return float(np.sqrt(np.mean(np.sum(np.diff(d, axis=0) ** 2, axis=1))))


@pytest.mark.parametrize("kind", ["slerp", "ukf"])
def test_crop_stays_inside(kind: str) -> None:
    cam, meas = _measured()
    border = BorderConstraint(cam, ZOOM)
    smoother: SlerpSmoother | UkfSmoother = (
        SlerpSmoother(SlerpConfig(alpha=0.97), border)
        if kind == "slerp"
        else UkfSmoother(UkfConfig(accel_std=0.05, meas_std_deg=2.0), border)
    )
    rect = Rectifier(cam, RectifyConfig(zoom=ZOOM))
    corners = np.array(
        [[0, 0], [cam.width - 1, 0], [cam.width - 1, cam.height - 1], [0, cam.height - 1]],
        dtype=np.float64,
    )
    out = []
    betas = []
    for k in range(len(meas)):
        res = smoother.update(meas[k])
        out.append(res.smoothed)
        betas.append(res.beta)
        # independent check: the output corners through the full one-pass mapping
        src = rect.source_points(corners, RowRotations.identity(cam.height), res.stab)
        assert np.isfinite(src).all()
        assert np.all(src >= -0.5 - 1e-6)
        assert np.all(src[:, 0] <= cam.width - 0.5 + 1e-6)
        assert np.all(src[:, 1] <= cam.height - 0.5 + 1e-6)
    smoothed = Rotation.concatenate(out)
    assert min(betas) < 1.0, "the projection was never exercised"
    assert _jitter(smoothed) < 0.5 * _jitter(meas)


def test_projection_is_on_the_geodesic() -> None:
    cam, _ = _measured(2)
    border = BorderConstraint(cam, ZOOM)
    r = Rotation.from_rotvec([0.1, 0.2, -0.1])
    r_star = r * Rotation.from_rotvec([0.2, 0.0, 0.0])  # far outside
    proj, beta = border.project(r, r_star)
    assert 0.0 < beta < 1.0
    assert np.allclose((r.inv() * proj).as_rotvec(), [0.2 * beta, 0.0, 0.0], atol=1e-9)
    assert border.inside(r, proj)
    assert not border.inside(r, r * Rotation.from_rotvec([0.2 * min(1.0, beta + 1e-3), 0, 0]))
