"""Faults with real processes on loopback.

* The router of the compose topology (deploy/zenoh-router.json5, with credentials) is
  killed (SIGKILL) and restarted twice while a publisher streams through it: the
  service reports the outage in /health (503, no router), frames flow again within 5 s
  of the router's return, and the feeds and their settings are unchanged.
* The publisher goes away for 2 s, and 20 % of its frames are lost at random: the feed
  reports ``stalled`` meanwhile and re-locks within 5 frames once frames return.
"""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from clients.sdk import ApiError, StillpointClient
from service.feeds.models import FeedPatch, FeedSpec
from service.runtime.keygen import write_secrets
from service.sim.synthetic import SceneConfig, SyntheticClip
from service.transport import Channel, FrameMeta, Message, Transport, ZenohOptions, encode_frame
from tests.fixtures import Proc, free_port, processes, wait_until

pytestmark = pytest.mark.e2e

API_KEY = "e2e-faults-key-Xk3_9aPq-ZrT7mWbv2"
RETURN_BOUND_S = 5.0


class Metas:
    def __init__(self) -> None:
        self.items: list[tuple[float, FrameMeta]] = []
        self._lock = threading.Lock()

    def add(self, msg: Message) -> None:
        meta = FrameMeta.from_json_bytes(msg.payload)
        with self._lock:
            self.items.append((time.monotonic(), meta))

    def count(self) -> int:
        with self._lock:
            return len(self.items)

    def after(self, t: float) -> list[FrameMeta]:
        with self._lock:
            return [m for when, m in self.items if when > t]


def _router(port: int, secrets: Path) -> Proc:
    return Proc(
        "router",
        ["-m", "service.runtime.router", "--config", "deploy/zenoh-router.json5",
         "--listen", f"tcp/127.0.0.1:{port}",
         "--auth-dictionary", str(secrets / "zenoh_users")],
    )  # fmt: skip


def test_router_killed_and_restarted_twice(tmp_path: Path) -> None:
    secrets = tmp_path / "secrets"
    write_secrets(secrets)
    router_port, api_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{router_port}"
    env = {
        "STILLPOINT_ZENOH_MODE": "client",
        "STILLPOINT_ZENOH_CONNECT": endpoint,
        "STILLPOINT_ZENOH_LISTEN": "",
        "STILLPOINT_ZENOH_CONNECT_TIMEOUT_MS": "-1",
        "STILLPOINT_ZENOH_USER": "stillpoint",
        "STILLPOINT_ZENOH_PASSWORD_FILE": str(secrets / "zenoh_stillpoint_password"),
        "STILLPOINT_API_PORT": str(api_port),
        "STILLPOINT_API_KEY": API_KEY,
        "STILLPOINT_STATE_FILE": str(tmp_path / "state.json"),
        "STILLPOINT_API_READ_CACHE_MS": "0",
        "STILLPOINT_LOG_LEVEL": "WARNING",
    }
    metas = Metas()
    timings: list[float] = []
    with processes() as procs:
        router = _router(router_port, secrets)
        procs.append(router)
        router.wait_for("router ready")
        procs.append(Proc("service", ["-m", "service.cli", "serve"], env))
        with StillpointClient(f"http://127.0.0.1:{api_port}", API_KEY) as api:
            api.wait_healthy(timeout_s=60.0)
            api.create_feed(FeedSpec(id="cam"))
            api.update_feed("cam", FeedPatch(engine={"method": "stabkal-per"}))
            before = [f.model_dump() for f in api.list_feeds()]
            procs.append(
                Proc(
                    "publisher",
                    ["-m", "clients.publisher", "synthetic:calm", "--size=320x180", "--fps=15",
                     "--loop", "--clip-frames=60", "--key=stillpoint/cam/raw", "--mode=client",
                     f"--connect={endpoint}", "--zenoh-user=camera",
                     f"--zenoh-password-file={secrets / 'zenoh_camera_password'}"],
                )
            )  # fmt: skip
            viewer = ZenohOptions(
                mode="client",
                connect=(endpoint,),
                connect_timeout_ms=-1,
                user="viewer",
                password_file=secrets / "zenoh_viewer_password",
            )
            with Transport(viewer) as sub:
                sub.subscribe("stillpoint/cam/meta", metas.add)
                assert wait_until(lambda: metas.count() >= 10, timeout_s=60.0)
                for _ in range(2):
                    router.signal(signal.SIGKILL)
                    router.wait(10.0)

                    def degraded() -> bool:
                        try:
                            api.health()
                        except ApiError as exc:
                            return exc.status == 503 and "no zenoh router" in str(exc.detail)
                        return False

                    assert wait_until(degraded, timeout_s=20.0), "health shows the outage"
                    time.sleep(1.0)
                    router = _router(router_port, secrets)
                    procs.append(router)
                    router.wait_for("router ready")
                    back = time.monotonic()
                    assert wait_until(lambda t=back: len(metas.after(t)) > 0, timeout_s=30.0)  # type: ignore[misc]
                    first = min(when for when, _ in metas.items if when > back)
                    timings.append(first - back)
                    assert wait_until(lambda: api.health().status == "ok", timeout_s=30.0)
            after = [f.model_dump() for f in api.list_feeds()]
            stats = api.stats("cam")
    print(
        "frames flow again after the router's return: " + ", ".join(f"{t:.2f} s" for t in timings)
    )
    assert all(t <= RETURN_BOUND_S for t in timings), timings
    assert after == before, "feeds and settings unchanged"
    assert stats.state.value == "running" and stats.counters["stage_crashes"] == 0


