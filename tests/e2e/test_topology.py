"""The compose topology with real processes on loopback: a zenoh router (a Python session
in router mode with deploy/zenoh-router.json5; there is no zenohd package), the service
(``stillpoint serve`` as a zenoh client of the router, configured by environment like the
compose file), a publisher process (``clients.publisher``), REST calls through the SDK,
and a subscriber that checks the stabilized frames and meta against the synthetic clip's
ground truth. Bounded waits, free ports, every process stopped at the end."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest

from clients.sdk import StillpointClient
from service.feeds.models import FeedPatch, FeedSpec, FeedStats
from service.runtime.keygen import write_secrets
from service.sim.synthetic import SceneConfig, SyntheticClip
from service.transport import FrameMeta, Message, Transport, ZenohOptions
from service.transport.wire import parse_header
from tests.fixtures import ROOT, Proc, free_port, processes, wait_until

pytestmark = pytest.mark.e2e

API_KEY = "e2e-topology-key-0123456789"
W, H, FPS, SEED, N_FRAMES = 320, 180, 25.0, 7, 90
CLIP_FRAMES = 1500  # longer than the test ever streams: the clip never wraps


def _settled(stats: FeedStats) -> bool:
    """No frame in flight: every received frame was processed, dropped, rejected or failed."""
    done = stats.frames_processed + stats.frames_dropped + stats.frames_rejected
    return stats.frames_received > 0 and done + stats.counters["engine_errors"] == (
        stats.frames_received
    )


@dataclass
class Received:
    frames: list[Message] = field(default_factory=list)
    metas: list[FrameMeta] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_frame(self, msg: Message) -> None:
        with self.lock:
            self.frames.append(msg)

    def on_meta(self, msg: Message) -> None:
        meta = FrameMeta.from_json_bytes(msg.payload)
        with self.lock:
            self.metas.append(meta)

    def counts(self) -> tuple[int, int]:
        with self.lock:
            return len(self.frames), len(self.metas)


def _service_env(router_port: int, api_port: int, state: Path) -> dict[str, str]:
    """What deploy/docker-compose.yml gives the service, with loopback addresses and the
    secrets of ``stillpoint keygen`` (the router of deploy/zenoh-router.json5 refuses
    sessions without them)."""
    return {
        "STILLPOINT_ZENOH_USER": "stillpoint",
        "STILLPOINT_ZENOH_PASSWORD_FILE": str(
            state.parent / "secrets" / "zenoh_stillpoint_password"
        ),
        "STILLPOINT_ZENOH_MODE": "client",
        "STILLPOINT_ZENOH_CONNECT": f"tcp/127.0.0.1:{router_port}",
        "STILLPOINT_ZENOH_LISTEN": "",
        "STILLPOINT_ZENOH_MULTICAST_SCOUTING": "false",
        "STILLPOINT_ZENOH_CONNECT_TIMEOUT_MS": "-1",
        "STILLPOINT_API_HOST": "127.0.0.1",
        "STILLPOINT_API_PORT": str(api_port),
        "STILLPOINT_API_KEY": API_KEY,
        "STILLPOINT_STATE_FILE": str(state),
        "STILLPOINT_FEEDS_FILE": str(ROOT / "deploy" / "feeds.yaml"),
        "STILLPOINT_LOG_LEVEL": "WARNING",
    }


def _corner_error(warp: np.ndarray, ideal: np.ndarray) -> float:
    """Mean distance (px) between the image corners mapped by two homographies."""
    corners = np.array([[0, 0, 1], [W - 1, 0, 1], [W - 1, H - 1, 1], [0, H - 1, 1]], float).T
    a, b = warp @ corners, ideal @ corners
    return float(np.mean(np.linalg.norm(a[:2] / a[2] - b[:2] / b[2], axis=0)))


@pytest.fixture
def topology(tmp_path: Path) -> Iterator[tuple[list[Proc], int, int, Path]]:
    router_port, api_port = free_port(), free_port()
    state = tmp_path / "state.json"
    write_secrets(tmp_path / "secrets")
    with processes() as procs:
        router = Proc(
            "router",
            ["-m", "service.runtime.router", "--config", "deploy/zenoh-router.json5",
             "--listen", f"tcp/127.0.0.1:{router_port}",
             "--auth-dictionary", str(tmp_path / "secrets" / "zenoh_users")],
        )  # fmt: skip
        procs.append(router)
        router.wait_for("router ready")
        procs.append(
            Proc(
                "service",
                ["-m", "service.cli", "serve"],
                _service_env(router_port, api_port, state),
            )
        )
        yield procs, router_port, api_port, state


def test_router_service_publisher_subscriber(
    topology: tuple[list[Proc], int, int, Path],
) -> None:
    procs, router_port, api_port, state = topology
    service = procs[-1]
    url = f"http://127.0.0.1:{api_port}"
    with StillpointClient(url, API_KEY) as api:
        health = api.wait_healthy(timeout_s=60.0)
        assert health.zenoh.open and health.zenoh.routers == 1, health
        # the feeds file of the compose deployment pre-defines `demo`
        assert [f.id for f in api.list_feeds()] == ["demo"]
        api.create_feed(FeedSpec(id="spare"))

        received = Received()
        secrets = state.parent / "secrets"
        viewer = ZenohOptions(
            mode="client",
            connect=(f"tcp/127.0.0.1:{router_port}",),
            user="viewer",
            password_file=secrets / "zenoh_viewer_password",
        )
        camera_auth = [
            "--zenoh-user=camera",
            f"--zenoh-password-file={secrets / 'zenoh_camera_password'}",
        ]
        with Transport(viewer) as sub:
            sub.subscribe("stillpoint/demo/stabilized", received.on_frame)
            sub.subscribe("stillpoint/demo/meta", received.on_meta)
            # The camera streams a long clip until the feed has processed N_FRAMES frames
            # (a condition, not a share: a busy machine drops more under latest-frame-wins).
            camera = Proc(
                "publisher",
                ["-m", "clients.publisher", "synthetic:calm", f"--size={W}x{H}",
                 f"--fps={FPS:g}", f"--clip-frames={CLIP_FRAMES}",
                 f"--max-frames={CLIP_FRAMES}", f"--seed={SEED}",
                 "--key=stillpoint/demo/raw", "--wait-subscriber=20",
                 "--mode=client", f"--connect=tcp/127.0.0.1:{router_port}", *camera_auth],
            )  # fmt: skip
            procs.append(camera)
            assert wait_until(
                lambda: api.stats("demo").frames_processed >= N_FRAMES, timeout_s=120.0
            ), camera.output
            camera.signal(signal.SIGINT)
            assert camera.wait(30.0) == 0, camera.output
            # every frame that reached the feed is processed, dropped or rejected
            assert wait_until(lambda: _settled(api.stats("demo")), timeout_s=30.0)
            stats = api.stats("demo")
            # metas go out with congestion control DROP: wait for them, assert no count
            wait_until(lambda: received.counts()[1] >= stats.frames_processed, timeout_s=10.0)

            # PATCH over REST at run time, checked on the wire: method raw -> identity
            api.update_feed("demo", FeedPatch(engine={"method": "raw"}))
            mark = received.counts()[1]
            again = Proc(
                "publisher2",
                ["-m", "clients.publisher", "synthetic:calm", f"--size={W}x{H}", "--loop",
                 "--clip-frames=50", "--key=stillpoint/demo/raw", "--mode=client",
                 f"--connect=tcp/127.0.0.1:{router_port}", *camera_auth],
            )  # fmt: skip
            procs.append(again)
            assert wait_until(lambda: received.counts()[1] >= mark + 5, timeout_s=60.0)
            again.signal(signal.SIGINT)
            assert again.wait(30.0) == 0, again.output
        frames, metas = list(received.frames), list(received.metas)

    # -- stats through REST --
    assert stats.frames_processed >= N_FRAMES
    assert stats.frames_received <= CLIP_FRAMES
    assert stats.frames_rejected == 0 and stats.counters["engine_errors"] == 0
    assert stats.width == W and stats.height == H
    assert stats.lock is not None

    # -- meta: well formed, ordered, joined to frames --
    first = metas[:mark]
    assert all(m.feed == "demo" and (m.width, m.height) == (W, H) for m in metas)
    indices = [m.index for m in first]
    assert indices == sorted(indices) and len(set(indices)) == len(indices)
    assert all(np.isfinite(np.asarray(m.warp)).all() for m in metas)
    assert all(m.lock in {"locked", "coasting", "lost"} for m in metas)
    by_index = {m.index: m for m in first}
    joined = 0
    assert frames, "stabilized frames reach the viewer"
    for msg in frames:
        header = parse_header(msg.attachment)
        image = cv2.imdecode(np.frombuffer(msg.payload, np.uint8), cv2.IMREAD_COLOR)
        assert image is not None and image.shape == (H, W, 3)
        assert header.index is not None and header.index < stats.frames_processed + 10
        joined += header.index in by_index
    assert joined > 0, "stabilized frames join their meta on `index`"

    # -- correctness against the clip's ground truth --
    clip = SyntheticClip(
        SceneConfig.calm(width=W, height=H, n_frames=CLIP_FRAMES, fps=FPS, seed=SEED)
    )
    source_of = {m.index: m.source_index for m in first}  # engine frame -> clip frame
    errors, raw_errors = [], []
    for m in first:
        ref = source_of.get(m.reference_index) if m.reference_index is not None else None
        if m.source_index is None or ref is None or m.source_index < ref + 10:
            continue
        # ideal applied warp: frame i px -> reference frame px
        ideal = np.linalg.inv(clip.homography(ref)) @ clip.homography(m.source_index)
        errors.append(_corner_error(np.asarray(m.warp), ideal))
        raw_errors.append(_corner_error(np.eye(3), ideal))
    assert len(errors) >= 20, f"{len(errors)} usable frames"
    mean_err, mean_raw = float(np.mean(errors)), float(np.mean(raw_errors))
    print(f"registration error {mean_err:.2f} px (unstabilized {mean_raw:.2f} px)")
    assert mean_err < 0.5 * mean_raw, "the output is registered to the reference"
    assert mean_err < 1.0

    # -- after the PATCH: identity warps --
    after = metas[mark:]
    assert len(after) >= 5
    assert all(np.allclose(np.asarray(m.warp), np.eye(3)) for m in after[-3:])

    # -- clean stop, then the feeds come back from the state file --
    service.signal(signal.SIGTERM)
    assert service.wait(30.0) == 0, service.output
    assert "stillpoint stopped" in service.output
    assert '"spare"' in state.read_text()
    restarted = Proc(
        "service2", ["-m", "service.cli", "serve"], _service_env(router_port, api_port, state)
    )
    procs.append(restarted)
    with StillpointClient(url, API_KEY) as api:
        api.wait_healthy(timeout_s=60.0)
        feeds = {f.id: f for f in api.list_feeds()}
        assert set(feeds) == {"demo", "spare"}
        # the feeds file wins for `demo` at start (its PATCH lasted until the restart)
        assert feeds["demo"].engine.method.value == "combi-per"
    restarted.signal(signal.SIGINT)
    assert restarted.wait(30.0) == 0, restarted.output
