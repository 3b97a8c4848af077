"""Batch jobs in a real ``stillpoint serve``: a job running when the service is killed
(SIGKILL, no chance to clean up) is found on the next start, run again from scratch and
completes; the killed service's job process does not outlive it."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import httpx
import pytest

from tests.fixtures import CLIP, Proc, free_port, processes, wait_until, write_shaky_clip

pytestmark = pytest.mark.e2e

KEY = "jobs-test-key-0123456789"
WAIT = 240.0


def test_a_job_survives_a_killed_service(tmp_path: Path) -> None:
    write_shaky_clip(tmp_path / "rec" / CLIP, n=60)
    port = free_port()
    env = {
        "STILLPOINT_API_KEY": KEY,
        "STILLPOINT_API_PORT": str(port),
        "STILLPOINT_ZENOH_LISTEN": f"tcp/127.0.0.1:{free_port()}",
        "STILLPOINT_STATE_FILE": str(tmp_path / "state.json"),
        "STILLPOINT_RECORDINGS_DIR": str(tmp_path / "rec"),
        "STILLPOINT_RESULTS_DIR": str(tmp_path / "results"),
        "STILLPOINT_WORKERS": "0",  # no feeds here: no feed worker processes to start
    }
    url = f"http://127.0.0.1:{port}"
    with processes() as procs, httpx.Client(base_url=url, headers={"X-API-Key": KEY}) as c:

        def healthy() -> bool:
            try:
                return c.get("/health").status_code in (200, 503)
            except httpx.HTTPError:
                return False

        first = Proc("serve", ["-m", "service.cli", "serve"], env)
        procs.append(first)
        assert wait_until(healthy, 60.0), first.output
        r = c.post("/jobs", json={"input": CLIP, "options": {"complete": True}})
        assert r.status_code == 201, r.text
        job_id = r.json()["id"]
        assert wait_until(lambda: c.get(f"/jobs/{job_id}").json()["progress"] > 0, WAIT)
        children = _children(first.popen.pid)
        first.signal(signal.SIGKILL)
        first.wait(20.0)
        # the orphaned job process notices and stops
        assert wait_until(lambda: not any(_alive(pid) for pid in children), 60.0)

        second = Proc("serve2", ["-m", "service.cli", "serve"], env)
        procs.append(second)
        assert wait_until(healthy, 60.0), second.output
        job = c.get(f"/jobs/{job_id}").json()
        assert job["state"] in ("queued", "running") and "restarted from scratch" in job["note"]
        assert wait_until(lambda: c.get(f"/jobs/{job_id}").json()["state"] == "done", WAIT)
        done = c.get(f"/jobs/{job_id}").json()
        assert done["attempts"] == 2 and done["frames"] == 60
        assert c.get(f"/jobs/{job_id}/result/video.mp4").content[4:8] == b"ftyp"
        second.signal(signal.SIGINT)
        assert second.wait(30.0) == 0, second.output


def _children(pid: int) -> list[int]:
    """Process ids whose parent is ``pid`` (Linux /proc)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().rsplit(")", 1)[1].split()[0] != "Z"
