"""The dashboard's batch jobs in real headless Chromium, against a real ``stillpoint serve``:
a job started from the form on a clip of the recordings folder shows its progress in the
list, and once done its result plays beside its input (H.264 MP4 served by the API, in
``<video>`` elements). The live feed keeps running meanwhile; its latency with and
without the job is printed (no timed assertion). Screenshot: ``artifacts/jobs.png``."""

from __future__ import annotations

from typing import Any

import pytest

from tests.browser.conftest import ARTIFACTS, Camera, Service
from tests.fixtures import CLIP, wait_until

pytestmark = pytest.mark.browser

JOB_WAIT_MS = 300_000  # bound on one job of the small clip on a loaded machine
# the live feed beside the job: smaller than the dashboard's 720p target, so that the job
# (at the lowest CPU priority by design) is not starved for a minute on a loaded machine
CAMERA_SIZE = (640, 360)


def test_start_a_job_watch_its_progress_and_play_the_result(
    page: Any, service: Service, camera: Camera
) -> None:
    page.wait_for_function(
        f"() => [...document.querySelectorAll('#job-clip option')].some(o => o.value === '{CLIP}')",
        timeout=10_000,
    )
    before = service.stats()
    page.fill("#api-key", service.api_key)
    page.click("#key-save")
    page.select_option("#job-clip", CLIP)
    page.check("#job-complete")
    page.click("#job-submit")
    item = page.locator("#job-list .job-item").first
    item.wait_for(timeout=10_000)
    assert CLIP in item.text_content()
    # progress is shown while it runs, then the job is done
    page.wait_for_function(
        """() => { const b = document.querySelector('#job-list .job-item progress');
                   return b && Number(b.dataset.progress) > 0; }""",
        timeout=JOB_WAIT_MS,
    )
    page.wait_for_selector("#job-list .job-item[data-state=done]", timeout=JOB_WAIT_MS)
    during = service.stats()
    with service.client() as c:
        (job,) = c.get("/jobs").json()
    assert job["state"] == "done" and job["options"]["complete"] is True
    page.click("#job-list .job-item[data-state=done]")
    page.wait_for_selector("#job-player:not([hidden])", timeout=10_000)
    page.wait_for_function(
        """() => ['jp-input-video', 'jp-result-video'].every(id => {
                 const v = document.getElementById(id);
                 return v.readyState >= 2 && v.videoWidth > 0; })""",
        timeout=30_000,
    )
    sizes = page.evaluate(
        "() => ['jp-input-video', 'jp-result-video'].map(id => "
        "[document.getElementById(id).videoWidth, document.getElementById(id).videoHeight])"
    )
    assert sizes[0] == sizes[1] == [256, 144]
    page.click("#jp-play")
    page.wait_for_function(
        "() => document.getElementById('jp-result-video').currentTime > 0.2"
        " && document.getElementById('jp-input-video').currentTime > 0.2",
        timeout=30_000,
    )
    assert "Stability Rate" in page.text_content("#jp-summary")
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "jobs.png"), full_page=True)
    # the live feed kept running while the job ran
    assert wait_until(lambda: service.stats()["frames_processed"] > during["frames_processed"], 20)
    print(
        f"\nlive feed latency p50/p99: before the job {before['latency_ms_p50']:.1f} / "
        f"{before['latency_ms_p99']:.1f} ms, while it ran {during['latency_ms_p50']:.1f} / "
        f"{during['latency_ms_p99']:.1f} ms"
    )


def test_a_path_outside_the_recordings_folder_is_refused_by_the_service(
    service: Service,
) -> None:
    with service.client(auth=True) as c:
        for name in ("../state.json", "/etc/passwd", "../serve.log"):
            r = c.post("/jobs", json={"input": name})
            assert r.status_code == 400 and r.json()["detail"]
