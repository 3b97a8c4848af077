"""``stillpoint demo`` as a process: what it prints, that its API, snapshot and zenoh
endpoint work, that the printed dev key authorises changes, and a clean Ctrl-C."""

from __future__ import annotations

import os
import re
import signal
import threading
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from clients.sdk import ApiError, StillpointClient
from service.feeds.models import FeedPatch
from service.transport import FrameMeta, Message, Transport
from service.transport.config import loopback_options
from tests.fixtures import Proc, free_port, processes, wait_until

pytestmark = pytest.mark.e2e
SMALL = ("--width=320", "--height=180")


def _demo(name: str, api_port: int, zenoh_port: int, *extra: str) -> Proc:
    argv = ["-m", "service.cli", "demo", f"--port={api_port}", f"--zenoh-port={zenoh_port}"]
    return Proc(name, [*argv, *extra])


def test_demo_prints_serves_and_stops_on_ctrl_c() -> None:
    api_port, zenoh_port = free_port(), free_port()
    url = f"http://127.0.0.1:{api_port}"
    with processes() as procs:
        demo = _demo("demo", api_port, zenoh_port, *SMALL, "--stats-every=0.5")
        procs.append(demo)
        demo.wait_for("Ctrl-C to stop.", timeout_s=60.0)
        out = demo.output
        for needle in (
            f"API        {url}",
            f"{url}/docs",
            f"dashboard  {url}/",
            f"{url}/feeds/demo/snapshot.jpg",
            f"on tcp/127.0.0.1:{zenoh_port} (multicast scouting off; connect there)",
            f"feeds in   {os.cpu_count() or 1} worker process(es)",  # the default: one per core
            "raw        stillpoint/demo/raw",
            "stabilized stillpoint/demo/stabilized",
            "meta       stillpoint/demo/meta",
            "synthetic hovering drone, 320x180 @ 25 fps",
        ):
            assert needle in out, f"{needle!r} missing from:\n{out}"
        match = re.search(r"API key\s+(\S+)", out)
        assert match, out
        key = match.group(1)

        # live stats lines, then a processed snapshot
        line = demo.wait_for("] demo ", timeout_s=30.0)
        assert "fps" in line and "latency p50" in line and "dropped" in line
        with StillpointClient(url, key) as api:
            assert api.health().status == "ok"
            assert wait_until(lambda: api.stats("demo").frames_processed >= 5)
            # once a worker owns the feed, the lines name it as the stats do
            owner = api.stats("demo").worker
            assert owner, "the default runs the feed in a worker process"
            assert "] demo " in demo.wait_for(f"  worker {owner}", timeout_s=30.0)
            jpeg = api.snapshot("demo")
            image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
            assert image is not None and image.shape == (180, 320, 3)
            # the printed key authorises changes; no key does not
            assert api.update_feed("demo", FeedPatch(engine={"border": "replicate"})).engine
            with StillpointClient(url) as anonymous, pytest.raises(ApiError) as err:
                anonymous.reset_reference("demo")
            assert err.value.status == 401

        # any zenoh application can join on the printed endpoint
        metas: list[FrameMeta] = []
        lock = threading.Lock()

        def on_meta(msg: Message) -> None:
            with lock:
                metas.append(FrameMeta.from_json_bytes(msg.payload))

        with Transport(loopback_options(zenoh_port, listen=False)) as viewer:
            viewer.subscribe("stillpoint/demo/meta", on_meta)
            assert wait_until(lambda: len(metas) >= 5, timeout_s=30.0)
        assert all(m.feed == "demo" and (m.width, m.height) == (320, 180) for m in metas)

        # Ctrl-C while a viewer holds an MJPEG stream open: still a clean, quick stop
        streamed = threading.Event()

        def watch() -> None:
            with httpx.stream("GET", f"{url}/feeds/demo/stream.mjpg", timeout=30.0) as r:
                for _ in r.iter_bytes():
                    streamed.set()

        viewer_thread = threading.Thread(target=watch, daemon=True)
        viewer_thread.start()
        assert streamed.wait(30.0)
        demo.signal(signal.SIGINT)
        assert demo.wait(30.0) == 0, demo.output
        viewer_thread.join(10.0)
        assert "stillpoint demo stopped" in demo.output
        assert "Traceback" not in demo.output and "CancelledError" not in demo.output


def test_demo_reports_a_busy_port() -> None:
    with processes() as procs:
        api_port, zenoh_port = free_port(), free_port()
        first = _demo("demo1", api_port, zenoh_port, *SMALL)
        procs.append(first)
        first.wait_for("Ctrl-C to stop.", timeout_s=60.0)
        second = _demo("demo2", free_port(), zenoh_port, *SMALL)
        procs.append(second)
        assert second.wait(60.0) == 1
        assert "stillpoint demo:" in second.output and "Traceback" not in second.output


def test_demo_missing_input_file() -> None:
    with processes() as procs:
        demo = _demo("demo", free_port(), free_port(), "--input=/nonexistent/clip.mp4")
        procs.append(demo)
        assert demo.wait(60.0) == 1
        assert "no such file" in demo.output and "Traceback" not in demo.output
        # reported before the service or any worker started
        assert "worker" not in demo.output and "feed demo" not in demo.output, demo.output


@pytest.mark.media
def test_demo_streams_a_video_file(media_dir: Path) -> None:
    clip = media_dir / "handheld_phone_realshort_320x240.mp4"
    if not clip.is_file():
        pytest.skip(f"{clip} not found")
    api_port = free_port()
    with processes() as procs:
        demo = _demo("demo", api_port, free_port(), f"--input={clip}", "--loop")
        procs.append(demo)
        assert f"video file {clip} (looping)" in demo.wait_for("source", timeout_s=60.0)
        with StillpointClient(f"http://127.0.0.1:{api_port}") as api:
            assert wait_until(lambda: api.stats("demo").frames_processed >= 5)
            stats = api.stats("demo")
        assert (stats.width, stats.height) == (320, 240)
        assert stats.frames_rejected == 0
        demo.signal(signal.SIGINT)
        assert demo.wait(30.0) == 0, demo.output
