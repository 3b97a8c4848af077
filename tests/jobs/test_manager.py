"""The job manager: jobs run to a playable result, fail with a clear reason, cancel, and
survive restarts of the service (graceful or not)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import pytest

from service.jobs import Job, JobConflictError, JobManager, JobOptions, JobRequest, JobState
from service.jobs.models import now
from service.jobs.store import JsonJobStore
from tests.fixtures import CLIP, CLIP_FRAMES, CORRUPT, MakeManager, wait_until

WAIT = 240.0  # bound on a job of the small clip on a loaded 2-core machine (not a timing test)


def finished(manager: JobManager, job_id: str, timeout: float = WAIT) -> Job:
    assert wait_until(lambda: manager.get(job_id).state.finished, timeout), manager.get(job_id)
    return manager.get(job_id)


def decoded_frames(path: Path) -> int:
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    return n


def test_a_job_runs_to_a_playable_result_with_progress(make_manager: MakeManager) -> None:
    manager = make_manager("thread")
    job = manager.submit(JobRequest(input=CLIP, options=JobOptions(complete=True)))
    seen: list[tuple[str, float]] = []

    def record() -> bool:
        j = manager.get(job.id)
        seen.append((j.stage, j.progress))
        return j.state.finished

    assert wait_until(record, WAIT)
    done = manager.get(job.id)
    assert done.state is JobState.DONE, done.error
    assert done.attempts == 1 and done.result is not None and done.frames == CLIP_FRAMES
    progress = [p for _, p in seen]
    assert progress == sorted(progress) and progress[-1] == 1.0
    folder = manager.folder(job.id)
    for name in ("video.mp4", "input.mp4", "report.json"):
        assert (folder / name).is_file()
    assert not list(folder.glob("*.part.*"))
    assert decoded_frames(folder / "video.mp4") == CLIP_FRAMES
    report = json.loads((folder / "report.json").read_text())
    assert report["method"] == "emd" and report["complete"] is True
    assert len(report["frames"]) == CLIP_FRAMES
    assert 0.0 < report["measures"]["stability_rate"] <= 1.0
    assert done.result.measures["liu_cropping"] is not None


def test_a_corrupt_clip_fails_with_a_clear_reason(make_manager: MakeManager) -> None:
    manager = make_manager("thread")
    job = finished(manager, manager.submit(JobRequest(input=CORRUPT)).id)
    assert job.state is JobState.FAILED
    assert job.error is not None and CORRUPT in job.error
    assert "corrupt" in job.error
    assert not list(manager.folder(job.id).glob("*"))


def test_a_job_deleted_as_it_finishes_leaves_no_folder(
    make_manager: MakeManager, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A delete that comes right after the job's end state (a client saw it failed and
    deleted it) while its worker has not cleaned up yet: the folder goes too. The delete is
    made from the end state's log line, so the order is certain. Before, that delete took
    the job for a running one and left its folder for a cleanup that had already passed."""
    from service.jobs import manager as jobs_manager

    manager = make_manager("thread")
    seen: list[tuple[bool, bool]] = []  # (folder there before, delete said "running")
    real = jobs_manager.log.info

    def info(msg: str, *args: object) -> None:
        real(msg, *args)
        if msg == "job %s: %s" and args[1] == "failed" and not seen:
            job_id = str(args[0])
            seen.append((manager.folder(job_id).exists(), manager.delete(job_id)))

    monkeypatch.setattr(jobs_manager.log, "info", info)
    job = manager.submit(JobRequest(input=CORRUPT))
    assert wait_until(lambda: bool(seen), WAIT)
    assert seen == [(True, False)]
    assert not manager.folder(job.id).exists()


def test_a_clip_removed_before_its_job_starts_fails(
    make_manager: MakeManager, recordings: Path
) -> None:
    extra = recordings / "gone.avi"
    extra.write_bytes((recordings / CLIP).read_bytes())
    manager = make_manager("thread", start=False)
    job = manager.submit(JobRequest(input="gone.avi"))
    extra.unlink()
    manager.start()
    failed = finished(manager, job.id)
    assert failed.state is JobState.FAILED and "no clip 'gone.avi'" in (failed.error or "")


def test_cancel_a_queued_and_a_running_job(make_manager: MakeManager) -> None:
    manager = make_manager("thread")
    slow = manager.submit(JobRequest(input=CLIP, options=JobOptions(complete=True)))
    queued = manager.submit(JobRequest(input=CLIP))
    assert wait_until(lambda: manager.get(slow.id).state is JobState.RUNNING, WAIT)
    assert manager.cancel(queued.id).state is JobState.CANCELLED
    manager.cancel(slow.id)
    assert finished(manager, slow.id).state is JobState.CANCELLED
    assert not list(manager.folder(slow.id).glob("*.mp4"))
    with pytest.raises(JobConflictError):
        manager.cancel(slow.id)
    time.sleep(0.5)  # the pool never picks up the cancelled queued job
    assert manager.get(queued.id).state is JobState.CANCELLED


def test_jobs_survive_a_graceful_restart(make_manager: MakeManager) -> None:
    first = make_manager("thread")
    running = first.submit(JobRequest(input=CLIP, options=JobOptions(complete=True)))
    queued = first.submit(JobRequest(input=CLIP))
    assert wait_until(lambda: first.get(running.id).state is JobState.RUNNING, WAIT)
    first.close()
    stored = {j.id: j for j in JsonJobStore(first.config.results_dir / "jobs.json").load()}
    assert stored[running.id].state is JobState.QUEUED
    assert stored[running.id].attempts == 0  # a graceful stop does not count
    assert "shutdown" in (stored[running.id].note or "")
    second = make_manager("thread")
    for job_id in (running.id, queued.id):
        assert finished(second, job_id).state is JobState.DONE


def test_after_a_crash_running_jobs_restart_or_fail_with_the_reason(
    make_manager: MakeManager, tmp_path: Path
) -> None:
    store = JsonJobStore(tmp_path / "results" / "jobs.json")
    t = now()
    base = {"source": "recording", "input": CLIP, "options": JobOptions(), "created": t}
    store.save(
        [
            Job(id="a" * 12, state=JobState.RUNNING, attempts=1, started=t, **base),
            Job(id="b" * 12, state=JobState.RUNNING, attempts=2, started=t, **base),
            Job(id="c" * 12, state=JobState.QUEUED, **base),
            Job(id="d" * 12, state=JobState.DONE, stage="done", progress=1.0, **base),
        ]
    )
    manager = make_manager("thread", max_attempts=2)
    gave_up = manager.get("b" * 12)
    assert gave_up.state is JobState.FAILED and "2 of 2 allowed attempts" in (gave_up.error or "")
    assert manager.get("d" * 12).state is JobState.DONE
    restarted = finished(manager, "a" * 12)
    assert restarted.state is JobState.DONE and restarted.attempts == 2
    assert "restarted from scratch" in (restarted.note or "")
    assert finished(manager, "c" * 12).state is JobState.DONE


def test_a_job_in_a_low_priority_child_process(make_manager: MakeManager) -> None:
    manager = make_manager("process")
    job = finished(manager, manager.submit(JobRequest(input=CLIP)).id)
    assert job.state is JobState.DONE, job.error
    assert job.result is not None and job.result.frames == CLIP_FRAMES
    assert decoded_frames(manager.folder(job.id) / "video.mp4") == CLIP_FRAMES
    bad = finished(manager, manager.submit(JobRequest(input=CORRUPT)).id)
    assert bad.state is JobState.FAILED and "corrupt" in (bad.error or "")
