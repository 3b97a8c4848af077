"""Gyro-aided stabilization with rolling-shutter rectification and online camera-gyro
calibration (the system of Chao Jia's thesis). Pure computation: numpy, scipy, filterpy,
OpenCV; no I/O. Conventions: docs/CONVENTIONS.md, "Gyro, rolling shutter and 3D rotation".

- camera.py: :class:`CameraModel`, the per-feed camera (intrinsics, distortion, t_r, t_d,
  b_g, cam_from_gyro).
- imu.py: :class:`ImuBuffer`, robust sample buffer and SO(3) integration of the gyro.
- motion.py: per-row rotations of a frame, camera orientation per frame.
- rectify.py: :class:`Rectifier`, RS rectification + stabilization + undistortion, one remap.
- calibration.py: :class:`OnlineCalibrator`, the EKF of the camera-gyro calibration.
- measurement.py: its measurements (coplanarity forms) with analytic Jacobians.
- smoothing.py: SLERP and UKF online rotation smoothers with the black-border projection.
- regression.py: offline constrained manifold regression (gradient / two-metric projection).
- synthetic.py: ground truth at the level of rotations and point tracks.

    imu = ImuBuffer(); imu.push(ImuBatch(t, gyro))           # gyro clock, rad/s
    fm = tracker.advance(imu, camera, frame_ts)              # OrientationTracker
    res = smoother.update(fm.orientation)                    # SmoothResult: stab, beta
    rows = fm.rows or RowRotations.identity(camera.height)   # None without IMU
    out = Rectifier(camera, RectifyConfig(zoom=1.1)).warp(frame, rows, res.stab)
    calibrator.update(TrackPair(t0, t1, p0, p1), imu)        # OnlineCalibrator
"""

from service.gyro.calibration import (
    CalibrationConfig,
    CalibrationEstimate,
    CalibrationStd,
    OnlineCalibrator,
    TrackPair,
    UpdateResult,
)
from service.gyro.camera import CameraModel, focal_from_hfov
from service.gyro.imu import DropReason, ImuBatch, ImuBuffer, ImuBufferConfig, PushReport
from service.gyro.measurement import Constraint
from service.gyro.motion import (
    FrameMotion,
    OrientationTracker,
    RowRotations,
    camera_rotations,
    row_rotations,
)
from service.gyro.rectify import Rectifier, RectifyConfig, output_matrix
from service.gyro.regression import RegressionConfig, RegressionResult, Solver, solve
from service.gyro.smoothing import (
    BorderConstraint,
    SlerpConfig,
    SlerpSmoother,
    SmoothResult,
    UkfConfig,
    UkfSmoother,
)

__all__ = [
    "BorderConstraint",
    "CalibrationConfig",
    "CalibrationEstimate",
    "CalibrationStd",
    "CameraModel",
    "Constraint",
    "DropReason",
    "FrameMotion",
    "ImuBatch",
    "ImuBuffer",
    "ImuBufferConfig",
    "OnlineCalibrator",
    "OrientationTracker",
    "PushReport",
    "Rectifier",
    "RectifyConfig",
    "RegressionConfig",
    "RegressionResult",
    "RowRotations",
    "SlerpConfig",
    "SlerpSmoother",
    "SmoothResult",
    "Solver",
    "TrackPair",
    "UkfConfig",
    "UkfSmoother",
    "UpdateResult",
    "camera_rotations",
    "focal_from_hfov",
    "output_matrix",
    "row_rotations",
    "solve",
]
