"""Fixtures of the dashboard's browser tests: the real service, a synthetic camera, Chromium.

- ``service``: ``stillpoint serve`` as a real process (REST on a free loopback port, zenoh
  peer listening on ``tcp/127.0.0.1:<free port>``, multicast scouting off, state file in a
  temporary directory) with one feed, ``cam1``, and a recordings folder holding the
  small synthetic clip ``tests.fixtures.CLIP`` for the batch jobs.
- ``camera``: the project's publisher (``python -m clients.publisher synthetic:calm``), a
  process streaming a synthetic hovering-drone clip (1280x720 JPEG, looping; a module's
  ``CAMERA_SIZE`` overrides the size) on zenoh to ``stillpoint/cam1/raw`` at 15 frames/s,
  connected to the service's endpoint.
- ``browser``: Debian's Chromium driven by Playwright (headless; browsers cannot be downloaded
  here, so its executable path is given). Tests skip cleanly, with the reason, when Chromium
  or the ``playwright`` package (``pip install -e '.[browser]'``) is missing.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.fixtures import CLIP, free_port, wait_until, write_shaky_clip
from tests.fixtures import ROOT as REPO_ROOT

ARTIFACTS = REPO_ROOT / "artifacts"
FEED_ID = "cam1"
FRAME_SIZE = (1280, 720)  # the dashboard's target: >= 10 fps at 720p in the browser
CAMERA_FPS = 15.0
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def find_chromium() -> str | None:
    """Chromium's executable: env STILLPOINT_CHROMIUM, else /usr/bin/chromium, else PATH."""
    candidates = [os.environ.get("STILLPOINT_CHROMIUM"), "/usr/bin/chromium"]
    for path in candidates:
        if path and Path(path).is_file() and os.access(path, os.X_OK):
            return path
    return shutil.which("chromium") or shutil.which("chromium-browser")


@dataclass
class Service:
    """A running ``stillpoint serve`` process and how to reach it."""

    url: str
    zenoh_port: int
    api_key: str
    process: subprocess.Popen[bytes]
    log_path: Path

    def client(self, *, auth: bool = False) -> httpx.Client:
        headers = {"X-API-Key": self.api_key} if auth else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=10.0)

    def stats(self, feed_id: str = FEED_ID) -> dict[str, Any]:
        with self.client() as c:
            r = c.get(f"/feeds/{feed_id}/stats")
            r.raise_for_status()
            data: dict[str, Any] = r.json()
            return data

    def log_tail(self, n: int = 40) -> str:
        lines = self.log_path.read_text(errors="replace").splitlines()
        return "\n".join(lines[-n:])


def _serve_command() -> list[str]:
    script = Path(sys.executable).with_name("stillpoint")
    if script.is_file():
        return [str(script), "serve"]
    return [sys.executable, "-m", "service.cli", "serve"]


def _healthy(url: str) -> bool:
    try:
        return httpx.get(f"{url}/health", timeout=1.0).status_code == 200
    except httpx.HTTPError:
        return False


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    tmp = tmp_path_factory.mktemp("dashboard-service")
    write_shaky_clip(tmp / "recordings" / CLIP)
    api_port, zenoh_port = free_port(), free_port()
    api_key = secrets.token_urlsafe(24)
    env = {
        **os.environ,
        "STILLPOINT_API_KEY": api_key,
        "STILLPOINT_DEV_MODE": "0",
        "STILLPOINT_ZENOH_MULTICAST_SCOUTING": "false",
        "STILLPOINT_LOG_LEVEL": "WARNING",
        "STILLPOINT_RECORDINGS_DIR": str(tmp / "recordings"),
        "STILLPOINT_RESULTS_DIR": str(tmp / "results"),
    }
    env.pop("STILLPOINT_FEEDS_FILE", None)
    cmd = [
        *_serve_command(),
        "--host=127.0.0.1",
        f"--port={api_port}",
        f"--listen=tcp/127.0.0.1:{zenoh_port}",
        f"--state-file={tmp / 'state.json'}",
    ]
    log_path = tmp / "serve.log"
    with log_path.open("wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=tmp)
    url = f"http://127.0.0.1:{api_port}"
    svc = Service(url, zenoh_port, api_key, proc, log_path)
    try:
        if not wait_until(lambda: proc.poll() is not None or _healthy(url), 40.0):
            pytest.fail(f"stillpoint serve did not become healthy:\n{svc.log_tail()}")
        if proc.poll() is not None:
            pytest.fail(f"stillpoint serve exited with {proc.returncode}:\n{svc.log_tail()}")
        with svc.client(auth=True) as c:
            r = c.post("/feeds", json={"id": FEED_ID, "engine": {"method": "combi-per"}})
            assert r.status_code == 201, r.text
        yield svc
    finally:
        _stop(proc, 20.0)


@dataclass
class Camera:
    """The synthetic camera: a ``python -m clients.publisher`` process."""

    process: subprocess.Popen[bytes]
    log_path: Path


def _stop(proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    """SIGINT, then SIGKILL if the process has not exited after ``timeout_s``."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5.0)


@pytest.fixture(scope="module")
def camera(
    service: Service, tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest
) -> Iterator[Camera]:
    width, height = getattr(request.module, "CAMERA_SIZE", FRAME_SIZE)  # a module may say
    cmd = [
        sys.executable,
        "-m",
        "clients.publisher",
        "synthetic:calm",
        f"--key=stillpoint/{FEED_ID}/raw",
        f"--fps={CAMERA_FPS}",
        "--loop",
        f"--size={width}x{height}",
        "--clip-frames=300",
        "--seed=5",
        f"--connect=tcp/127.0.0.1:{service.zenoh_port}",
    ]
    log_path = tmp_path_factory.mktemp("dashboard-camera") / "publisher.log"
    with log_path.open("wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO_ROOT)
    cam = Camera(proc, log_path)
    try:
        if not wait_until(
            lambda: proc.poll() is not None or service.stats()["frames_processed"] > 5, 60.0
        ):
            pytest.fail(
                "the service processed no frames of the synthetic camera:\n"
                f"{log_path.read_text(errors='replace')}\n{service.log_tail()}"
            )
        if proc.poll() is not None:
            pytest.fail(f"the publisher exited ({proc.returncode}):\n{log_path.read_text()}")
        yield cam
    finally:
        _stop(proc, 10.0)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    sync_api = pytest.importorskip(
        "playwright.sync_api",
        reason="playwright is not installed (pip install -e '.[browser]')",
    )
    chromium = find_chromium()
    if chromium is None:
        pytest.skip("Chromium not found (apt-get install chromium, or set STILLPOINT_CHROMIUM)")
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()


@pytest.fixture
def page(browser: Any, service: Service, camera: Camera) -> Iterator[Any]:
    """A fresh browser context (empty sessionStorage) on the dashboard; fails the test on any
    uncaught JavaScript error or Content-Security-Policy violation."""
    context = browser.new_context(viewport={"width": 1440, "height": 1100})
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    # a resource the page's Content-Security-Policy blocks is a bug of the page too
    page.on(
        "console",
        lambda msg: errors.append(msg.text) if "Content Security Policy" in msg.text else None,
    )
    page.goto(service.url + "/")
    page.wait_for_selector("body[data-ready=true]", timeout=20_000)
    try:
        yield page
    finally:
        context.close()
    assert not errors, f"JavaScript errors on the page: {errors}"
