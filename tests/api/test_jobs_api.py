"""``/jobs`` through the real app factory: create from the recordings folder or an upload,
progress, result files (range requests), cancel, delete; every refusal is a 4xx with the API's
``{"detail": ...}`` schema, and an upload over the limit is refused without being stored."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.api import create_app
from service.feeds.models import FeedNotFoundError, FeedPatch, FeedSpec, FeedStats, Which
from service.jobs import JobManager
from service.settings import Settings
from tests.fixtures import API_KEY, AUTH, CLIP, CORRUPT, MakeManager, wait_until

WAIT = 240.0


class NoFeeds:
    """A feed service without feeds: the jobs routes do not use it."""

    def list(self) -> list[FeedSpec]:
        return []

    def get(self, feed_id: str) -> FeedSpec:
        raise FeedNotFoundError(feed_id)

    def create(self, spec: FeedSpec) -> FeedSpec:
        return spec

    def update(self, feed_id: str, patch: FeedPatch) -> FeedSpec:
        raise FeedNotFoundError(feed_id)

    def delete(self, feed_id: str) -> None:
        raise FeedNotFoundError(feed_id)

    def reset_reference(self, feed_id: str) -> None:
        raise FeedNotFoundError(feed_id)

    def stats(self, feed_id: str) -> FeedStats:
        raise FeedNotFoundError(feed_id)

    def snapshot_jpeg(self, feed_id: str, which: Which = "stabilized") -> bytes | None:
        return None


UPLOAD_LIMIT = 4 * 1024 * 1024


@pytest.fixture
def jobs(make_manager: MakeManager) -> JobManager:
    return make_manager("thread", upload_max_bytes=UPLOAD_LIMIT)


@pytest.fixture
def client(jobs: JobManager) -> Iterator[TestClient]:
    settings = Settings(api_key=API_KEY, state_file=None, jobs_upload_max_bytes=UPLOAD_LIMIT)
    with TestClient(create_app(settings, NoFeeds(), job_manager=jobs)) as c:
        yield c


def jobs_folder(client: TestClient, job_id: str) -> Path:
    jobs = client.app.state.jobs  # type: ignore[attr-defined]
    assert isinstance(jobs, JobManager)
    return jobs.folder(job_id)


def wait_done(client: TestClient, job_id: str) -> dict[str, Any]:
    def done() -> bool:
        return client.get(f"/jobs/{job_id}").json()["state"] in ("done", "failed", "cancelled")

    assert wait_until(done, WAIT)
    body: dict[str, Any] = client.get(f"/jobs/{job_id}").json()
    return body


def test_create_poll_and_fetch_the_result(client: TestClient) -> None:
    r = client.post("/jobs", json={"input": CLIP, "options": {"complete": True}}, headers=AUTH)
    assert r.status_code == 201, r.text
    job = r.json()
    assert r.headers["location"] == f"/jobs/{job['id']}"
    assert job["state"] in ("queued", "running") and job["options"]["complete"] is True
    assert any(j["id"] == job["id"] for j in client.get("/jobs").json())
    early = client.get(f"/jobs/{job['id']}/result")
    if early.status_code != 200:  # still running: a result exists only for done jobs
        assert early.status_code == 409 and "done" in early.json()["detail"]
    done = wait_done(client, job["id"])
    assert done["state"] == "done", done["error"]
    assert done["progress"] == 1.0 and done["links"]["video"].endswith("video.mp4")
    res = client.get(f"/jobs/{job['id']}/result").json()
    assert res["frames"] > 0 and "stability_rate" in res["measures"]
    video = client.get(res["video"])
    assert video.status_code == 200 and video.headers["content-type"] == "video/mp4"
    assert video.content[4:8] == b"ftyp"
    part = client.get(res["video"], headers={"Range": "bytes=0-99"})
    assert part.status_code == 206 and len(part.content) == 100
    assert client.get(res["input"]).status_code == 200
    report = client.get(res["report"]).json()
    assert report["method"] == "emd" and len(report["frames"]) == res["frames"]
    assert client.get(f"/jobs/{job['id']}/result/jobs.json").status_code == 404


@pytest.mark.parametrize(
    "name",
    ["../outside.mp4", "/etc/passwd", "a/../../x.mp4", "clip\u0000.mp4", "..", "escape.mp4"],
)
def test_a_path_outside_the_recordings_folder_is_refused(
    client: TestClient, recordings: Path, tmp_path: Path, name: str
) -> None:
    (tmp_path / "outside.mp4").write_bytes(b"x")
    link = recordings / "escape.mp4"
    if not link.is_symlink():
        link.symlink_to(tmp_path / "outside.mp4")
    r = client.post("/jobs", json={"input": name}, headers=AUTH)
    assert r.status_code == 400, r.text
    assert isinstance(r.json()["detail"], str) and r.json()["detail"]
    assert client.get("/jobs").json() == []


def test_other_refusals(client: TestClient) -> None:
    assert client.post("/jobs", json={"input": CLIP}).status_code == 401
    r = client.post("/jobs", json={"input": "missing.mp4"}, headers=AUTH)
    assert r.status_code == 404 and "missing.mp4" in r.json()["detail"]
    r = client.post("/jobs", json={"input": CLIP, "options": {"proc_width": 5}}, headers=AUTH)
    assert r.status_code == 422 and "proc_width" in r.json()["detail"]
    r = client.post("/jobs", json={"input": CLIP, "options": {"zoom": 2}}, headers=AUTH)
    assert r.status_code == 422
    assert client.get("/jobs/0123456789ab").status_code == 404
    assert client.get("/jobs/not-an-id").status_code == 404  # no route matches
    assert client.delete("/jobs/0123456789ab", headers=AUTH).status_code == 404
    assert client.post("/jobs/0123456789ab/cancel", headers=AUTH).status_code == 404
    # the static paths are no job ids: a method they lack is a 405 with the true Allow
    r = client.delete("/jobs/recordings", headers=AUTH)
    assert r.status_code == 405 and r.headers["allow"] == "GET, OPTIONS"


def test_a_corrupt_clip_gives_a_failed_job_with_the_reason(client: TestClient) -> None:
    r = client.post("/jobs", json={"input": CORRUPT}, headers=AUTH)
    assert r.status_code == 201
    done = wait_done(client, r.json()["id"])
    assert done["state"] == "failed" and "corrupt" in done["error"]
    r = client.get(f"/jobs/{done['id']}/result")
    assert r.status_code == 409 and "corrupt" in r.json()["detail"]
    assert client.post(f"/jobs/{done['id']}/cancel", headers=AUTH).status_code == 409
    assert client.delete(f"/jobs/{done['id']}", headers=AUTH).status_code == 204
    assert client.get(f"/jobs/{done['id']}").status_code == 404
    assert not jobs_folder(client, done["id"]).exists()


def test_upload_streams_to_disk_and_runs(client: TestClient, recordings: Path) -> None:
    data = (recordings / CLIP).read_bytes()
    r = client.post(
        "/jobs/upload?filename=../../my%20clip.avi&max_frames=12",
        content=data,
        headers={**AUTH, "Content-Type": "application/octet-stream"},
    )
    assert r.status_code == 201, r.text
    job = r.json()
    assert job["source"] == "upload" and job["input"] == "my clip.avi"
    done = wait_done(client, job["id"])
    assert done["state"] == "done", done["error"]
    assert done["frames"] == 12


def test_upload_limits(client: TestClient, jobs: JobManager) -> None:
    big = b"\0" * (UPLOAD_LIMIT + 1)
    r = client.post("/jobs/upload", content=big, headers=AUTH)
    assert r.status_code == 413 and "at most" in r.json()["detail"]

    def chunks() -> Iterator[bytes]:  # no Content-Length: stopped while streaming
        for _ in range(UPLOAD_LIMIT // 65536 + 2):
            yield b"\0" * 65536

    r = client.post("/jobs/upload", content=chunks(), headers=AUTH)
    assert r.status_code == 413
    r = client.post("/jobs/upload?max_range=0", content=b"x", headers=AUTH)
    assert r.status_code == 422 and "max_range" in r.json()["detail"]
    assert client.post("/jobs/upload", content=b"x").status_code == 401
    assert client.get("/jobs").json() == []
    assert [p for p in jobs.config.results_dir.iterdir() if p.name != "jobs.json"] == []
    # other routes keep the small default limit
    r = client.post("/jobs", content=b"{" + b" " * 70_000 + b"}", headers=AUTH)
    assert r.status_code == 413


def test_recordings_lists_clips_inside_the_folder(client: TestClient) -> None:
    body = client.get("/jobs/recordings").json()
    assert body["configured"] is True
    assert CLIP in body["clips"] and CORRUPT in body["clips"]
    assert "notes.txt" not in body["clips"] and "escape.mp4" not in body["clips"]


def test_cancel_a_running_job(client: TestClient) -> None:
    r = client.post("/jobs", json={"input": CLIP, "options": {"complete": True}}, headers=AUTH)
    job_id = r.json()["id"]
    r = client.post(f"/jobs/{job_id}/cancel", headers=AUTH)
    assert r.status_code in (202, 409)  # 409 only if it already finished
    if r.status_code == 202:
        assert wait_done(client, job_id)["state"] in ("cancelled", "done")


def test_an_empty_upload_is_a_failed_job_with_the_reason(client: TestClient) -> None:
    r = client.post("/jobs/upload", content=b"", headers=AUTH)
    assert r.status_code == 201, r.text
    done = wait_done(client, r.json()["id"])
    assert done["state"] == "failed" and done["error"], done


def test_delete_removes_a_running_job_and_its_files(client: TestClient) -> None:
    r = client.post("/jobs", json={"input": CLIP, "options": {"complete": True}}, headers=AUTH)
    job_id = r.json()["id"]
    assert client.delete(f"/jobs/{job_id}", headers=AUTH).status_code == 204
    assert client.get(f"/jobs/{job_id}").status_code == 404
    assert job_id not in [j["id"] for j in client.get("/jobs").json()]
    deadline = time.monotonic() + 60.0
    while jobs_folder(client, job_id).exists() and time.monotonic() < deadline:
        time.sleep(0.1)  # the child stops at its next frame, then its folder goes
    assert not jobs_folder(client, job_id).exists()


def test_without_a_job_manager_the_routes_answer_503() -> None:
    settings = Settings(api_key=API_KEY, state_file=None)
    with TestClient(create_app(settings, NoFeeds())) as c:
        r = c.get("/jobs")
        assert r.status_code == 503 and "not enabled" in r.json()["detail"]
