"""``/jobs``: batch jobs of the offline EMD stabilizer (docs/API.md, "Jobs").

``GET /jobs``, ``POST /jobs`` (a clip of the recordings folder), ``POST /jobs/upload``
(the clip as the raw request body, streamed to disk), ``GET /jobs/recordings`` (the clips a
job may name), ``GET /jobs/{id}``, ``GET /jobs/{id}/result`` (links and summary of a done
job), ``GET /jobs/{id}/result/{file}`` (``video.mp4``, ``input.mp4``, ``report.json``;
HTTP range requests work, so a browser can seek), ``DELETE /jobs/{id}`` (cancel).

The job manager lives on ``app.state.jobs`` (set by the app factory; None: every route
answers 503). Refusals answer ``{"detail": "<message>"}``: 400 for a refused path,
404 unknown job or clip, 409 wrong state, 413 too large, 422 invalid options, 503 jobs or
the recordings folder not configured.
"""

from __future__ import annotations

import os
from pathlib import Path as FsPath
from typing import Annotated, Any

import anyio.to_thread
from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request, Response, status
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.convertors import Convertor, register_url_convertor

from service.api.deps import RawBody, RequireApiKey, RequireViewer, validate_body
from service.api.errors import responses as error_responses
from service.api.models import ErrorOut
from service.jobs import (
    Job,
    JobConflictError,
    JobInputMissingError,
    JobManager,
    JobNotFoundError,
    JobOptions,
    JobPathError,
    JobRequest,
    JobState,
    JobsUnavailableError,
)
from service.jobs.paths import confine


class _JobIdConvertor(Convertor[str]):
    """A job id in a path: 12 lowercase hex digits. As a route convertor (not only a
    pattern) it keeps ``/jobs/recordings`` and ``/jobs/upload`` from matching the
    ``/jobs/{job_id}`` routes: a method those paths lack answers 405 with a true Allow."""

    regex = "[a-f0-9]{12}"

    def convert(self, value: str) -> str:
        return value

    def to_string(self, value: str) -> str:
        return value


register_url_convertor("jobid", _JobIdConvertor())

router = APIRouter(prefix="/jobs", tags=["jobs"])

UPLOAD_PATH = "/jobs/upload"
#: clip suffixes listed by GET /jobs/recordings
VIDEO_SUFFIXES = frozenset({".mp4", ".m4v", ".mov", ".avi", ".mkv", ".webm", ".mpg", ".ts"})
MAX_LISTED = 500
_WRITE_CHUNK = 1 << 20
_MEDIA = {".mp4": "video/mp4", ".json": "application/json"}

JobId = Annotated[str, Path(pattern=r"^[a-f0-9]{12}$", description="job id")]
Responses = dict[int | str, dict[str, Any]]
_NOT_FOUND: Responses = {404: {"model": ErrorOut, "description": "no such job"}}
# who may call: reads need the viewer key (or none on loopback), changes the operator key
_AUTH: Responses = error_responses(401, 403, 422, 429)
_READ: Responses = error_responses(401, 422, 429)
_OFF: Responses = {503: {"model": ErrorOut, "description": "jobs are not configured"}}


def get_jobs(request: Request) -> JobManager:
    jobs = getattr(request.app.state, "jobs", None)
    if not isinstance(jobs, JobManager):
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "batch jobs are not enabled")
    return jobs


JobsDep = Annotated[JobManager, Depends(get_jobs)]


class JobOut(Job):
    """A job as the API answers it: the stored job plus the URLs of its resources."""

    links: dict[str, str] = Field(default_factory=dict)

    @classmethod
    def of(cls, job: Job) -> JobOut:
        links = {"self": f"/jobs/{job.id}"}
        if job.state is JobState.DONE and job.result is not None:
            links["result"] = f"/jobs/{job.id}/result"
            links["video"] = f"/jobs/{job.id}/result/{job.result.video}"
            links["report"] = f"/jobs/{job.id}/result/{job.result.report}"
            if job.result.input_preview:
                links["input"] = f"/jobs/{job.id}/result/{job.result.input_preview}"
        return cls(**job.model_dump(), links=links)


