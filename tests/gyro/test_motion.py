"""Camera rotation from the gyro: the orientation chain and the per-row rotations against
the synthetic rig's analytic trajectory."""

from __future__ import annotations

import numpy as np

from service.gyro.imu import ImuBuffer, ImuBufferConfig
from service.gyro.motion import OrientationTracker, row_rotations
from service.gyro.synthetic import RigSpec, SyntheticRig


def test_orientation_chain_and_rows_match_the_truth() -> None:
    rig = SyntheticRig(RigSpec(duration_s=4.0, gyro_noise_density=0.0, bias_walk=0.0))
    cam = rig.spec.camera  # the true calibration
    buf = ImuBuffer(ImuBufferConfig(retention_s=100.0))
    buf.push(rig.all_imu())
    a, b = OrientationTracker(), OrientationTracker()
    for i in range(100):
        t = rig.frame_time(i)
        r_a, ok = a.update(buf, cam, t)
        fm = b.advance(buf, cam, t)
        rows = row_rotations(buf, cam, t)
        assert ok and fm.ok and rows is not None and fm.rows is not None
        assert np.allclose(r_a.as_matrix(), fm.orientation.as_matrix(), atol=1e-12)
        assert np.allclose(rows.mats, fm.rows.mats, atol=1e-12)
        truth_rows = rig.row_rotation_truth(i, rows.ys).as_matrix()
        # the cubic integration errs by < 1e-6 rad over a frame (test_imu.py)
        assert np.abs(rows.mats - truth_rows).max() < 1e-5
    t0, t1 = cam.mid_time(rig.frame_time(0)), cam.mid_time(rig.frame_time(99))
    r0, r1 = rig.orientation(np.array([t0, t1]))
    truth = r0.inv() * r1
    # 99 chained steps, each with a bounded (non-accumulating within a step) error
    assert (truth.inv() * fm.orientation).magnitude() < 1e-4


def test_uncovered_frames_keep_the_last_orientation() -> None:
    rig = SyntheticRig(RigSpec(duration_s=2.0))
    cam = rig.spec.camera
    buf = ImuBuffer()
    tracker = OrientationTracker()
    fm = tracker.advance(buf, cam, rig.frame_time(0))
    assert fm.rows is None
    buf.push(rig.imu_batch(0.0, 1.5))
    fm = tracker.advance(buf, cam, rig.frame_time(3))
    assert fm.ok and fm.rows is not None
    fm2 = tracker.advance(buf, cam, rig.frame_time(40))  # beyond the IMU's samples
    assert not fm2.ok and fm2.rows is None
    assert np.allclose(fm2.orientation.as_matrix(), fm.orientation.as_matrix())
