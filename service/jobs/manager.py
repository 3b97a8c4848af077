"""The job manager: a persisted job list and a bounded pool of workers.

- **Pool**: ``workers`` threads (default 1) take queued jobs in submission order; at most
  that many jobs run at once, whatever is submitted. Each job runs in a child process
  whose threads all run at the lowest CPU priority (nice 19 and ``SCHED_IDLE``) with one
  OpenCV thread (``isolation="process"``, the default: it shares no GIL with the live
  feeds' threads, so a job's Python work (EMD sifting, the per-frame bookkeeping) never
  delays a feed's frame), or in the worker thread itself, lowered the same way on its
  native thread id (``isolation="thread"``: no process start-up, but the GIL and OpenCV's
  and BLAS's thread pools, at normal priority, are shared with the feeds).
- **Persistence**: every change of state is saved atomically (:mod:`.store`); progress is
  saved at most every ``save_interval`` seconds.
- **Restart** (:meth:`JobManager.start`): queued jobs are queued again in their order. A job
  found ``running`` was interrupted by a crash or a kill of the service: it is run again
  *from scratch* (the stabilizer is deterministic and keeps no checkpoint; re-running costs
  at most one run) while it has been started fewer than ``max_attempts`` times, with a
  ``note`` saying so; otherwise it is marked failed with the reason (a job that keeps
  taking the service down, e.g. out of memory, must not loop forever). A graceful
  :meth:`JobManager.close` stops running jobs and re-queues them without counting the
  attempt, so an ordinary restart never fails a job.
- **Cancellation**: a queued job is cancelled at once; a running one is asked to stop (the
  stabilizer polls ``should_stop`` between frames), and a child process that does not end
  within ``stop_grace`` seconds is terminated.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import queue
import secrets
import shutil
import threading
import time
from dataclasses import dataclass
from multiprocessing.synchronize import Event
from pathlib import Path
from typing import Literal

from service.emd import Cancelled
from service.jobs.models import (
    STAGE_SPAN,
    Job,
    JobConflictError,
    JobNotFoundError,
    JobOptions,
    JobRequest,
    JobResult,
    JobState,
    JobsUnavailableError,
    now,
)
from service.jobs.paths import confine, safe_upload_name, upload_suffix
from service.jobs.runner import RESULT_FILES, JobFailed, child_main, lower_priority, run_job
from service.jobs.store import JobStore

log = logging.getLogger(__name__)

Isolation = Literal["process", "thread"]
UPLOAD_STEM = "upload"


@dataclass
class _Running:
    """A job being run: its stop flag (a multiprocessing Event: it works in both modes);
    shutdown: the stop comes from :meth:`JobManager.close`, not from a client."""

    stop: Event
    shutdown: bool = False
    deleted: bool = False  # removed by a client: the folder goes once the child has stopped


@dataclass
class JobsConfig:
    """results_dir: job folders and the uploads; recordings_dir: where named clips live
    (None: uploads only)."""

    results_dir: Path
    recordings_dir: Path | None = None
    workers: int = 1
    isolation: Isolation = "process"
    max_attempts: int = 2
    upload_max_bytes: int = 2 * 1024**3
    save_interval: float = 2.0
    stop_grace: float = 15.0


class JobManager:
    """Owns the jobs: submit, list, read, cancel; runs them on the pool (module docstring)."""

    def __init__(self, store: JobStore, config: JobsConfig) -> None:
        self.store, self.config = store, config
        self._lock = threading.RLock()
        self._jobs: dict[str, Job] = {}
        self._queue: queue.Queue[str] = queue.Queue()
        self._running: dict[str, _Running] = {}
        self._threads: list[threading.Thread] = []
        self._closing = threading.Event()
        self._last_save = 0.0
        self._mp = mp.get_context("spawn")

    # -- life cycle ----------------------------------------------------------------------
    def start(self) -> None:
        """Load the saved jobs, apply the restart policy, start the workers."""
        cfg = self.config
        cfg.results_dir.mkdir(parents=True, exist_ok=True)
        with self._lock:
            for job in self.store.load():
                self._jobs[job.id] = self._recovered(job)
            self._save()
            for job in sorted(self._jobs.values(), key=lambda j: j.created):
                if job.state is JobState.QUEUED:
                    self._queue.put(job.id)
        for i in range(cfg.workers):
            t = threading.Thread(target=self._work, name=f"job-worker-{i}", daemon=True)
            t.start()
            self._threads.append(t)

    def _recovered(self, job: Job) -> Job:
        if job.state is not JobState.RUNNING:
            return job
        limit = self.config.max_attempts
        if job.attempts >= limit:
            log.warning("job %s: interrupted %d times, marked failed", job.id, job.attempts)
            return job.evolve(
                state=JobState.FAILED,
                stage=JobState.FAILED.value,
                finished=now(),
                error=f"the service stopped while the job ran, in {job.attempts} of "
                f"{limit} allowed attempts; not run again (it may be what stops the service, "
                "e.g. by running out of memory)",
            )
        log.info("job %s: interrupted by a service stop, restarting from scratch", job.id)
        return job.evolve(
            state=JobState.QUEUED,
            stage="queued",
            progress=0.0,
            note=f"the service stopped during attempt {job.attempts}; restarted from scratch",
        )

    def close(self, timeout: float = 30.0) -> None:
        """Stop the workers; running jobs are stopped and queued again (not counted)."""
        self._closing.set()
        with self._lock:
            for run in self._running.values():
                run.shutdown = True
                run.stop.set()
        deadline = time.monotonic() + timeout
        for t in self._threads:
            t.join(max(0.1, deadline - time.monotonic()))
        self._threads.clear()
        with self._lock:
            self._save()

    # -- queries -------------------------------------------------------------------------
    def list(self) -> list[Job]:
        """Every job, newest first."""
        with self._lock:
            return sorted(self._jobs.values(), key=lambda j: j.created, reverse=True)

    def get(self, job_id: str) -> Job:
        with self._lock:
            job = self._jobs.get(job_id)
        if job is None:
            raise JobNotFoundError(f"no job {job_id!r}")
        return job

    def folder(self, job_id: str) -> Path:
        return self.config.results_dir / job_id

    def result_file(self, job_id: str, name: str) -> Path:
        """A file of a finished job (one of ``RESULT_FILES``). Raises JobNotFoundError,
        JobConflictError (not done)."""
        job = self.get(job_id)
        if name not in RESULT_FILES:
            raise JobNotFoundError(f"a job has no file {name!r}; it has {list(RESULT_FILES)}")
        if job.state is not JobState.DONE:
            raise JobConflictError(f"job {job_id} is {job.state.value}, not done")
        path = self.folder(job_id) / name
        if not path.is_file():
            raise JobNotFoundError(f"the file {name} of job {job_id} is gone")
        return path

    # -- commands ------------------------------------------------------------------------
    @staticmethod
    def new_id() -> str:
        return secrets.token_hex(6)

    def submit(self, request: JobRequest) -> Job:
        """A job on a clip of the recordings folder. Raises JobsUnavailableError (no
        recordings folder), JobPathError, JobInputMissingError."""
        root = self.config.recordings_dir
        if root is None:
            raise JobsUnavailableError(
                "no recordings folder is configured (STILLPOINT_RECORDINGS_DIR): upload the "
                "clip instead (POST /jobs/upload)"
            )
        confine(root, request.input)
        job = Job(
            id=self.new_id(), source="recording", input=request.input, options=request.options
        )
        return self._add(job)

    def upload_path(self, job_id: str, filename: str) -> Path:
        """Where the upload of job ``job_id`` is stored (inside the job's folder)."""
        return self.folder(job_id) / f"{UPLOAD_STEM}{upload_suffix(filename)}"

    def submit_upload(self, job_id: str, filename: str, options: JobOptions) -> Job:
        """A job on a file already stored at :meth:`upload_path`."""
        job = Job(id=job_id, source="upload", input=safe_upload_name(filename), options=options)
        return self._add(job)

    def discard_upload(self, job_id: str) -> None:
        """Remove the folder of an upload that did not become a job."""
        shutil.rmtree(self.folder(job_id), ignore_errors=True)

    def cancel(self, job_id: str) -> Job:
        """Cancel a queued or running job. Raises JobNotFoundError, JobConflictError."""
        with self._lock:
            job = self.get(job_id)
            if job.state.finished:
                raise JobConflictError(f"job {job_id} is already {job.state.value}")
            if job.state is JobState.QUEUED:
                job = self._set(job, state=JobState.CANCELLED, stage="cancelled", finished=now())
                return job
            run = self._running.get(job_id)
            if run is not None:
                run.stop.set()
            return job

    def delete(self, job_id: str) -> bool:
        """Remove a job with its files (a queued one is never run, a running one is
        stopped first); afterwards it is neither listed nor readable. True: the job was
        running, its folder goes once its child has stopped. Raises JobNotFoundError."""
        with self._lock:
            self.get(job_id)
            del self._jobs[job_id]
            self._save()
            run = self._running.get(job_id)
            if run is not None:
                run.deleted = True
                run.stop.set()
                return True
        self._remove_folder(job_id)
        return False

    def _remove_folder(self, job_id: str) -> None:
        shutil.rmtree(self.folder(job_id), ignore_errors=True)

    # -- internals -----------------------------------------------------------------------
    def _add(self, job: Job) -> Job:
        with self._lock:
            self._jobs[job.id] = job
            self._save()
        self._queue.put(job.id)
        return job

    def _set(self, job: Job, force_save: bool = True, **changes: object) -> Job:
        with self._lock:
            new = job.evolve(**changes)
            self._jobs[job.id] = new
            if force_save or time.monotonic() - self._last_save >= self.config.save_interval:
                self._save()
            return new

    def _save(self) -> None:
        self._last_save = time.monotonic()
        self.store.save(list(self._jobs.values()))

    def _input_path(self, job: Job) -> Path:
        if job.source == "upload":
            matches = sorted(self.folder(job.id).glob(f"{UPLOAD_STEM}.*"))
            if not matches:
                raise JobFailed("the uploaded file is gone from the job's folder")
            return matches[0]
        root = self.config.recordings_dir
        if root is None:
            raise JobFailed("no recordings folder is configured any more")
        try:
            return confine(root, job.input)  # again: the folder may have changed
        except Exception as exc:
            raise JobFailed(str(exc)) from exc

    def _work(self) -> None:
        if self.config.isolation == "thread":
            lower_priority(threading.get_native_id())
        while not self._closing.is_set():
            try:
                job_id = self._queue.get(timeout=0.2)
            except queue.Empty:
                continue
            with self._lock:
                job = self._jobs.get(job_id)
                if job is None or job.state is not JobState.QUEUED or self._closing.is_set():
                    continue
                job = self._set(
                    job,
                    state=JobState.RUNNING,
                    stage="analyse",
                    progress=0.0,
                    started=now(),
                    attempts=job.attempts + 1,
                    error=None,
                )
                run = _Running(self._mp.Event())
                self._running[job_id] = run
            try:
                self._run(job, run)
            finally:
                with self._lock:
                    self._running.pop(job_id, None)

    def _progress(self, job_id: str, stage: str, fraction: float) -> None:
        lo, hi = STAGE_SPAN.get(stage, (0.0, 1.0))
        with self._lock:
            job = self._jobs.get(job_id)
            if job is not None and job.state is JobState.RUNNING:
                self._set(
                    job,
                    force_save=False,
                    stage=stage,
                    progress=min(1.0, max(job.progress, lo + (hi - lo) * fraction)),
                )

    def _run(self, job: Job, run: _Running) -> None:
        outcome: tuple[str, object]
        try:
            input_path = self._input_path(job)
            if self.config.isolation == "thread":
                res = run_job(
                    job,
                    input_path,
                    self.folder(job.id),
                    lambda s, f: self._progress(job.id, s, f),
                    run.stop.is_set,
                )
                outcome = ("done", res)
            else:
                outcome = self._run_child(job, input_path, run)
        except Cancelled:
            outcome = ("cancelled", None)
        except JobFailed as exc:
            outcome = ("failed", str(exc))
        except Exception as exc:  # a bug: the job fails, the worker lives on
            log.exception("job %s crashed its worker", job.id)
            outcome = ("failed", f"internal error: {type(exc).__name__}: {exc}")
        self._finish(job.id, outcome, run)

    def _run_child(self, job: Job, input_path: Path, run: _Running) -> tuple[str, object]:
        parent, child = self._mp.Pipe(duplex=False)
        proc = self._mp.Process(
            target=child_main,
            args=(
                job.model_dump_json(),
                str(input_path),
                str(self.folder(job.id)),
                child,
                run.stop,
            ),
            name=f"stillpoint-job-{job.id}",
            daemon=True,
        )
        proc.start()
        child.close()
        outcome: tuple[str, object] | None = None
        stop_since: float | None = None
        try:
            while outcome is None:
                if parent.poll(0.2):
                    try:
                        msg = parent.recv()
                    except EOFError:
                        break
                    if msg[0] == "progress":
                        self._progress(job.id, msg[1], float(msg[2]))
                    elif msg[0] == "done":
                        outcome = ("done", JobResult.model_validate_json(msg[1]))
                    elif msg[0] == "failed":
                        outcome = ("failed", msg[1])
                    else:
                        outcome = ("cancelled", None)
                elif not proc.is_alive():
                    break
                if run.stop.is_set():
                    stop_since = stop_since or time.monotonic()
                    if time.monotonic() - stop_since > self.config.stop_grace:
                        proc.terminate()
                        outcome = outcome or ("cancelled", None)
        finally:
            proc.join(5.0)
            if proc.is_alive():
                proc.kill()
                proc.join(5.0)
            parent.close()
        if outcome is None:
            if run.stop.is_set():
                return ("cancelled", None)
            return (
                "failed",
                f"the job's process ended without a result (exit code {proc.exitcode})",
            )
        return outcome

    def _finish(self, job_id: str, outcome: tuple[str, object], run: _Running) -> None:
        kind, value = outcome
        with self._lock:
            # no longer running, in the same step as its end state: a delete from now on
            # finds it finished and removes its folder itself (before, one that came between
            # the end state and the worker's cleanup left the folder behind)
            self._running.pop(job_id, None)
            job = self._jobs.get(job_id)
            if job is None:  # deleted while it ran: its child has stopped now
                self._remove_folder(job_id)
                log.info("job %s: deleted", job_id)
                return
            if kind == "cancelled" and run.shutdown:
                # a graceful service stop: queued again, this start not counted
                job = self._set(
                    job,
                    state=JobState.QUEUED,
                    stage="queued",
                    progress=0.0,
                    attempts=max(0, job.attempts - 1),
                    note="interrupted by a service shutdown; restarts from scratch",
                )
            elif kind == "done" and isinstance(value, JobResult):
                job = self._set(
                    job, state=JobState.DONE, stage="done", progress=1.0, finished=now(),
                    result=value, frames=value.frames,
                )  # fmt: skip
            elif kind == "cancelled":
                job = self._set(job, state=JobState.CANCELLED, stage="cancelled", finished=now())
            else:
                job = self._set(
                    job, state=JobState.FAILED, stage="failed", finished=now(), error=str(value)
                )
        log.info("job %s: %s", job_id, job.state.value)
