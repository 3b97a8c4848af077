"""One job's work: the clip through :func:`service.media.emd_file.stabilize_file` into the
job's folder, in this thread or in a child process.

Outputs are written under temporary names (``*.part.*``) and moved into place only when
the whole run succeeded, so a folder never holds a half-written result under a final name.
Failures become a :class:`JobFailed` whose message is the reason the client reads
(:func:`failure_reason`); cancellation raises ``service.emd.Cancelled``.

Child processes (``jobs_isolation="process"``) start with the ``spawn`` method, lower the
CPU priority of all their threads to the lowest (nice 19 and ``SCHED_IDLE``) and use one
OpenCV thread, then report over a pipe:
``("progress", stage, fraction)`` messages and one final ``("done", JobResult JSON)``,
``("failed", reason)`` or ``("cancelled",)``.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable
from multiprocessing.connection import Connection
from multiprocessing.synchronize import Event
from pathlib import Path

import cv2

from service.emd import Cancelled, EmdError, SourceError
from service.jobs.models import Job, JobResult
from service.media.emd_file import stabilize_file
from service.media.video import VideoFileError

log = logging.getLogger(__name__)

VIDEO = "video.mp4"
PREVIEW = "input.mp4"
REPORT = "report.json"
#: the files of a finished job a client may fetch (GET /jobs/{id}/result/{name})
RESULT_FILES = (VIDEO, PREVIEW, REPORT)
#: lowest CPU priority (nice value) of job threads and processes
LOW_PRIORITY = 19

ProgressFn = Callable[[str, float], None]
StopFn = Callable[[], bool]


class JobFailed(Exception):
    """The job cannot complete; the message is the reason shown to the client."""


def lower_priority(native_id: int = 0) -> None:
    """Lower the CPU priority of one thread (Linux: its native id; 0: the calling thread)
    to the lowest: nice 19 and, where the OS has it, ``SCHED_IDLE`` (runs only on CPU time
    nothing else wants). A failure is logged, never raised."""
    try:
        os.setpriority(os.PRIO_PROCESS, native_id, LOW_PRIORITY)
    except (OSError, AttributeError) as exc:  # not permitted, or not on this platform
        log.warning("cannot lower the priority of job worker %s: %s", native_id, exc)
    idle = getattr(os, "SCHED_IDLE", None)
    if idle is not None:
        try:
            os.sched_setscheduler(native_id, idle, os.sched_param(0))
        except OSError as exc:
            log.debug("SCHED_IDLE refused for %s: %s", native_id, exc)


def lower_process_priority() -> None:
    """Lower every thread of this process (Linux lists them in /proc/self/task; threads
    started at import, such as the BLAS pool's, would otherwise keep the normal priority),
    and the threads it starts later inherit it."""
    tasks = Path("/proc/self/task")
    ids = [int(t.name) for t in tasks.iterdir()] if tasks.is_dir() else [0]
    for tid in ids:
        lower_priority(tid)


def failure_reason(exc: BaseException, name: str) -> str:
    """A one-line reason for a failed job on the clip ``name``."""
    text = str(exc)
    if isinstance(exc, SourceError) and "no frames" in text:
        return f"no frame could be decoded from {name!r}: it is empty, corrupt or not a video"
    if isinstance(exc, SourceError):
        return f"reading {name!r} failed: {text}"
    if isinstance(exc, VideoFileError) and text.startswith("cannot open"):
        return (
            f"{name!r} cannot be opened as a video: the file is corrupt, unreadable or not a video"
        )
    if isinstance(exc, VideoFileError):
        return f"video I/O failed: {text}"
    if isinstance(exc, EmdError):
        return f"the stabilizer failed on {name!r}: {text}"
    if isinstance(exc, MemoryError):
        return "out of memory (try max_frames, or a smaller clip)"
    if isinstance(exc, OSError):
        return f"file error: {exc}"
    return f"internal error: {type(exc).__name__}: {text}"


def run_job(
    job: Job,
    input_path: Path,
    folder: Path,
    progress: ProgressFn | None = None,
    should_stop: StopFn | None = None,
) -> JobResult:
    """Run ``job`` on ``input_path``; outputs go to ``folder``. Raises JobFailed or
    Cancelled."""
    folder.mkdir(parents=True, exist_ok=True)
    parts = {name: folder / name.replace(".", ".part.", 1) for name in RESULT_FILES}
    opts = job.options
    try:
        done = stabilize_file(
            input_path,
            parts[VIDEO],
            opts.emd_config(),
            report=parts[REPORT],
            preview=parts[PREVIEW],
            max_frames=opts.max_frames,
            progress=progress,
            should_stop=should_stop,
            cropping_rate=opts.cropping_rate,
        )
    except Cancelled:
        _remove(parts.values())
        raise
    except Exception as exc:
        _remove(parts.values())
        raise JobFailed(failure_reason(exc, job.input)) from exc
    for name, part in parts.items():
        os.replace(part, folder / name)
    return JobResult(
        video=VIDEO,
        input_preview=PREVIEW,
        report=REPORT,
        frames=done.frames,
        measures={k: (v if v == v else None) for k, v in done.measures.items()},
        seconds=done.seconds,
        cpu_seconds=done.cpu_seconds,
    )


def _remove(paths: Iterable[Path]) -> None:
    for p in paths:
        p.unlink(missing_ok=True)


class _Throttle:
    """Forwards progress when the stage changes or the fraction moved by >= ``step``."""

    def __init__(self, send: ProgressFn, step: float = 0.005) -> None:
        self._send, self._step = send, step
        self._last: tuple[str, float] = ("", -1.0)

    def __call__(self, stage: str, fraction: float) -> None:
        last_stage, last = self._last
        if stage != last_stage or fraction - last >= self._step or fraction >= 1.0:
            self._last = (stage, fraction)
            self._send(stage, fraction)


def child_main(job_json: str, input_path: str, folder: str, conn: Connection, stop: Event) -> None:
    """Entry point of a job's child process (see the module docstring).

    The child also stops (as if cancelled) when its parent is gone: a service killed
    without a chance to stop its jobs leaves no orphan writing into the job's folder while
    the restarted service runs the job again."""
    lower_process_priority()
    cv2.setNumThreads(1)
    job = Job.model_validate_json(job_json)
    parent = os.getppid()
    orphaned = False

    def send(msg: tuple[object, ...]) -> None:
        nonlocal orphaned
        try:
            conn.send(msg)
        except OSError:  # the parent's end is closed: it died
            orphaned = True

    def should_stop() -> bool:
        return orphaned or stop.is_set() or os.getppid() != parent

    try:
        result = run_job(
            job,
            Path(input_path),
            Path(folder),
            progress=_Throttle(lambda s, f: send(("progress", s, f))),
            should_stop=should_stop,
        )
    except Cancelled:
        send(("cancelled",))
    except JobFailed as exc:
        send(("failed", str(exc)))
    except BaseException as exc:  # the parent must hear of every end
        send(("failed", failure_reason(exc, job.input)))
    else:
        send(("done", result.model_dump_json()))
    finally:
        conn.close()
