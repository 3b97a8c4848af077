"""The batch job model: what a client asks for, what the service keeps and answers.

A job stabilizes one clip with the offline EMD stabilizer. Its ``input`` is a path
relative to the configured recordings folder (``source="recording"``) or the name of an
uploaded file (``source="upload"``, stored in the job's own folder). ``options`` is a
validated subset of :class:`service.emd.EmdConfig` (unset fields keep the stabilizer's
defaults) plus ``complete``. States::

    queued -> running -> done | failed | cancelled
    queued -> cancelled

``stage`` is ``queued``, ``analyse``, ``plan``, ``render``, ``finish`` or the final state;
``progress`` in [0, 1] over the whole job (analyse 0-0.45, plan 0.45-0.5, render 0.5-1).
"""

from __future__ import annotations

import datetime as dt
from enum import StrEnum
from typing import Any, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, model_validator

from service.emd import EmdConfig


class JobState(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"
    CANCELLED = "cancelled"

    @property
    def finished(self) -> bool:
        return self in (JobState.DONE, JobState.FAILED, JobState.CANCELLED)


#: share of the whole job's progress at the start of each stage
STAGE_SPAN: dict[str, tuple[float, float]] = {
    "analyse": (0.0, 0.45),
    "plan": (0.45, 0.5),
    "render": (0.5, 1.0),
}


class JobError(Exception):
    """Base of the jobs package's refusals (the API maps them to 4xx)."""


class JobNotFoundError(JobError, KeyError):
    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "no such job"


class JobPathError(JobError, ValueError):
    """A client-named path was refused (outside the recordings folder, malformed, ...)."""


class JobInputMissingError(JobError, FileNotFoundError):
    """The named clip does not exist inside the recordings folder."""


class JobConflictError(JobError, RuntimeError):
    """The job is not in a state that allows the call (cancel a finished job, fetch the
    result of a running one)."""


class JobsUnavailableError(JobError, RuntimeError):
    """The service has no job manager, or no recordings folder for a path-based job."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _emd_bounds(section: str, key: str) -> dict[str, Any]:
    """``ge`` / ``le`` of ``EmdConfig.<section>.<key>``: an option's schema states exactly
    the stabilizer's bounds."""
    sub = EmdConfig.model_fields[section].annotation
    assert isinstance(sub, type) and issubclass(sub, BaseModel)
    out: dict[str, Any] = {}
    for m in sub.model_fields[key].metadata:
        for name in ("ge", "le", "gt", "lt"):
            if getattr(m, name, None) is not None:
                out[name] = getattr(m, name)
    return out


class JobOptions(_Model):
    """The options a client may set; None keeps the stabilizer's default.

    Bounds are those of :class:`service.emd.EmdConfig` (checked by building it).
    """

    complete: bool = Field(
        False, description="fill the lost border from neighbouring frames (video completion)"
    )
    max_frames: int | None = Field(
        None, ge=1, le=10**7, description="stabilize only the first N frames"
    )
    proc_width: int | None = Field(
        None,
        description="motion.proc_width: SIFT image width, px",
        **_emd_bounds("motion", "proc_width"),
    )
    max_features: int | None = Field(
        None, description="motion.max_features per frame", **_emd_bounds("motion", "max_features")
    )
    fidelity: float | None = Field(
        None, description="signal.fidelity: W of Eq. 4", **_emd_bounds("signal", "fidelity")
    )
    smoothing_window: int | None = Field(
        None, description="smoothing.window, frames", **_emd_bounds("smoothing", "window")
    )
    max_range: int | None = Field(
        None,
        description="completion.max_range: neighbours on each side, frames",
        **_emd_bounds("completion", "max_range"),
    )
    cropping_rate: bool = Field(
        False, description="also measure the paper's Cropping Rate (SIFT per output frame)"
    )

    def emd_config(self) -> EmdConfig:
        """The stabilizer configuration these options give (raises pydantic.ValidationError
        when a value is out of the stabilizer's bounds)."""
        data: dict[str, dict[str, Any]] = {
            "motion": {},
            "signal": {},
            "smoothing": {},
            "completion": {"enabled": self.complete},
        }
        pairs = [
            ("motion", "proc_width", self.proc_width),
            ("motion", "max_features", self.max_features),
            ("signal", "fidelity", self.fidelity),
            ("smoothing", "window", self.smoothing_window),
            ("completion", "max_range", self.max_range),
        ]
        for section, key, value in pairs:
            if value is not None:
                data[section][key] = value
        return EmdConfig.model_validate(data)

    @model_validator(mode="after")
    def _within_bounds(self) -> Self:
        self.emd_config()
        return self


class JobRequest(_Model):
    """Body of ``POST /jobs``: a clip of the recordings folder and the options."""

    input: str = Field(
        ...,
        min_length=1,
        max_length=1024,
        description="path of the clip relative to the recordings folder (no '..', not "
        "absolute; symlinks must stay inside)",
    )
    kind: Literal["emd"] = Field("emd", description="the job's method: the offline stabilizer")
    options: JobOptions = Field(default_factory=JobOptions)


class JobResult(_Model):
    """Files of a finished job, relative to its folder under the results folder."""

    video: str = Field(..., description="the stabilized video (H.264 MP4)")
    input_preview: str | None = Field(
        None, description="the input re-encoded as H.264 MP4 (browser-playable)"
    )
    report: str = Field(..., description="per-frame report and summary (JSON)")
    frames: int = Field(..., ge=0)
    measures: dict[str, float | None] = Field(default_factory=dict)
    seconds: float = Field(..., ge=0.0, description="wall-clock seconds of the run")
    cpu_seconds: float = Field(..., ge=0.0, description="CPU seconds of the run")


def now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class Job(_Model):
    """A job as it is stored and answered."""

    id: str = Field(..., pattern=r"^[a-f0-9]{12}$")
    kind: Literal["emd"] = "emd"
    source: Literal["recording", "upload"]
    input: str = Field(..., description="recordings-relative path, or the uploaded name")
    options: JobOptions = Field(default_factory=JobOptions)
    state: JobState = JobState.QUEUED
    stage: str = "queued"
    progress: float = Field(0.0, ge=0.0, le=1.0)
    error: str | None = Field(None, description="why the job failed (failed jobs only)")
    note: str | None = Field(None, description="e.g. that the job was restarted")
    attempts: int = Field(0, ge=0, description="times the job has been started")
    frames: int | None = Field(None, description="frames of the clip, when known")
    created: dt.datetime = Field(default_factory=now)
    started: dt.datetime | None = None
    finished: dt.datetime | None = None
    result: JobResult | None = None

    def evolve(self, **changes: Any) -> Job:
        """A copy with ``changes`` applied (validated)."""
        return Job.model_validate({**self.model_dump(), **changes})
