"""Response and request models of the REST API that are not feed definitions.

Feed definitions, patches and stats are reused from :mod:`service.feeds.models`
(``FeedSpec``, ``FeedPatch``, ``FeedStats``); this module only adds the API's own shapes.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from service.feeds.models import FeedSpec, FeedState


class _Out(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class FeedKeys(_Out):
    """The zenoh key expressions a feed uses, resolved from its spec."""

    input: str = Field(..., description="raw frames are read from this key expression")
    imu: str = Field(..., description="IMU batches are read from this key expression")
    stabilized: str = Field(..., description="stabilized frames are published here")
    meta: str = Field(..., description="one JSON meta record per processed frame")


class FeedOut(FeedSpec):
    """A feed definition as the API returns it: the spec plus its resolved keys."""

    keys: FeedKeys

    @classmethod
    def from_spec(cls, spec: FeedSpec) -> FeedOut:
        keys = FeedKeys(
            input=spec.resolved_input_key,
            imu=spec.resolved_imu_key,
            stabilized=spec.stabilized_key,
            meta=spec.meta_key,
        )
        return cls(**spec.model_dump(), keys=keys)


class ReferenceReset(_Out):
    """Answer to ``POST /feeds/{id}/reference``."""

    id: str
    status: Literal["requested"] = Field(
        "requested", description="the next processed frame becomes the new reference"
    )


class ZenohHealth(_Out):
    """State of the service's zenoh session."""

    open: bool = Field(..., description="the session is open")
    zid: str | None = Field(None, description="this session's zenoh id")
    routers: int = Field(0, ge=0, description="routers this session is connected to")
    peers: int = Field(0, ge=0, description="peers this session is connected to")


class FeedWorkerHealth(_Out):
    """State of one feed's worker."""

    id: str
    alive: bool | None = Field(
        None, description="the worker threads run (null: the manager does not report it)"
    )
    state: FeedState | None = Field(None, description="waiting, running, stalled, failed")
    seconds_since_last_frame: float | None = None
    frames_processed: int = Field(0, ge=0)
    last_error: str | None = None


class CapacityOut(_Out):
    """What the frame governor measured over the last 5 s (``service.feeds.governor``)."""

    slots: int = Field(..., description="frames processed at once at most")
    busy: float = Field(..., description="share of slot-time in use, 0..1")
    frame_ms: float | None = Field(None, description="mean cost of one frame, ms")
    capacity_fps: float | None = Field(None, description="frames/s the slots sustain")
    granted_fps: float = Field(..., description="frames/s processed (granted a slot)")
    waiting: int = Field(..., description="feeds waiting for a slot now")
    saturated: bool = Field(..., description="every slot busy and feeds waiting")


class Health(_Out):
    """Answer to ``GET /health``: ``ok`` when zenoh is open (in client mode: with a router
    reachable) and no feed has failed; else ``degraded`` with the reasons."""

    status: Literal["ok", "degraded"]
    version: str
    reasons: list[str] = Field(default_factory=list, description="why degraded (or warnings)")
    zenoh: ZenohHealth
    feeds: list[FeedWorkerHealth]
    capacity: CapacityOut | None = None


class FieldError(_Out):
    """One invalid field of a 422 answer."""

    loc: str = Field(..., description="dotted location, e.g. engine.method or query.which")
    msg: str
    type: str


class ErrorOut(_Out):
    """Every error answer: ``{"detail": "<message>"}`` (422 adds the field errors)."""

    detail: str = Field(..., description="what went wrong, one readable line")
    errors: list[FieldError] | None = Field(None, description="422 only: each invalid field")
