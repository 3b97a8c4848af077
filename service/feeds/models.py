"""Feed definitions and statistics: the contract between the feed manager and the API.

A feed is one camera stream: an input key expression on zenoh, one engine instance,
and an output prefix under which stabilized frames and per-frame meta are published.
"""

from __future__ import annotations

from enum import StrEnum
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model, field_validator

from service.camera_model import CALIBRATED_FIELDS
from service.engine.config import EngineConfig
from service.engine.result import LockState
from service.transport.keys import KEY_EXPR_PATTERN, KEY_PATTERN, check_key_expr
from service.transport.meta import CalibrationReport
from service.transport.wire import (
    DEFAULT_MAX_PIXELS,
    MAX_DIMENSION,
    MIN_DIMENSION,
    DecodeLimits,
    FrameEncoding,
)

FEED_ID_PATTERN = r"^[a-z0-9][a-z0-9_-]{0,62}$"
MAX_KEY_LENGTH = 256


Which = Literal["stabilized", "raw"]
"""Which of a feed's frames: its stabilized output or its raw input."""


class FeedExistsError(Exception):
    """A feed with this id exists already, or the definition conflicts with another feed
    (output prefix taken, input key overlapping an output, too many feeds)."""


class FeedUnavailableError(Exception):
    """The feed exists but cannot run (failed): control calls on it are refused (503)."""


class FeedNotFoundError(Exception):
    """No feed with this id."""


class OutputConfig(BaseModel):
    """How a feed publishes its stabilized frames."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    encoding: FrameEncoding = Field(FrameEncoding.JPEG, description="stabilized frame payload")
    jpeg_quality: int = Field(85, ge=10, le=100, description="JPEG quality when encoding=jpeg")
    publish_frames: bool = Field(True, description="publish stabilized frames (meta always)")


class InputPolicy(BaseModel):
    """What a feed accepts on its input: cost limits and the size-change rule."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_pixels: int = Field(
        DEFAULT_MAX_PIXELS,
        ge=MIN_DIMENSION * MIN_DIMENSION,
        le=MAX_DIMENSION * MAX_DIMENSION,
        description="pixel budget of one frame (width * height), checked before decoding; "
        "larger frames are rejected as over_budget (default: DCI 4K, 4096 x 2160)",
    )
    size_change_frames: int = Field(
        25,
        ge=1,
        le=10_000,
        description="a frame of another size is rejected (size_change) until this many "
        "consecutive frames have the new size; then the same view at another resolution "
        "keeps the reference, any other size starts a new one (docs/WIRE.md)",
    )
    stall_after_s: float = Field(
        5.0,
        ge=0.5,
        le=3600.0,
        description="a feed that processed frames and then none for this long is 'stalled'",
    )
    imu_hold_ms: float = Field(
        50.0,
        ge=0.0,
        le=500.0,
        description="an IMU feed's frame whose gyro samples have not all arrived yet waits "
        "up to this long for them (IMU batches may lag the frames); 0: never waits. A "
        "frame of a feed without IMU, or whose IMU stopped, never waits",
    )

    @property
    def limits(self) -> DecodeLimits:
        return DecodeLimits(max_pixels=self.max_pixels, min_side=MIN_DIMENSION)


InputKey = Annotated[
    str,
    Field(
        pattern=KEY_EXPR_PATTERN,
        max_length=MAX_KEY_LENGTH,
        description="raw frames key expression (canonical zenoh form; wildcards * and ** "
        "allowed, no '@' or '$'); default stillpoint/<id>/raw. It may not overlap any "
        "feed's output keys (409).",
    ),
]
ImuKey = Annotated[
    str,
    Field(
        pattern=KEY_EXPR_PATTERN,
        max_length=MAX_KEY_LENGTH,
        description="IMU batches key expression (docs/WIRE.md, 'IMU'; same form as "
        "input_key); default stillpoint/<id>/imu. It may not overlap any feed's output keys "
        "nor the feed's own input_key (409).",
    ),
]
OutputPrefix = Annotated[
    str,
    Field(
        pattern=KEY_PATTERN,
        max_length=MAX_KEY_LENGTH - len("/stabilized"),
        description="publishes <prefix>/stabilized and <prefix>/meta (no wildcards, no '@'); "
        "default stillpoint/<id>",
    ),
]


