"""Stillpoint's engine: long-term registration + stabilization of one video feed.

Pure computation (numpy, OpenCV, filterpy; pydantic for the config), no I/O. Conventions
(transform directions, coordinate spaces): docs/CONVENTIONS.md. The engine and its parts
only: the simulator is ``service.sim``, the quality measures ``service.quality``.

    from service.engine import Stabilizer, EngineConfig, Method
    stab = Stabilizer(EngineConfig(method=Method.COMBI_PER))
    res = stab.process(frame)   # FrameResult: warp (input px -> output px), lock, output

    # with an IMU (gyro clock, rad/s) and the frame's timestamp (camera clock, s)
    stab.add_imu(ImuBatch(t, gyro)); res = stab.process(frame, ts=t_frame)
    res.map_points(sensor_px)   # the applied map: lens, rolling-shutter rows, warp
"""

from service.engine.config import (
    BorderMode,
    CameraConfig,
    EngineConfig,
    FilterConfig,
    GyroConfig,
    LossConfig,
    Method,
    Mode,
    Motion,
    RollingShutterConfig,
    RollingShutterSource,
    Space,
    TrackerConfig,
)
from service.engine.pipeline import PipelinedStabilizer
from service.engine.result import Counters, FrameResult, LockState, StageTimings
from service.engine.stabilizer import Stabilizer
from service.engine.warps import CornerHomography, RigidWarp, Warp

__all__ = [
    "BorderMode",
    "CameraConfig",
    "CornerHomography",
    "Counters",
    "EngineConfig",
    "FilterConfig",
    "FrameResult",
    "GyroConfig",
    "LockState",
    "LossConfig",
    "Method",
    "Mode",
    "Motion",
    "PipelinedStabilizer",
    "RigidWarp",
    "RollingShutterConfig",
    "RollingShutterSource",
    "Space",
    "Stabilizer",
    "StageTimings",
    "TrackerConfig",
    "Warp",
]
