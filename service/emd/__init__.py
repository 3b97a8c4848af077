"""Offline high-quality stabilizer (EMD joint optimisation, docs/CONVENTIONS.md "Offline
stabilizer"). Pure computation: numpy, OpenCV, scipy, PyEMD; the caller hands frames in.

    from service.emd import EmdStabilizer, EmdConfig
    stab = EmdStabilizer(EmdConfig())
    result = stab.stabilize(lambda: read_frames(path), sink=lambda f: write(f.image))
"""

from service.emd.completion import Completer, Completion, CompletionSource
from service.emd.config import (
    CompletionConfig,
    EmdConfig,
    MeshConfig,
    MotionConfig,
    RenderConfig,
    SignalConfig,
    SmoothingConfig,
)
from service.emd.errors import Cancelled, EmdError, FrameError, SourceError
from service.emd.results import (
    Analysis,
    FrameMotion,
    NeighbourLink,
    Plan,
    RenderedFrame,
    Report,
    SignalFit,
)
from service.emd.stabilizer import EmdStabilizer, FrameSource, StabilizationResult

__all__ = [
    "Analysis",
    "Cancelled",
    "Completer",
    "Completion",
    "CompletionConfig",
    "CompletionSource",
    "EmdConfig",
    "EmdError",
    "EmdStabilizer",
    "FrameError",
    "FrameMotion",
    "FrameSource",
    "MeshConfig",
    "MotionConfig",
    "NeighbourLink",
    "Plan",
    "RenderConfig",
    "RenderedFrame",
    "Report",
    "SignalConfig",
    "SignalFit",
    "SmoothingConfig",
    "SourceError",
    "StabilizationResult",
]
