"""Stillpoint's engine: long-term registration + stabilization of one video feed.

Pure computation (numpy, OpenCV, filterpy; pydantic for the config), no I/O. Conventions
(transform directions, coordinate spaces): docs/CONVENTIONS.md. The engine and its parts
only: the simulator is ``service.sim``, the quality measures ``service.quality``.

    from service.engine import Stabilizer, EngineConfig, Method
    stab = Stabilizer(EngineConfig(method=Method.COMBI_PER))
    res = stab.process(frame)   # FrameResult: warp (input px -> output px), lock, output
"""

from service.engine.config import (
    BorderMode,
    EngineConfig,
    FilterConfig,
    LossConfig,
    Method,
    Mode,
    Space,
    TrackerConfig,
)
from service.engine.pipeline import PipelinedStabilizer
from service.engine.result import Counters, FrameResult, LockState, StageTimings
from service.engine.stabilizer import Stabilizer
from service.engine.warps import CornerHomography, RigidWarp, Warp

__all__ = [
    "BorderMode",
    "CornerHomography",
    "Counters",
    "EngineConfig",
    "FilterConfig",
    "FrameResult",
    "LockState",
    "LossConfig",
    "Method",
    "Mode",
    "PipelinedStabilizer",
    "RigidWarp",
    "Space",
    "Stabilizer",
    "StageTimings",
    "TrackerConfig",
    "Warp",
]