class ResultOut(BaseModel):
    """``GET /jobs/{id}/result``: where the files are and the run's summary."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    id: str
    video: str = Field(..., description="URL of the stabilized video (H.264 MP4)")
    input: str | None = Field(None, description="URL of the input as H.264 MP4")
    report: str = Field(..., description="URL of the report (JSON)")
    frames: int
    measures: dict[str, float | None]
    seconds: float
    cpu_seconds: float


class RecordingsOut(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    configured: bool = Field(..., description="a recordings folder is configured")
    clips: list[str] = Field(default_factory=list, description="paths relative to it")
    truncated: bool = False


def _refusal(exc: Exception) -> HTTPException:
    if isinstance(exc, JobPathError):
        return HTTPException(status.HTTP_400_BAD_REQUEST, str(exc))
    if isinstance(exc, JobInputMissingError | JobNotFoundError):
        return HTTPException(status.HTTP_404_NOT_FOUND, str(exc))
    if isinstance(exc, JobConflictError):
        return HTTPException(status.HTTP_409_CONFLICT, str(exc))
    if isinstance(exc, JobsUnavailableError):  # no recordings folder: a state, not a fault
        return HTTPException(status.HTTP_409_CONFLICT, str(exc))
    raise exc


@router.get(
    "",
    response_model=list[JobOut],
    dependencies=[RequireViewer],
    responses={**_READ, **_OFF},
    summary="List jobs, newest first",
)
def list_jobs(jobs: JobsDep) -> list[JobOut]:
    return [JobOut.of(j) for j in jobs.list()]


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=JobOut,
    dependencies=[RequireApiKey],
    responses={
        **_AUTH,
        **_OFF,
        **error_responses(413),
        400: {"model": ErrorOut, "description": "the path is refused (outside the folder)"},
        404: {"model": ErrorOut, "description": "no such clip in the recordings folder"},
        409: {"model": ErrorOut, "description": "no recordings folder is configured"},
        422: {"model": ErrorOut, "description": "invalid body or options"},
    },
    summary="Start a job on a clip of the recordings folder",
)
def create_job(request: JobRequest, raw: RawBody, jobs: JobsDep, response: Response) -> JobOut:
    request = validate_body(JobRequest, raw)  # exactly what the schema allows
    try:
        job = jobs.submit(request)
    except (JobPathError, JobInputMissingError, JobsUnavailableError) as exc:
        raise _refusal(exc) from exc
    response.headers["Location"] = f"/jobs/{job.id}"
    return JobOut.of(job)


def _option(name: str) -> Any:
    """The query parameter of a ``JobOptions`` field: its description and bounds."""
    info = JobOptions.model_fields[name]
    bounds = {k: getattr(m, k) for m in info.metadata for k in ("ge", "le") if hasattr(m, k)}
    return Query(description=info.description, **bounds)


@router.post(
    "/upload",
    status_code=status.HTTP_201_CREATED,
    response_model=JobOut,
    dependencies=[RequireApiKey],
    responses={
        **_AUTH,
        **_OFF,
        413: {"model": ErrorOut, "description": "larger than the upload limit"},
        422: {"model": ErrorOut, "description": "invalid options"},
    },
    summary="Start a job on an uploaded clip (the raw request body, any video container)",
    openapi_extra={
        "requestBody": {  # an empty body is an empty clip: a failed job, like a corrupt one
            "required": False,
            "content": {
                "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}
            },
        }
    },
)
async def upload_job(
    request: Request,
    jobs: JobsDep,
    response: Response,
    filename: Annotated[
        str, Query(max_length=255, description="the clip's file name")
    ] = "upload.mp4",
    complete: Annotated[bool, Query(description="fill the lost border (completion)")] = False,
    max_frames: Annotated[int | None, _option("max_frames")] = None,
    proc_width: Annotated[int | None, _option("proc_width")] = None,
    max_features: Annotated[int | None, _option("max_features")] = None,
    fidelity: Annotated[float | None, _option("fidelity")] = None,
    smoothing_window: Annotated[int | None, _option("smoothing_window")] = None,
    max_range: Annotated[int | None, _option("max_range")] = None,
    cropping_rate: Annotated[bool, _option("cropping_rate")] = False,
) -> JobOut:
    opts = JobOptions(
        complete=complete, max_frames=max_frames, proc_width=proc_width,
        max_features=max_features, fidelity=fidelity, smoothing_window=smoothing_window,
        max_range=max_range, cropping_rate=cropping_rate,
    )  # fmt: skip
    job_id = jobs.new_id()
    target = jobs.upload_path(job_id, filename)
    limit = jobs.config.upload_max_bytes
    try:
        await _stream_to(request, target, limit)  # an empty or corrupt clip: a failed job
        job = await anyio.to_thread.run_sync(jobs.submit_upload, job_id, filename, opts)
    except BaseException:
        await anyio.to_thread.run_sync(jobs.discard_upload, job_id)
        raise
    response.headers["Location"] = f"/jobs/{job.id}"
    return JobOut.of(job)


async def _stream_to(request: Request, target: FsPath, limit: int) -> int:
    """Write the request body to ``target`` (a .part name first), at most ``limit`` bytes;
    returns its size. Memory use: one chunk of about 1 MiB."""
    part = target.with_name(target.name + ".part")
    await anyio.to_thread.run_sync(lambda: target.parent.mkdir(parents=True, exist_ok=True))
    fh = await anyio.to_thread.run_sync(part.open, "wb")
    size = 0
    buf = bytearray()
    try:
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit:
                raise HTTPException(
                    status.HTTP_413_REQUEST_ENTITY_TOO_LARGE,
                    f"request body too large: at most {limit} bytes are accepted",
                )
            buf += chunk
            if len(buf) >= _WRITE_CHUNK:
                await anyio.to_thread.run_sync(fh.write, bytes(buf))
                buf.clear()
        if buf:
            await anyio.to_thread.run_sync(fh.write, bytes(buf))
    finally:
        await anyio.to_thread.run_sync(fh.close)
    await anyio.to_thread.run_sync(os.replace, part, target)
    return size


@router.get(
    "/recordings",
    response_model=RecordingsOut,
    dependencies=[RequireViewer],
    responses={**_READ, **_OFF},
    summary="Clips of the recordings folder a job may name",
)
def recordings(jobs: JobsDep) -> RecordingsOut:
    root = jobs.config.recordings_dir
    if root is None or not root.is_dir():
        return RecordingsOut(configured=False)
    base = root.resolve()
    clips: list[str] = []
    truncated = False
    for dirpath, dirnames, filenames in os.walk(base):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in sorted(filenames):
            rel = (FsPath(dirpath) / name).relative_to(base).as_posix()
            if FsPath(name).suffix.lower() not in VIDEO_SUFFIXES or name.startswith("."):
                continue
            try:
                confine(base, rel)
            except (JobPathError, JobInputMissingError):
                continue  # e.g. a symlink pointing out of the folder
            if len(clips) >= MAX_LISTED:
                truncated = True
                break
            clips.append(rel)
        if truncated:
            break
    return RecordingsOut(configured=True, clips=clips, truncated=truncated)


@router.get(
    "/{job_id:jobid}",
    response_model=JobOut,
    dependencies=[RequireViewer],
    responses={**_READ, **_OFF, **_NOT_FOUND},
    summary="Read a job",
)
def get_job(job_id: JobId, jobs: JobsDep) -> JobOut:
    try:
        return JobOut.of(jobs.get(job_id))
    except JobNotFoundError as exc:
        raise _refusal(exc) from exc


@router.get(
    "/{job_id:jobid}/result",
    response_model=ResultOut,
    dependencies=[RequireViewer],
    responses={
        **_READ,
        **_OFF,
        **_NOT_FOUND,
        409: {"model": ErrorOut, "description": "the job is not done"},
    },
    summary="The result of a done job: file URLs and summary measures",
)
def get_result(job_id: JobId, jobs: JobsDep) -> ResultOut:
    try:
        job = jobs.get(job_id)
        if job.state is not JobState.DONE or job.result is None:
            raise JobConflictError(
                f"job {job_id} is {job.state.value}"
                + (f": {job.error}" if job.error else "")
                + "; a result exists only for done jobs"
            )
    except (JobNotFoundError, JobConflictError) as exc:
        raise _refusal(exc) from exc
    r = job.result
    url = f"/jobs/{job_id}/result"
    return ResultOut(
        id=job_id,
        video=f"{url}/{r.video}",
        input=f"{url}/{r.input_preview}" if r.input_preview else None,
        report=f"{url}/{r.report}",
        frames=r.frames,
        measures=r.measures,
        seconds=r.seconds,
        cpu_seconds=r.cpu_seconds,
    )


@router.get(
    "/{job_id:jobid}/result/{name}",
    response_class=FileResponse,
    dependencies=[RequireViewer],
    responses={
        200: {"content": {"video/mp4": {}, "application/json": {}}},
        **_READ,
        **_OFF,
        **_NOT_FOUND,
        409: {"model": ErrorOut, "description": "the job is not done"},
    },
    summary="A file of a done job: video.mp4, input.mp4 or report.json",
)
def get_result_file(
    job_id: JobId,
    name: Annotated[str, Path(max_length=32, description="video.mp4, input.mp4, report.json")],
    jobs: JobsDep,
) -> FileResponse:
    try:
        path = jobs.result_file(job_id, name)
    except (JobNotFoundError, JobConflictError) as exc:
        raise _refusal(exc) from exc
    return FileResponse(
        path,
        media_type=_MEDIA.get(path.suffix, "application/octet-stream"),
        headers={"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff"},
    )


@router.post(
    "/{job_id:jobid}/cancel",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobOut,
    dependencies=[RequireApiKey],
    responses={
        **_AUTH,
        **_OFF,
        **_NOT_FOUND,
        409: {"model": ErrorOut, "description": "finished"},
    },
    summary="Cancel a queued or running job (a running one stops at its next frame); it "
    "stays listed as cancelled",
)
def cancel_job(job_id: JobId, jobs: JobsDep) -> JobOut:
    try:
        return JobOut.of(jobs.cancel(job_id))
    except (JobNotFoundError, JobConflictError) as exc:
        raise _refusal(exc) from exc


@router.delete(
    "/{job_id:jobid}",
    status_code=status.HTTP_204_NO_CONTENT,
    dependencies=[RequireApiKey],
    responses={**_AUTH, **_OFF, **_NOT_FOUND},
    summary="Delete a job and its files (a queued one never runs, a running one is "
    "cancelled first: its files go once it has stopped)",
)
def delete_job(job_id: JobId, jobs: JobsDep) -> Response:
    try:
        jobs.delete(job_id)
    except JobNotFoundError as exc:
        raise _refusal(exc) from exc
    return Response(status_code=status.HTTP_204_NO_CONTENT)


__all__ = ["UPLOAD_PATH", "JobOut", "ResultOut", "get_jobs", "router"]
