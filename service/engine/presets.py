"""Named engine configurations.

:func:`paper` is the faithful reproduction of the paper's Section 5.2 estimators: the
improvements Stillpoint makes by default switched off (see docs/CONVENTIONS.md,
"Beyond the paper"): LMedS for the short-term motion, no pre-warp before registration
LK, no least-squares refit on the inlier core, short-term corners re-detected on every
frame and never reseeded from the registration's inliers, raw grey images (no photometric
normalisation).
"""

from __future__ import annotations

from service.engine.config import EngineConfig, Method, ShortFit, TrackerConfig

PAPER_TRACKER = TrackerConfig(
    short_fit=ShortFit.LMEDS,
    prewarp=False,
    refine_iters=0,
    reseed_min=0,
    redetect_below=1.0,
    photometric=False,
    parallax_px=0.0,
)


def paper(method: Method = Method.COMBI_PER, **overrides: object) -> EngineConfig:
    """The paper's estimators for ``method``; ``overrides`` are further EngineConfig fields."""
    return EngineConfig.model_validate(
        {"method": method, "tracker": PAPER_TRACKER.model_dump(), **overrides}
    )


def default(method: Method = Method.COMBI_PER, **overrides: object) -> EngineConfig:
    """Stillpoint's defaults for ``method``."""
    return EngineConfig.model_validate({"method": method, **overrides})
