"""``stillpoint serve`` with ``STILLPOINT_WORKERS=2``: the control plane (REST API and
registry) starts and supervises two local ``stillpoint worker`` processes; feeds made
over REST run on the worker rendezvous hashing names; control calls reach the owner with
the same errors as in one process; a killed local worker is restarted and its feeds go
on with the same reference."""

from __future__ import annotations

import os
import re
import signal
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from clients.sdk import ApiError, StillpointClient
from service.cluster.ownership import owner
from service.feeds.models import FeedPatch, FeedSpec
from service.sim.synthetic import SceneConfig, SyntheticClip
from service.transport import FrameMeta, Transport, ZenohOptions, encode_frame
from service.transport.session import Channel
from tests.fixtures import MetaLog, Proc, free_port, processes, wait_until

pytestmark = pytest.mark.e2e

KEY = "cluster-control-plane-key-5c1f0e7a9b"
W, H, FPS = 320, 180, 12.0
FEEDS = ["north", "south", "east"]


class Camera:
    def __init__(self, transport: Transport, clip: SyntheticClip) -> None:
        self._pubs = [transport.publisher(f"stillpoint/{f}/raw", Channel.FRAMES) for f in FEEDS]
        self._clip = clip
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        t0, i = time.monotonic(), 0
        while not self._stop.is_set() and i < len(self._clip):
            enc = encode_frame(self._clip.frame(i), index=i)
            for pub in self._pubs:
                pub.put(enc.payload, encoding=enc.encoding, attachment=enc.attachment)
            i += 1
            self._stop.wait(max(0.0, t0 + i / FPS - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)


def test_serve_with_local_workers(tmp_path: Path) -> None:
    zport, aport = free_port(), free_port()
    env = {
        "STILLPOINT_API_KEY": KEY,
        "STILLPOINT_API_PORT": str(aport),
        "STILLPOINT_ZENOH_LISTEN": f"tcp/127.0.0.1:{zport}",
        "STILLPOINT_STATE_FILE": str(tmp_path / "state.json"),
        "STILLPOINT_RESULTS_DIR": str(tmp_path / "results"),
        "STILLPOINT_WORKERS": "2",
        "STILLPOINT_LOG_LEVEL": "INFO",
    }
    clip = SyntheticClip(SceneConfig.windy(width=W, height=H, n_frames=2000, seed=5))
    metas = MetaLog()

    def since(t: float, feed: str) -> list[FrameMeta]:
        return [m for r, m in metas.received() if r >= t and m.feed == feed]

    with processes() as procs:
        serve = Proc("serve", ["-m", "service.cli", "serve"], env)
        procs.append(serve)
        serve.wait_for("stillpoint serving", timeout_s=60.0)
        options = ZenohOptions(mode="client", connect=(f"tcp/127.0.0.1:{zport}",), listen=())
        with (
            StillpointClient(f"http://127.0.0.1:{aport}", KEY) as api,
            Transport(options) as t,
        ):
            # both local workers up: on a loaded machine one can take many seconds to
            # start (CI once saw only one of them by the ownership check); " running"
            # alone also matches Uvicorn's start line, so it passed with one worker
            def workers_up() -> bool:
                return len(re.findall(r"stillpoint worker \S+ running", serve.output)) >= 2

            assert wait_until(workers_up, 60.0), serve.output
            t.subscribe("stillpoint/*/meta", metas.add)
            camera = Camera(t, clip)  # before the feeds exist: they start on creation
            t_create = time.time()
            for f in FEEDS:
                api.create_feed(FeedSpec(id=f))
            # a control call right after the creation waits for the owner to take the feed
            # (it answered 503 while the owner had not declared its queryable yet)
            api.reset_reference(FEEDS[-1])
            # a new feed starts at once on its owner (nobody owes it a hand-over)
            assert wait_until(lambda: all(since(0, f) for f in FEEDS), 20.0)
            for f in FEEDS:
                first = min(r for r, m in metas.received() if m.feed == f)
                print(f"control plane: {f} first output {first - t_create:.2f} s after creation")
                assert first - t_create < 4.5, f
            # the same errors as in one process, answered by the registry
            with pytest.raises(ApiError) as exc:
                api.create_feed(FeedSpec(id="north"))
            assert exc.value.status == 409
            with pytest.raises(ApiError) as exc:
                api.reset_reference("nowhere")
            assert exc.value.status == 404
            with pytest.raises(ApiError) as exc:
                api.update_feed("north", {"engine": {"method": "no-such-method"}})
            assert exc.value.status == 422

            try:
                assert wait_until(
                    lambda: all(api.stats(f).frames_processed >= 10 for f in FEEDS), 60.0
                ), serve.output[-3000:]
                workers = sorted({api.stats(f).worker or "" for f in FEEDS})
                ids = [line.split()[2] for line in serve.lines if "stillpoint worker " in line]
                live = sorted(set(ids))
                assert len(live) == 2, serve.output[-2000:]
                for f in FEEDS:
                    stats = api.stats(f)
                    assert stats.worker == owner(f, live), (f, stats.worker, live)
                    who = stats.worker

                    def only_owner(f: str = f, who: str | None = who) -> bool:
                        return {m.worker for m in since(time.time() - 1.0, f)} == {who}

                    assert wait_until(only_owner, 10.0), (f, who)
                assert set(workers) <= set(live)
                # health asks every owner at once (a wildcard query over the feeds' control
                # queryables): every feed is alive and the service is ok
                health = api.health()
                assert health.status == "ok", health
                assert {f.id: f.alive for f in health.feeds} == dict.fromkeys(FEEDS, True)

                # the dashboard's plot history and frame versions come from the owner
                history = httpx.get(
                    f"http://127.0.0.1:{aport}/feeds/north/history", headers={"X-API-Key": KEY}
                )
                assert history.status_code == 200, history.text
                columns = history.json()
                assert columns["id"] == "north"
                assert any(isinstance(v, list) and len(v) >= 5 for v in columns.values()), columns
                assert len(api.snapshot("north")) > 100

                # PATCH and reference reset reach the owner
                t_patch = time.time()
                api.update_feed("south", FeedPatch(engine={"method": "raw"}))

                def patched() -> bool:
                    ms = since(t_patch, "south")
                    return len(ms) >= 3 and all(np.allclose(m.warp, np.eye(3)) for m in ms[-3:])

                assert wait_until(patched, 20.0)
                t_reset = time.time()
                api.reset_reference("north")
                assert wait_until(lambda: any(m.reference_reset for m in since(t_reset, "north")))

                # kill -9 a local worker: the supervisor restarts it, its feeds go on
                victim = api.stats("east").worker
                assert victim is not None
                worker_pids = [
                    int(p)
                    for p in os.listdir("/proc")
                    if p.isdigit() and _is_worker(int(p), victim)
                ]
                assert worker_pids, "the local worker process is found"
                before = since(0, "east")[-1]
                t_kill = time.time()
                os.kill(worker_pids[0], signal.SIGKILL)
                assert wait_until(
                    lambda: len([m for m in since(t_kill, "east") if m.worker != victim]) >= 3,
                    30.0,
                )
                after = [m for m in since(t_kill, "east") if m.worker != victim]
                resumed = after[0].received_ts - t_kill  # the new owner's first frame
                print(
                    f"control plane: east resumed {resumed:.2f} s after the kill "
                    f"on {after[0].worker}"
                )
                assert not any(m.reference_reset for m in after)
                assert resumed <= 3.0
                ref = clip.homography(before.source_index or 0) @ np.linalg.inv(before.warp)
                jump = max(
                    _corner_distance(
                        np.asarray(m.warp),
                        np.linalg.inv(ref) @ clip.homography(m.source_index or 0),
                    )
                    for m in after[:5]
                )
                print(f"control plane: output jump {jump:.3f} px")
                assert jump <= 1.0
                assert wait_until(lambda: "restarting" in serve.output, 10.0)
                api.delete_feed("north")
                with pytest.raises(ApiError) as exc:
                    api.stats("north")
                assert exc.value.status == 404
            finally:
                camera.close()
        assert serve.stop() == 0, serve.output[-3000:]


def _is_worker(pid: int, worker_id: str) -> bool:
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return False
    return b"worker" in cmdline and worker_id.encode() in cmdline


def _corner_distance(a: np.ndarray, b: np.ndarray) -> float:
    c = np.array([[0, 0, 1], [W - 1, 0, 1], [W - 1, H - 1, 1], [0, H - 1, 1]], float).T
    pa, pb = a @ c, b @ c
    return float(np.max(np.linalg.norm(pa[:2] / pa[2] - pb[:2] / pb[2], axis=0)))


def test_local_workers_end_with_their_control_plane(tmp_path: Path) -> None:
    """kill -9 of the control plane leaves no orphaned worker behind."""
    env = {
        "STILLPOINT_API_KEY": KEY,
        "STILLPOINT_API_PORT": str(free_port()),
        "STILLPOINT_ZENOH_LISTEN": f"tcp/127.0.0.1:{free_port()}",
        "STILLPOINT_STATE_FILE": str(tmp_path / "state.json"),
        "STILLPOINT_RESULTS_DIR": str(tmp_path / "results"),
        "STILLPOINT_WORKERS": "1",
    }
    with processes() as procs:
        serve = Proc("serve", ["-m", "service.cli", "serve"], env)
        procs.append(serve)
        line = serve.wait_for("stillpoint worker ", timeout_s=60.0)
        wid = line.split()[2]
        pids = [int(p) for p in os.listdir("/proc") if p.isdigit() and _is_worker(int(p), wid)]
        assert len(pids) == 1
        serve.popen.kill()
        serve.wait(10.0)
        assert wait_until(lambda: not _is_worker(pids[0], wid), timeout_s=20.0)