def test_publisher_gone_and_random_loss(tmp_path: Path) -> None:
    """A camera in this process streams a hovering-drone clip to the service process,
    losing 20 % of its frames at random, then goes away for 2 s and comes back: the feed
    is ``stalled`` meanwhile and locked again within 5 frames. Each frame sent waits until
    the feed counts it processed (lock-step, on the REST stats: a meta may be dropped by
    its congestion control on a loaded machine, the count is not), so no frame is dropped
    by latest-wins however loaded the machine is and the count of frames after the return
    is exact."""
    port, api_port = free_port(), free_port()
    env = {
        "STILLPOINT_ZENOH_LISTEN": f"tcp/127.0.0.1:{port}",
        "STILLPOINT_API_PORT": str(api_port),
        "STILLPOINT_API_KEY": API_KEY,
        "STILLPOINT_STATE_FILE": "",
        "STILLPOINT_API_READ_CACHE_MS": "0",
        "STILLPOINT_LOG_LEVEL": "WARNING",
    }
    clip = SyntheticClip(SceneConfig.calm(width=320, height=180, n_frames=400, fps=25.0, seed=5))
    jpegs = [encode_frame(clip.frame(i), index=i).payload for i in range(200)]
    rng = np.random.default_rng(20)
    metas = Metas()
    with processes() as procs:
        procs.append(Proc("service", ["-m", "service.cli", "serve"], env))
        with (
            StillpointClient(f"http://127.0.0.1:{api_port}", API_KEY) as api,
            Transport(ZenohOptions(mode="peer", connect=(f"tcp/127.0.0.1:{port}",))) as cam,
        ):
            api.wait_healthy(timeout_s=60.0)
            api.create_feed(FeedSpec(id="lossy", input={"stall_after_s": 1.0}))
            cam.subscribe("stillpoint/lossy/meta", metas.add)
            pub = cam.publisher("stillpoint/lossy/raw", Channel.CONTROL)
            lost = 0

            def processed() -> int:
                return api.stats("lossy").frames_processed

            def stream(frames: range) -> int:
                nonlocal lost
                sent = 0
                for i in frames:
                    if rng.random() < 0.2:
                        lost += 1
                        continue
                    before = processed()
                    enc = encode_frame(clip.frame(i), index=i, ts=time.time())
                    pub.put(enc.payload, encoding=enc.encoding, attachment=enc.attachment)
                    sent += 1
                    assert wait_until(lambda n=before: processed() > n, timeout_s=30.0)  # type: ignore[misc]
                return sent

            assert wait_until(lambda: pub.has_subscribers, timeout_s=20.0)
            warm = encode_frame(clip.frame(0), index=0)
            while metas.count() == 0:  # the first delivery (zenoh routes settle)
                pub.put(warm.payload, encoding=warm.encoding, attachment=warm.attachment)
                wait_until(lambda: metas.count() > 0, timeout_s=0.5)
            stream(range(1, 100))
            assert wait_until(lambda: api.stats("lossy").lock == "locked", timeout_s=20.0)
            gone = time.monotonic()
            time.sleep(2.0)  # the publisher is gone
            assert wait_until(lambda: api.stats("lossy").state.value == "stalled", timeout_s=20.0)
            assert api.stats("lossy").lock == "stalled"
            assert time.monotonic() - gone >= 2.0
            back, at_back = time.monotonic(), processed()
            sent = stream(range(150, 200))  # 2 s of clip time passed meanwhile
            stats = api.stats("lossy")
            wait_until(lambda: len(metas.after(back)) >= sent, timeout_s=10.0)
            resumed = metas.after(back)
    assert stats.frames_processed - at_back == sent, "lock-step: every frame was processed"
    assert len(resumed) >= sent - 2, "the metas of the frames after the return arrived"
    relock = next(i for i, m in enumerate(resumed) if m.lock == "locked")
    print(f"lost {lost} of 149 frames; locked again at frame {relock + 1} after the gap")
    assert relock < 5
    assert stats.state.value == "running"
    assert sum(m.lock == "locked" for m in resumed) >= 0.8 * len(resumed)
    del jpegs
