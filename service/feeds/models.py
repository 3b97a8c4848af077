"""Feed definitions and statistics: the contract between the feed manager and the API.

A feed is one camera stream: an input key expression on zenoh, one engine instance,
and an output prefix under which stabilized frames and per-frame meta are published.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from service.engine.config import EngineConfig
from service.engine.result import LockState
from service.transport.wire import FrameEncoding

FEED_ID_PATTERN = r"^[a-z0-9][a-z0-9_-]{0,62}$"
# zenoh key expressions: '/'-separated chunks, no empty chunk; we refuse the
# characters zenoh reserves ('#', '?', '$' outside wildcards) and whitespace.
KEY_PATTERN = r"^[A-Za-z0-9_\-.*@]+(/[A-Za-z0-9_\-.*@]+)*$"


Which = Literal["stabilized", "raw"]
"""Which of a feed's frames: its stabilized output or its raw input."""


class FeedExistsError(Exception):
    """A feed with this id exists already."""


class FeedNotFoundError(Exception):
    """No feed with this id."""


class OutputConfig(BaseModel):
    """How a feed publishes its stabilized frames."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    encoding: FrameEncoding = Field(FrameEncoding.JPEG, description="stabilized frame payload")
    jpeg_quality: int = Field(85, ge=10, le=100, description="JPEG quality when encoding=jpeg")
    publish_frames: bool = Field(True, description="publish stabilized frames (meta always)")


class FeedSpec(BaseModel):
    """A feed's persistent definition."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    id: str = Field(..., pattern=FEED_ID_PATTERN, description="feed id, used in key expressions")
    input_key: str | None = Field(
        None,
        pattern=KEY_PATTERN,
        max_length=256,
        description="raw frames key expression; default stillpoint/<id>/raw",
    )
    output_prefix: str | None = Field(
        None,
        pattern=KEY_PATTERN,
        max_length=256,
        description="publishes <prefix>/stabilized and <prefix>/meta; default stillpoint/<id>",
    )
    engine: EngineConfig = Field(default_factory=EngineConfig)
    output: OutputConfig = Field(default_factory=OutputConfig)

    @field_validator("output_prefix")
    @classmethod
    def _no_wildcards(cls, v: str | None) -> str | None:
        if v is not None and "*" in v:
            raise ValueError("output_prefix must not contain wildcards")
        return v

    @property
    def resolved_input_key(self) -> str:
        return self.input_key or f"stillpoint/{self.id}/raw"

    @property
    def resolved_output_prefix(self) -> str:
        return self.output_prefix or f"stillpoint/{self.id}"

    @property
    def stabilized_key(self) -> str:
        return f"{self.resolved_output_prefix}/stabilized"

    @property
    def meta_key(self) -> str:
        return f"{self.resolved_output_prefix}/meta"


class FeedPatch(BaseModel):
    """A partial update. ``engine`` and ``output`` are deep-merged into the current values."""

    model_config = ConfigDict(extra="forbid")

    input_key: str | None = Field(None, pattern=KEY_PATTERN, max_length=256)
    output_prefix: str | None = Field(None, pattern=KEY_PATTERN, max_length=256)
    engine: dict[str, Any] | None = Field(None, description="partial EngineConfig")
    output: dict[str, Any] | None = Field(None, description="partial OutputConfig")


def deep_merge(base: dict[str, Any], patch: dict[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``patch``, nested dicts merged key by key (neither is modified)."""
    merged = dict(base)
    for key, value in patch.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = deep_merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def apply_patch(spec: FeedSpec, patch: FeedPatch) -> FeedSpec:
    """Return ``spec`` updated by ``patch``; raises pydantic.ValidationError on bad values."""
    data = spec.model_dump(mode="json")
    return FeedSpec.model_validate(
        deep_merge(data, patch.model_dump(mode="json", exclude_unset=True))
    )


class FeedStats(BaseModel):
    """Rolling statistics of a running feed (GET /feeds/{id}/stats)."""

    id: str
    lock: LockState | None = Field(None, description="None until the first frame")
    frames_received: int = 0
    frames_processed: int = 0
    frames_dropped: int = Field(0, description="stale frames replaced by newer ones (latest wins)")
    frames_rejected: int = Field(0, description="undecodable or invalid payloads")
    fps: float = Field(0.0, description="processed frames/s over the last few seconds")
    latency_ms_p50: float | None = None
    latency_ms_p99: float | None = None
    mean_correction_px: float | None = Field(None, description="mean corner displacement, px")
    fd: float | None = Field(None, description="frame displacement to the reference, px")
    mpvd: float | None = Field(None, description="running mean pixel value difference")
    reference_index: int | None = None
    reference_resets: int = 0
    width: int | None = None
    height: int | None = None
    last_error: str | None = None
    counters: dict[str, int] = Field(default_factory=dict, description="engine counters")


__all__ = [
    "FEED_ID_PATTERN",
    "FeedExistsError",
    "FeedNotFoundError",
    "FeedPatch",
    "FeedSpec",
    "FeedStats",
    "OutputConfig",
    "ValidationError",
    "Which",
    "apply_patch",
    "deep_merge",
]
