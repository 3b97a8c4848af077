"""Output-quality measures: what the engine's output looks like, measured.

- :mod:`~service.quality.view`: the output view at processing resolution (``MetricWarper``);
- :mod:`~service.quality.measures`: the paper's fd, mpvd and fgr (Section 5.3);
- :mod:`~service.quality.vibe`: ViBe background subtraction (for fgr);
- :mod:`~service.quality.meter`: all three over a whole video (``QualityMeter``);
- :mod:`~service.quality.online`: the cheap per-feed meter of the service (``FeedQualityMeter``);
- :mod:`~service.quality.registration`: error against ground truth (synthetic clips).
"""

from service.quality.measures import (
    FdParams,
    ForegroundRatio,
    FrameDisplacement,
    RunningMean,
    StreamingMpvd,
    frame_displacement,
    mpvd,
)
from service.quality.meter import QualityMeter, QualitySummary
from service.quality.online import FeedQualityMeter
from service.quality.registration import (
    RegistrationSummary,
    grid_points,
    registration_error,
    registration_error_vectors,
    summarize_registration,
)
from service.quality.vibe import ViBe
from service.quality.view import PROC_WIDTH, MetricWarper, WarpedFrame

__all__ = [
    "PROC_WIDTH",
    "FdParams",
    "FeedQualityMeter",
    "ForegroundRatio",
    "FrameDisplacement",
    "MetricWarper",
    "QualityMeter",
    "QualitySummary",
    "RegistrationSummary",
    "RunningMean",
    "StreamingMpvd",
    "ViBe",
    "WarpedFrame",
    "frame_displacement",
    "grid_points",
    "mpvd",
    "registration_error",
    "registration_error_vectors",
    "summarize_registration",
]