class FeedSpec(BaseModel):
    """A feed's persistent definition."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    id: str = Field(..., pattern=FEED_ID_PATTERN, description="feed id, used in key expressions")
    input_key: InputKey | None = None
    imu_key: ImuKey | None = None
    output_prefix: OutputPrefix | None = None
    engine: EngineConfig = Field(default_factory=EngineConfig)
    output: OutputConfig = Field(default_factory=OutputConfig)
    input: InputPolicy = Field(default_factory=InputPolicy)

    @field_validator("input_key", "imu_key", "output_prefix")
    @classmethod
    def _zenoh_accepts(cls, v: str | None) -> str | None:
        # the patterns match exactly what zenoh accepts (tests/transport/test_keys.py);
        # this is the defence in depth that keeps a TransportError (500) impossible
        return None if v is None else check_key_expr(v)

    @property
    def resolved_input_key(self) -> str:
        return self.input_key or f"stillpoint/{self.id}/raw"

    @property
    def resolved_imu_key(self) -> str:
        return self.imu_key or f"stillpoint/{self.id}/imu"

    @property
    def resolved_output_prefix(self) -> str:
        return self.output_prefix or f"stillpoint/{self.id}"

    @property
    def stabilized_key(self) -> str:
        return f"{self.resolved_output_prefix}/stabilized"

    @property
    def meta_key(self) -> str:
        return f"{self.resolved_output_prefix}/meta"


def partial_model(model: type[BaseModel], name: str) -> type[BaseModel]:
    """``model`` with every field optional (absent = unchanged), nested models partial
    too, the same bounds (and schema extras), unknown fields refused, null refused where
    ``model`` refuses it: the schema of a deep-merged PATCH says exactly what applying it
    accepts."""
    fields: dict[str, Any] = {}
    for field_name, info in model.model_fields.items():
        annotation: Any = info.annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            annotation = partial_model(annotation, f"{name}{annotation.__name__}")
        elif info.metadata:
            annotation = Annotated.__class_getitem__(  # type: ignore[attr-defined]
                (annotation, *info.metadata)
            )
        fields[field_name] = (
            annotation,
            Field(None, description=info.description, json_schema_extra=info.json_schema_extra),
        )
    return create_model(name, __config__=ConfigDict(extra="forbid", frozen=True), **fields)


if TYPE_CHECKING:
    EnginePatch = BaseModel
    OutputPatch = BaseModel
    InputPatch = BaseModel
else:
    EnginePatch = partial_model(EngineConfig, "EnginePatch")
    OutputPatch = partial_model(OutputConfig, "OutputPatch")
    InputPatch = partial_model(InputPolicy, "InputPatch")


class FeedPatch(BaseModel):
    """A partial update. ``engine``, ``output`` and ``input`` are deep-merged into the
    current values (a field left out, or a section given as null, keeps its value);
    ``input_key``, ``imu_key`` or ``output_prefix`` null goes back to the default."""

    model_config = ConfigDict(extra="forbid")

    input_key: InputKey | None = None
    imu_key: ImuKey | None = None
    output_prefix: OutputPrefix | None = None
    engine: EnginePatch | None = Field(None, description="partial EngineConfig")
    output: OutputPatch | None = Field(None, description="partial OutputConfig")
    input: InputPatch | None = Field(None, description="partial InputPolicy")

    @field_validator("input_key", "imu_key", "output_prefix")
    @classmethod
    def _zenoh_accepts(cls, v: str | None) -> str | None:
        return None if v is None else check_key_expr(v)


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
    """Return ``spec`` updated by ``patch``; raises pydantic.ValidationError on bad values.
    A patch that changes a calibrated value of the camera model without giving its
    ``calibration_std`` clears the old one (it described other values)."""
    data = spec.model_dump(mode="json")
    changes = patch.model_dump(mode="json", exclude_unset=True)
    for section in ("engine", "output", "input"):  # null: leave the section unchanged
        if changes.get(section, ...) is None:
            del changes[section]
    merged = deep_merge(data, changes)
    camera = (changes.get("engine") or {}).get("camera") or {}
    if "calibration_std" not in camera:
        old, new = data["engine"]["camera"], merged["engine"]["camera"]
        if any(old.get(k) != new.get(k) for k in CALIBRATED_FIELDS):
            new["calibration_std"] = None
    return FeedSpec.model_validate(merged)


class FeedState(StrEnum):
    """Whether a feed runs: ``waiting`` (no frame processed yet), ``running``,
    ``stalled`` (processed frames, then none for ``input.stall_after_s``), ``failed``
    (cannot run: see ``failure``), ``stopped``."""

    WAITING = "waiting"
    RUNNING = "running"
    STALLED = "stalled"
    FAILED = "failed"
    STOPPED = "stopped"


FeedLock = Literal["locked", "coasting", "lost", "stalled"]


class ImuStats(BaseModel):
    """The feed's IMU input (docs/WIRE.md, "IMU"): messages, samples, the engine's use of
    them and the online calibration."""

    key: str = Field(..., description="the IMU key expression subscribed")
    batches_received: int = Field(0, description="IMU messages received")
    batches_rejected: int = Field(0, description="IMU messages refused by the decoder")
    rejected: dict[str, int] = Field(
        default_factory=dict, description="refused IMU messages by reason (docs/WIRE.md)"
    )
    batches_overflowed: int = Field(
        0, description="decoded batches dropped because 256 waited for the engine"
    )
    seq_gaps: int = Field(0, description="batch sequence numbers skipped (lost batches)")
    seq_out_of_order: int = Field(0, description="batches whose seq was not above the last")
    samples_received: int = Field(0, description="samples in the decoded batches")
    samples_accepted: int = Field(0, description="samples the engine's IMU buffer kept")
    samples_queued: int = Field(
        0,
        description="samples received but not yet handed to the engine: their batches wait "
        "for the next frame (frames and IMU travel on separate keys, so the last batches can "
        "arrive after the last frame)",
    )
    samples_reordered: int = Field(0, description="accepted samples that arrived out of order")
    samples_dropped: dict[str, int] = Field(
        default_factory=dict,
        description="samples the buffer refused, by reason: out_of_range, absurd_time, late, "
        "duplicate, non_finite, bad_shape",
    )
    gaps: int = Field(0, description="gaps over 50 ms between samples")
    clock_resets: int = Field(0, description="IMU clock restarts accepted")
    frames_covered: int = Field(0, description="frames whose exposure the IMU covered")
    frames_uncovered: int = Field(0, description="frames of this IMU feed it did not cover")
    frames_held: int = Field(
        0, description="frames that waited for their samples (input.imu_hold_ms)"
    )
    hold_timeouts: int = Field(0, description="... of which went on without all of them")
    waiting: bool = Field(False, description="a frame is waiting for its samples now")
    in_use: bool = Field(False, description="the gyro covered the last processed frame")
    lag_s: float | None = Field(
        None,
        description="the last processed frame's ts minus the newest sample's time when it "
        "was processed, s: how far the samples trail the frames (negative: ahead, by the "
        "publisher's lead and the frame's own delay); beyond 5 s either way the IMU stopped "
        "or is not on the frames' clock, and last_error says so (null before both came)",
    )
    calibration: CalibrationReport | None = Field(
        None, description="online camera-gyro calibration (null when gyro.calibrate is off)"
    )
    last_error: str | None = Field(
        None,
        description="the last refused IMU message's reason, or the last clock problem "
        "(samples more than 5 s from the frames' ts)",
    )


class FeedStats(BaseModel):
    """Rolling statistics of a running feed (GET /feeds/{id}/stats)."""

    id: str
    state: FeedState = Field(FeedState.WAITING, description="whether the feed runs")
    alive: bool = Field(True, description="the feed's stage threads run (false: failed)")
    failure: str | None = Field(None, description="why the feed cannot run (state failed)")
    seconds_since_last_frame: float | None = Field(
        None, description="since the last processed frame, s (null before the first)"
    )
    lock: FeedLock | None = Field(
        None,
        description="the engine's lock state of the last frame, or 'stalled' while the "
        "feed is stalled; null until the first frame",
    )
    engine_lock: LockState | None = Field(None, description="the engine's last lock state")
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
    imu: ImuStats | None = Field(None, description="the IMU input; null until an IMU message")
    worker: str | None = Field(
        None, description="the cluster worker that owns the feed (null: in-process feeds)"
    )


__all__ = [
    "FEED_ID_PATTERN",
    "FeedExistsError",
    "FeedNotFoundError",
    "FeedPatch",
    "FeedSpec",
    "FeedState",
    "FeedStats",
    "FeedUnavailableError",
    "ImuStats",
    "InputPolicy",
    "OutputConfig",
    "ValidationError",
    "Which",
    "apply_patch",
    "deep_merge",
]
