"""The real EuRoC V1_01 IMU log through the buffer and the rotation chain (skipped when
``<shared>/media`` is absent)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.gyro.camera import CameraModel
from service.gyro.imu import ImuBatch, ImuBuffer, ImuBufferConfig
from service.gyro.motion import OrientationTracker, row_rotations

pytestmark = pytest.mark.media


def test_euroc_imu_log_covers_every_frame(media_dir: Path) -> None:
    meta = media_dir / "mav_euroc_v101_meta"
    if not meta.is_dir():
        pytest.skip(f"{meta} not found")
    imu = np.loadtxt(meta / "imu0_window.csv", delimiter=",", comments="#")
    cams = np.loadtxt(meta / "cam0_data.csv", delimiter=",", comments="#", usecols=0)
    epoch = cams[0] * 1e-9 - 1.0  # ns -> s on a small epoch (float64 keeps ~0.1 us)
    t_imu, t_cam = imu[:, 0] * 1e-9 - epoch, cams * 1e-9 - epoch
    buf = ImuBuffer(ImuBufferConfig(retention_s=100.0))
    rep = buf.push(ImuBatch(t_imu, imu[:, 1:4], imu[:, 4:7]))
    assert rep.accepted == imu.shape[0] and not rep.gaps
    cam = CameraModel(width=752, height=480, focal_px=458.0, readout_s=0.0)
    tracker = OrientationTracker()
    covered = 0
    for t in t_cam[:-1]:
        rows = row_rotations(buf, cam, float(t))
        covered += rows is not None
        tracker.update(buf, cam, float(t))
    assert covered == len(t_cam) - 1
    # The vehicle stands still: over the clip's 4.7 s the integrated gyro turns by about
    # |mean rate| x 4.7 s (the ADIS16448's bias, ~80 mrad/s about z), not by vibration.
    angle = tracker.orientation.magnitude()
    mean_rate = np.linalg.norm(imu[:, 1:4].mean(axis=0))
    span = t_cam[-2] - t_cam[0]
    assert abs(angle - mean_rate * span) < 0.2 * mean_rate * span
