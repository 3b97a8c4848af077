"""Gyro-aided stabilization with rolling-shutter rectification and online camera-gyro
calibration (the system of Chao Jia's thesis). Pure computation: numpy, scipy, filterpy,
OpenCV; no I/O. Conventions: docs/CONVENTIONS.md, "Gyro, rolling shutter and 3D rotation".

- camera.py: :class:`CameraModel`, the per-feed camera (intrinsics, distortion, t_r, t_d,
  b_g, cam_from_gyro).
- imu.py: :class:`ImuBuffer`, robust sample buffer and quaternion integration.
- motion.py: per-row rotations of a frame, camera orientation per frame.
- rectify.py: :class:`Rectifier`, RS rectification + stabilization + undistortion, one remap.
- calibration.py: :class:`OnlineCalibrator`, the EKF of the camera-gyro calibration.
- smoothing.py: SLERP and UKF online rotation smoothers with the black-border projection.
- regression.py: offline constrained manifold regression (gradient / two-metric projection).
- synthetic.py: ground truth at the level of rotations and point tracks.
"""
