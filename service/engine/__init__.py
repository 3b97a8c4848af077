"""Stillpoint's engine: long-term registration + stabilization of one video feed.

Pure computation (numpy, OpenCV, filterpy; pydantic for the config), no I/O. Conventions
(transform directions, coordinate spaces): docs/CONVENTIONS.md. The engine and its parts
only: the simulator is ``service.sim``, the quality measures ``service.quality``.

The names below are imported when first used (PEP 562): ``service.engine.config`` (what a
feed definition validates against) costs 0.26 s to import, the engine itself (OpenCV,
filterpy, scipy) 1.3 s more, which a control plane, ``--help`` or a REST client never
needs.

    from service.engine import Stabilizer, EngineConfig, Method
    stab = Stabilizer(EngineConfig(method=Method.COMBI_PER))
    res = stab.process(frame)   # FrameResult: warp (input px -> output px), lock, output

    # with an IMU (gyro clock, rad/s) and the frame's timestamp (camera clock, s)
    stab.add_imu(ImuBatch(t, gyro)); res = stab.process(frame, ts=t_frame)
    res.map_points(sensor_px)   # the applied map: lens, rolling-shutter rows, warp
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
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
    from service.engine.result import (
        Counters,
        FrameResult,
        LockState,
        StageTimings,
    )
    from service.engine.stabilizer import Stabilizer
    from service.engine.warps import (
        CornerHomography,
        RigidWarp,
        Warp,
    )

_WHERE = {
    "BorderMode": "service.engine.config",
    "CameraConfig": "service.engine.config",
    "EngineConfig": "service.engine.config",
    "FilterConfig": "service.engine.config",
    "GyroConfig": "service.engine.config",
    "LossConfig": "service.engine.config",
    "Method": "service.engine.config",
    "Mode": "service.engine.config",
    "Motion": "service.engine.config",
    "RollingShutterConfig": "service.engine.config",
    "RollingShutterSource": "service.engine.config",
    "Space": "service.engine.config",
    "TrackerConfig": "service.engine.config",
    "PipelinedStabilizer": "service.engine.pipeline",
    "Counters": "service.engine.result",
    "FrameResult": "service.engine.result",
    "LockState": "service.engine.result",
    "StageTimings": "service.engine.result",
    "Stabilizer": "service.engine.stabilizer",
    "CornerHomography": "service.engine.warps",
    "RigidWarp": "service.engine.warps",
    "Warp": "service.engine.warps",
}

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


if not TYPE_CHECKING:  # mypy checks the names above, and a misspelt one stays an error

    def __getattr__(name: str) -> object:
        where = _WHERE.get(name)
        if where is None:
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(where), name)
        globals()[name] = value  # the next access is a plain lookup
        return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
