"""The cluster with real processes on loopback: two zenoh routers in a mesh, three (then
four) ``stillpoint worker`` processes connected to both, six feeds, a registry served by
the test (as a control plane does) and a camera publishing a synthetic clip to every feed.

Checked: every feed is processed by exactly one worker, the one rendezvous hashing names
(meta says which); kill -9 of a worker: its feeds are processed again by others within
3 s and the registered output moves by at most 1 px (against the clip's ground truth);
a worker joining takes exactly the feeds that hash to it, with the same reference too.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from service.cluster.ownership import owner
from service.cluster.registry import RegistryServer
from service.feeds.models import FeedSpec
from service.sim.synthetic import SceneConfig, SyntheticClip
from service.transport import FrameMeta, Message, Transport, ZenohOptions, encode_frame
from service.transport.session import Channel
from tests.fixtures import Proc, free_port, processes, wait_until

pytestmark = pytest.mark.e2e

W, H, FPS, N_CLIP = 320, 180, 12.0, 2400
FEEDS = [f"cam{i}" for i in range(6)]
WORKERS = ["wa", "wb", "wc"]
FAILOVER_S = 3.0
MAX_JUMP_PX = 1.0


def corners_px(m: np.ndarray) -> np.ndarray:
    c = np.array([[0, 0, 1], [W - 1, 0, 1], [W - 1, H - 1, 1], [0, H - 1, 1]], float).T
    p = m @ c
    out: np.ndarray = (p[:2] / p[2]).T
    return out


def corner_distance(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.linalg.norm(corners_px(a) - corners_px(b), axis=1)))


@dataclass
class Seen:
    t: float
    worker: str | None
    source_index: int
    warp: np.ndarray
    lock: str
    reset: bool


@dataclass
class Metas:
    by_feed: dict[str, list[Seen]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_meta(self, msg: Message) -> None:
        m = FrameMeta.from_json_bytes(msg.payload)
        assert m.source_index is not None
        seen = Seen(
            msg.received, m.worker, m.source_index, np.asarray(m.warp), m.lock, m.reference_reset
        )
        with self.lock:
            self.by_feed.setdefault(m.feed, []).append(seen)

    def since(self, t: float) -> dict[str, list[Seen]]:
        with self.lock:
            return {f: [s for s in v if s.t >= t] for f, v in self.by_feed.items()}


class Camera:
    """Publishes the clip to every feed's input at FPS (the same frame to each)."""

    def __init__(self, transport: Transport, clip: SyntheticClip) -> None:
        self._pubs = [transport.publisher(f"stillpoint/{f}/raw", Channel.FRAMES) for f in FEEDS]
        self._clip = clip
        self._stop = threading.Event()
        self.index = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self._stop.is_set() and self.index < N_CLIP:
            enc = encode_frame(self._clip.frame(self.index), index=self.index, ts=time.time())
            for pub in self._pubs:
                pub.put(enc.payload, encoding=enc.encoding, attachment=enc.attachment)
            self.index += 1
            self._stop.wait(max(0.0, t0 + self.index / FPS - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)


def worker_proc(wid: str, ports: list[int]) -> Proc:
    connect = [a for p in ports for a in ("--connect", f"tcp/127.0.0.1:{p}")]
    return Proc(
        wid,
        ["-m", "service.cli", "worker", "--id", wid, "--zenoh-mode", "client", *connect],
        {
            "STILLPOINT_ZENOH_LISTEN": "",
            "STILLPOINT_ZENOH_MULTICAST_SCOUTING": "false",
            "STILLPOINT_ZENOH_CONNECT_TIMEOUT_MS": "-1",
            "STILLPOINT_LOG_LEVEL": "INFO",
        },
    )


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[tuple[list[Proc], list[int]]]:
    ports = [free_port(), free_port()]
    mesh = tmp_path / "router2.json5"
    mesh.write_text(f'{{connect: {{endpoints: ["tcp/127.0.0.1:{ports[0]}"]}}}}')
    with processes() as procs:
        r1 = Proc(
            "router1", ["-m", "service.runtime.router", "--listen", f"tcp/127.0.0.1:{ports[0]}"]
        )
        procs.append(r1)
        r1.wait_for("router ready")
        r2 = Proc(
            "router2",
            ["-m", "service.runtime.router", "--listen", f"tcp/127.0.0.1:{ports[1]}",
             "--config", str(mesh)],
        )  # fmt: skip
        procs.append(r2)
        r2.wait_for("router ready")
        yield procs, ports


def jump_px(before: Seen, after: list[Seen], clip: SyntheticClip) -> float:
    """How far the output of the frames ``after`` lies from where the reference of frame
    ``before`` puts them (px, worst corner): 0 when registered to the same reference."""
    ref = clip.homography(before.source_index) @ np.linalg.inv(before.warp)  # output -> 0
    return max(
        corner_distance(s.warp, np.linalg.inv(ref) @ clip.homography(s.source_index)) for s in after
    )


def reset_would_move_px(before: Seen, after: list[Seen], clip: SyntheticClip) -> float:
    """How far the output would move if the new owner started a new reference instead."""
    ref = clip.homography(before.source_index) @ np.linalg.inv(before.warp)
    return max(
        corner_distance(np.eye(3), np.linalg.inv(ref) @ clip.homography(s.source_index))
        for s in after
    )


def test_cluster_ownership_failover_and_join(cluster: tuple[list[Proc], list[int]]) -> None:
    procs, ports = cluster
    clip = SyntheticClip(SceneConfig.windy(width=W, height=H, n_frames=N_CLIP, seed=11))
    options = ZenohOptions(
        mode="client", connect=tuple(f"tcp/127.0.0.1:{p}" for p in ports), listen=()
    )
    metas = Metas()
    with Transport(options) as t:
        registry = RegistryServer(t, lambda: [FeedSpec(id=f) for f in FEEDS])
        t.subscribe("stillpoint/*/meta", metas.on_meta)
        workers = {w: worker_proc(w, ports) for w in WORKERS}
        procs.extend(workers.values())
        for proc in workers.values():
            proc.wait_for("running", timeout_s=60.0)
        camera = Camera(t, clip)
        try:
            # -- steady state: each feed on exactly the worker rendezvous hashing names --
            expected = {f: owner(f, WORKERS) for f in FEEDS}
            assert len(set(expected.values())) > 1, "the test needs feeds on several workers"

            def steady(t0: float) -> bool:
                got = metas.since(t0)
                return all(
                    len(got.get(f, [])) >= 5 and {s.worker for s in got[f]} == {expected[f]}
                    for f in FEEDS
                )

            assert wait_until(lambda: steady(time.time() - 1.5), timeout_s=60.0), (
                {f: {s.worker for s in v} for f, v in metas.since(time.time() - 1.5).items()},
                "\n".join(p.output[-2000:] for p in workers.values()),
            )
            time.sleep(1.5)  # at least one state snapshot of every feed

            # -- kill -9 the owner of the most feeds --
            victim = max(WORKERS, key=lambda w: sum(v == w for v in expected.values()))
            moved = [f for f in FEEDS if expected[f] == victim]
            survivors = [w for w in WORKERS if w != victim]
            last_before = {f: metas.since(0)[f][-1] for f in moved}
            t_kill = time.time()
            workers[victim].popen.kill()
            workers[victim].wait(10.0)
            after_owner = {f: owner(f, survivors) for f in FEEDS}

            def resumed() -> bool:
                got = metas.since(t_kill)
                return all(
                    sum(s.worker == after_owner[f] for s in got.get(f, [])) >= 8 for f in moved
                )

            assert wait_until(resumed, timeout_s=30.0)
            got = metas.since(t_kill)
            for f in moved:
                new = [s for s in got[f] if s.worker == after_owner[f]]
                failover = new[0].t - t_kill
                jump = jump_px(last_before[f], new[:8], clip)
                print(f"failover {f}: {failover:.2f} s, output jump {jump:.3f} px")
                assert failover <= FAILOVER_S, (f, failover)
                assert not any(s.reset for s in new), f"{f}: the new owner reset the reference"
                # nobody else processed it: the dead owner's last in-flight metas at most
                others = {s.worker for s in got[f]} - {after_owner[f]}
                assert others <= {victim}, (f, others)
                assert all(s.t < new[0].t for s in got[f] if s.worker == victim), f
                assert jump <= MAX_JUMP_PX, (f, jump)
                # the check would see a new reference: the camera moved well over 1 px
                assert reset_would_move_px(last_before[f], new[:8], clip) > 3.0
            # feeds of the survivors never moved
            for f in FEEDS:
                if f not in moved:
                    assert {s.worker for s in got[f]} == {expected[f]}, f

            # -- a fourth worker joins: only the feeds that hash to it move --
            joined = "wd"
            live = [*survivors, joined]
            final = {f: owner(f, live) for f in FEEDS}
            to_new = [f for f in FEEDS if final[f] != after_owner[f]]
            assert all(final[f] == joined for f in to_new)
            last_before = {f: metas.since(0)[f][-1] for f in FEEDS}
            t_join = time.time()
            workers[joined] = worker_proc(joined, ports)
            procs.append(workers[joined])
            workers[joined].wait_for("running", timeout_s=60.0)

            def rebalanced() -> bool:
                got = metas.since(time.time() - 1.0)
                return all(
                    len(got.get(f, [])) >= 3 and {s.worker for s in got[f]} == {final[f]}
                    for f in FEEDS
                )

            assert wait_until(rebalanced, timeout_s=30.0)
            got = metas.since(t_join)
            for f in FEEDS:
                workers_seen = {s.worker for s in got[f]}
                if f in to_new:
                    assert workers_seen <= {after_owner[f], joined}, (f, workers_seen)
                    new = [s for s in got[f] if s.worker == joined]
                    # a hand-over, not a double: the old owner stopped before the new began.
                    # Judged on the camera's frame indices: the metas of two publishers may
                    # reach this subscriber in either order within a few ms (zenoh orders
                    # per publisher only), the frames each worker processed may not overlap.
                    old_last = max(
                        (s.source_index for s in got[f] if s.worker == after_owner[f]),
                        default=-1,
                    )
                    logs = "\n".join(
                        line
                        for w in (str(after_owner[f]), joined)
                        for line in workers[w].lines
                        if f in line and ("took" in line or "released" in line)
                    )
                    assert old_last < new[0].source_index, (f, old_last, new[0], logs)
                    jump = jump_px(last_before[f], new[:8], clip)
                    print(f"planned move {f}: output jump {jump:.3f} px")
                    assert jump <= MAX_JUMP_PX, (f, jump)
                else:
                    assert workers_seen == {after_owner[f]}, (f, workers_seen)
        finally:
            camera.close()
            registry.close()


def test_cluster_survives_a_router(cluster: tuple[list[Proc], list[int]]) -> None:
    """kill -9 the router everyone connected to first: sessions move to the other router
    of the mesh, every feed is processed again by its owner, with the same reference."""
    procs, ports = cluster
    clip = SyntheticClip(SceneConfig.windy(width=W, height=H, n_frames=N_CLIP, seed=12))
    options = ZenohOptions(
        mode="client", connect=tuple(f"tcp/127.0.0.1:{p}" for p in ports), listen=()
    )
    metas = Metas()
    expected = {f: owner(f, WORKERS) for f in FEEDS}

    def steady(t0: float) -> bool:
        got = metas.since(t0)
        return all(
            len(got.get(f, [])) >= 5 and {s.worker for s in got[f]} == {expected[f]} for f in FEEDS
        )

    with Transport(options) as t:
        registry = RegistryServer(t, lambda: [FeedSpec(id=f) for f in FEEDS])
        t.subscribe("stillpoint/*/meta", metas.on_meta)
        workers = [worker_proc(w, ports) for w in WORKERS]
        procs.extend(workers)
        for proc in workers:
            proc.wait_for("running", timeout_s=60.0)
        camera = Camera(t, clip)
        try:
            assert wait_until(lambda: steady(time.time() - 1.5), timeout_s=60.0)
            time.sleep(1.5)
            last_before = {f: metas.since(0)[f][-1] for f in FEEDS}
            t_kill = time.time()
            procs[0].popen.kill()  # router1: the first endpoint of every client
            procs[0].wait(10.0)
            assert wait_until(lambda: steady(max(time.time() - 1.5, t_kill)), timeout_s=30.0), {
                f: {s.worker for s in v} for f, v in metas.since(time.time() - 1.5).items()
            }
            got = metas.since(t_kill)
            for f in FEEDS:
                back = got[f]
                print(f"router loss {f}: processed again after {back[0].t - t_kill:.2f} s")
                mine = [s for s in back if s.worker == expected[f]]
                jump = jump_px(last_before[f], mine[-5:], clip)
                print(f"router loss {f}: output jump {jump:.3f} px")
                assert jump <= MAX_JUMP_PX, (f, jump)
        finally:
            camera.close()
            registry.close()
