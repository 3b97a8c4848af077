"""Cluster benchmark on loopback: ``python -m bench.cluster_bench [capacity|failover|all]``.

Real processes: a zenoh router (``service.runtime.router``), ``stillpoint worker``
processes, and this process as camera (pre-encoded JPEG frames of a synthetic clip, each
stamped with ``time.time()``), feed registry (as a control plane serves it) and viewer
(the feeds' meta). Numbers are printed, nothing is asserted.

- ``capacity``: N feeds of 720p at 25 fps for ``--seconds``, run by one worker process
  (all feeds as threads of one interpreter, as ``stillpoint serve`` runs them today) and
  by ``--workers`` processes; per run: processed fps per feed, frames not processed
  (dropped by latest-frame-wins), added latency p50/p99 (viewer reception of the meta -
  publish timestamp of its frame), CPU of the workers per feed (100 % = one core). With
  ``--shm`` the worker processes run twice more, with zenoh's same-host shared memory
  off (plain loopback TCP) and on in every process (camera, router, workers); with
  ``--opencv-threads N`` once more with OpenCV's own pool at N threads per worker
  (``STILLPOINT_OPENCV_THREADS``: 0 for OpenCV's default, one per core, each render in
  one call; the workers' default is ``auto``, one OpenCV thread and each render in one
  band per core, ``service/engine/bands.py``). The
  viewer takes the meta only, so the workers skip render and encode (as they do for
  every feed nobody watches); ``--watch`` subscribes it to the stabilized frames too.
  With ``--gone N`` the last N feeds of each run look elsewhere after 2 s (another
  scene: their engines coast, then are lost), and the other feeds' figures are printed
  apart from theirs: what a feed whose view is gone costs the feeds beside it.
- ``rest``: ``stillpoint serve`` with 4 feeds of 720p25 and 50 concurrent REST clients
  (stats, snapshot, health in turn; ``bench.reliability_bench``'s load) for
  ``--seconds``, feeds in the service's process (``STILLPOINT_WORKERS=0``) against a
  control plane with ``--workers`` local worker processes: p50/p99 per route, for a
  closed-loop flood and for clients polling every ``--interval`` s, each against the same
  server with its feeds idle (the baseline of the same run: the load generator shares the
  2 cores, so part of every latency is its own).
- ``failover``: three workers, four feeds at 640x360 12 fps; ``--kills`` times kill -9 the
  worker with the most feeds, then start a new one; per kill: time from the kill to the
  first meta of each moved feed from its new owner, and the output jump (px, worst
  corner, against the clip's ground truth: how far the new owner's output lies from the
  old owner's reference view).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import TypeAdapter, ValidationError

from service.cluster.ownership import owner
from service.cluster.registry import RegistryServer
from service.feeds.models import FeedSpec
from service.runtime.threads import OpenCvThreads
from service.sim.synthetic import SceneConfig, SyntheticClip
from service.transport import FrameMeta, Message, Transport, ZenohOptions, encode_frame
from service.transport.session import Channel
from service.transport.wire import FrameHeader

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def spawn(
    argv: list[str], quiet: bool = True, shm: bool | None = None, opencv: str | None = None
) -> subprocess.Popen[bytes]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("STILLPOINT_")}
    env.update(
        {
            "STILLPOINT_ZENOH_LISTEN": "",
            "STILLPOINT_ZENOH_MULTICAST_SCOUTING": "false",
            "STILLPOINT_ZENOH_CONNECT_TIMEOUT_MS": "-1",
            "STILLPOINT_LOG_LEVEL": "WARNING",
        }
    )
    if shm is not None:
        env["STILLPOINT_ZENOH_SHARED_MEMORY"] = str(shm).lower()
    if opencv is not None:
        env["STILLPOINT_OPENCV_THREADS"] = opencv
    out = subprocess.DEVNULL if quiet else None
    return subprocess.Popen([sys.executable, *argv], cwd=ROOT, env=env, stdout=out, stderr=out)


def worker(
    wid: str, port: int, shm: bool | None = None, opencv: str | None = None
) -> subprocess.Popen[bytes]:
    return spawn(
        ["-m", "service.cli", "worker", "--id", wid, "--zenoh-mode", "client",
         "--connect", f"tcp/127.0.0.1:{port}"], shm=shm, opencv=opencv,
    )  # fmt: skip


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclass
class Viewer:
    metas: dict[str, list[tuple[float, FrameMeta]]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_meta(self, msg: Message) -> None:
        meta = FrameMeta.from_json_bytes(msg.payload)
        with self.lock:
            self.metas.setdefault(meta.feed, []).append((msg.received, meta))

    def since(self, t: float) -> dict[str, list[tuple[float, FrameMeta]]]:
        with self.lock:
            return {f: [x for x in v if x[0] >= t] for f, v in self.metas.items()}


class Camera:
    """Puts ``frames`` (played back and forth) on every feed at ``fps``; the feeds of
    ``gone`` get ``gone_frames`` instead from their ``gone_after``-th frame on (the camera
    turned elsewhere: nothing of the reference in view)."""

    def __init__(
        self,
        t: Transport,
        feeds: list[str],
        frames: list[bytes],
        fps: float,
        gone: tuple[str, ...] = (),
        gone_frames: list[bytes] | None = None,
        gone_after: int = 50,
    ) -> None:
        self._pubs = [
            (t.publisher(f"stillpoint/{f}/raw", Channel.FRAMES), f in gone) for f in feeds
        ]
        # played back and forth: the motion stays continuous
        self._frames = frames + frames[-2:0:-1]
        self._gone_frames = (
            self._frames if gone_frames is None else gone_frames + gone_frames[-2:0:-1]
        )
        self._fps, self._gone_after = fps, gone_after
        self._stop = threading.Event()
        self.sent = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        t0, i = time.monotonic(), 0
        while not self._stop.is_set():
            view = self._frames[i % len(self._frames)]
            elsewhere = self._gone_frames[i % len(self._gone_frames)]
            header = FrameHeader(index=i, ts=time.time()).to_bytes()
            for pub, gone in self._pubs:
                jpeg = elsewhere if gone and i >= self._gone_after else view
                pub.put(jpeg, encoding="image/jpeg", attachment=header)
            self.sent += 1
            i += 1
            self._stop.wait(max(0.0, t0 + i / self._fps - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)


def encoded(clip: SyntheticClip, n: int) -> list[bytes]:
    return [encode_frame(clip.frame(i)).payload for i in range(n)]


def wait_metas(viewer: Viewer, feeds: list[str], timeout: float = 60.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = viewer.since(time.time() - 1.0)
        if all(len(got.get(f, [])) >= 3 for f in feeds):
            return True
        time.sleep(0.2)
    return False


def capacity(args: argparse.Namespace) -> None:
    clip = SyntheticClip(SceneConfig.calm(width=1280, height=720, n_frames=40, seed=3))
    frames = encoded(clip, 40)
    elsewhere: list[bytes] | None = None
    if args.gone:  # another ground (another seed: another procedural texture), windy
        other = SceneConfig.windy(width=1280, height=720, n_frames=40, seed=11)
        elsewhere = encoded(SyntheticClip(other), 40)
    print("\n== capacity: 720p25 feeds, one worker process (threads) vs processes ==")
    if args.gone:
        print(
            f"   the last {args.gone} feed(s) of each run look elsewhere after 2 s (another "
            "scene: their engines coast, then are lost), on a line of their own under the "
            "other feeds' (CPU per feed: of all the run's feeds)"
        )
    print(f"{'mode':<26}{'feeds':>6}{'fps/feed':>10}{'lost %':>8}{'p50 ms':>8}{'p99 ms':>8}"
          f"{'CPU/feed %':>12}")  # fmt: skip
    # (processes, shared memory, OpenCV threads): zenoh's and OpenCV's defaults, then with
    # --opencv-threads that pool size in the workers, and with --shm same-host shared
    # memory off (plain loopback TCP) and on, everywhere
    runs: list[tuple[int, bool | None, str | None]] = [(1, None, None), (args.workers, None, None)]
    if args.opencv_threads is not None:
        runs += [(args.workers, None, args.opencv_threads)]
    if args.shm:
        runs += [(args.workers, False, None), (args.workers, True, None)]
    for procs, shm, opencv in runs:
        for n in args.feeds:
            port = free_port()
            flag = [] if shm is None else ["--shared-memory" if shm else "--no-shared-memory"]
            router = spawn(
                ["-m", "service.runtime.router", "--listen", f"tcp/127.0.0.1:{port}", *flag]
            )
            time.sleep(1.5)
            feeds = [f"c{i}" for i in range(n)]
            opts = ZenohOptions(
                mode="client",
                connect=(f"tcp/127.0.0.1:{port}",),
                listen=(),
                shared_memory=shm,
            )
            workers = [worker(f"w{k}", port, shm, opencv) for k in range(procs)]
            try:
                with Transport(opts) as t:
                    specs = [FeedSpec(id=f) for f in feeds]
                    registry = RegistryServer(t, specs.copy)
                    viewer = Viewer()
                    t.subscribe("stillpoint/*/meta", viewer.on_meta)
                    if args.watch:  # frames are rendered and encoded only when watched
                        t.subscribe("stillpoint/*/stabilized", lambda _msg: None)
                    gone = tuple(feeds[len(feeds) - args.gone :]) if args.gone else ()
                    camera = Camera(t, feeds, frames, 25.0, gone, elsewhere)
                    ok = wait_metas(viewer, feeds)
                    time.sleep(args.warmup)
                    t0, sent0 = time.time(), camera.sent
                    c0 = sum(cpu_s(w.pid) for w in workers)
                    time.sleep(args.seconds)
                    c1 = sum(cpu_s(w.pid) for w in workers)
                    t1, sent1 = time.time(), camera.sent
                    camera.close()
                    registry.close()
                got = viewer.since(t0)
                mode = "1 process" if procs == 1 else f"{procs} processes"
                if shm is not None:
                    mode += ", shm" if shm else ", tcp"
                if opencv is not None:
                    mode += f", opencv {opencv}"
                if args.watch:
                    mode += ", watched"
                note = "" if ok else "  (feeds did not all start)"
                cpu = 100.0 * (c1 - c0) / (t1 - t0) / n
                groups = [(mode, [f for f in feeds if f not in gone], cpu)]
                if gone:
                    groups.append(("   and elsewhere", list(gone), float("nan")))
                for label, members, cpu_share in groups:
                    window = [(r, m) for f in members for r, m in got.get(f, []) if r <= t1]
                    lat = [(r - m.source_ts) * 1e3 for r, m in window if m.source_ts is not None]
                    k = max(1, len(members))
                    fps = len(window) / k / (t1 - t0)
                    lost = 100.0 * (1.0 - len(window) / max(1, (sent1 - sent0) * k))
                    p50, p99 = np.percentile(lat, [50, 99]) if lat else (float("nan"),) * 2
                    row = f"{label:<26}{len(members):>6}{fps:>10.1f}{max(0.0, lost):>8.1f}"
                    row += f"{p50:>8.0f}{p99:>8.0f}{cpu_share:>12.0f}{note}"
                    print(row, flush=True)
            finally:
                for w in workers:
                    w.send_signal(signal.SIGTERM)
                for w in workers:
                    try:
                        w.wait(15)
                    except subprocess.TimeoutExpired:
                        w.kill()
                router.send_signal(signal.SIGTERM)
                router.wait(10)


def _corner_distance(a: np.ndarray, b: np.ndarray, w: int, h: int) -> float:
    c = np.array([[0, 0, 1], [w - 1, 0, 1], [w - 1, h - 1, 1], [0, h - 1, 1]], float).T
    pa, pb = a @ c, b @ c
    return float(np.max(np.linalg.norm(pa[:2] / pa[2] - pb[:2] / pb[2], axis=0)))


def failover(args: argparse.Namespace) -> None:
    w, h, fps, n_clip = 640, 360, 12.0, 4000
    clip = SyntheticClip(SceneConfig.windy(width=w, height=h, n_frames=n_clip, seed=9))
    feeds = [f"f{i}" for i in range(4)]
    port = free_port()
    router = spawn(["-m", "service.runtime.router", "--listen", f"tcp/127.0.0.1:{port}"])
    time.sleep(1.5)
    live: dict[str, subprocess.Popen[bytes]] = {}
    counter = 0

    def add() -> None:
        nonlocal counter
        wid = f"w{counter}"
        counter += 1
        live[wid] = worker(wid, port)

    print(f"\n== failover: 3 workers, {len(feeds)} feeds {w}x{h} at {fps:g} fps, "
          f"{args.kills} x kill -9 ==")  # fmt: skip
    opts = ZenohOptions(mode="client", connect=(f"tcp/127.0.0.1:{port}",), listen=())
    times: list[float] = []
    jumps: list[float] = []
    try:
        with Transport(opts) as t:
            registry = RegistryServer(t, lambda: [FeedSpec(id=f) for f in feeds])
            viewer = Viewer()
            t.subscribe("stillpoint/*/meta", viewer.on_meta)
            for _ in range(3):
                add()
            stop = threading.Event()

            def publish() -> None:
                pubs = [t.publisher(f"stillpoint/{f}/raw", Channel.FRAMES) for f in feeds]
                t0, i = time.monotonic(), 0
                while not stop.is_set() and i < n_clip:
                    enc = encode_frame(clip.frame(i), index=i, ts=time.time())
                    for pub in pubs:
                        pub.put(enc.payload, encoding=enc.encoding, attachment=enc.attachment)
                    i += 1
                    stop.wait(max(0.0, t0 + i / fps - time.monotonic()))

            cam = threading.Thread(target=publish, daemon=True)
            cam.start()
            for k in range(args.kills):
                ids = sorted(live)
                expected = {f: owner(f, ids) for f in feeds}
                deadline = time.monotonic() + 60
                while time.monotonic() < deadline:
                    got = viewer.since(time.time() - 1.5)
                    if all(
                        len(got.get(f, [])) >= 5 and {m.worker for _, m in got[f]} == {expected[f]}
                        for f in feeds
                    ):
                        break
                    time.sleep(0.2)
                time.sleep(1.2)  # a state snapshot since the last move
                victim = max(ids, key=lambda x: sum(v == x for v in expected.values()))
                moved = [f for f in feeds if expected[f] == victim]
                before = {f: viewer.since(0)[f][-1][1] for f in moved}
                t_kill = time.time()
                live.pop(victim).kill()
                after = {f: owner(f, sorted(live)) for f in feeds}
                deadline = time.monotonic() + 30
                while time.monotonic() < deadline:
                    got = viewer.since(t_kill)
                    if all(
                        sum(m.worker == after[f] for _, m in got.get(f, [])) >= 5 for f in moved
                    ):
                        break
                    time.sleep(0.1)
                got = viewer.since(t_kill)
                for f in moved:
                    new = [(r, m) for r, m in got.get(f, []) if m.worker == after[f]]
                    if not new:
                        print(f"kill {k + 1}: {f} not resumed within 30 s")
                        continue
                    b = before[f]
                    ref = clip.homography(b.source_index or 0) @ np.linalg.inv(np.asarray(b.warp))
                    jump = max(
                        _corner_distance(
                            np.asarray(m.warp),
                            np.linalg.inv(ref) @ clip.homography(m.source_index or 0),
                            w,
                            h,
                        )
                        for _, m in new[:5]
                    )
                    times.append(new[0][0] - t_kill)
                    jumps.append(jump)
                    took = new[0][0] - t_kill
                    print(f"kill {k + 1}: {victim} -> {after[f]} {f}: failover "
                          f"{took:.2f} s, output jump {jump:.3f} px", flush=True)  # fmt: skip
                add()
            stop.set()
            cam.join(5)
            registry.close()
    finally:
        for p in live.values():
            p.send_signal(signal.SIGTERM)
        for p in live.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
        router.send_signal(signal.SIGTERM)
        router.wait(10)
    if times:
        print(f"failover over {len(times)} moved feeds: median {np.median(times):.2f} s, "
              f"max {max(times):.2f} s; output jump median {np.median(jumps):.3f} px, "
              f"max {max(jumps):.3f} px")  # fmt: skip


def rest(args: argparse.Namespace) -> None:
    import multiprocessing as mp

    import httpx

    from bench.reliability_bench import BENCH_KEY, _rest_main
    from service.feeds.stats import latency_percentiles

    clip = SyntheticClip(SceneConfig.calm(width=1280, height=720, n_frames=40, seed=3))
    frames = encoded(clip, 40)
    feeds = [f"r{i}" for i in range(4)]
    print(
        f"\n== REST under load: 4 x 720p25, {args.clients} clients, {args.seconds:g} s per run =="
    )
    print(
        "   load: 'flood' = every client sends its next request as soon as the last one is "
        f"answered (closed loop); 'paced' = every client polls once per {args.interval:g} s. "
        "Baseline: the same server and load with the feeds created but no frames sent. "
        "The first second of each run is not recorded (warm-up)."
    )
    print(
        f"{'feeds run in':<22}{'load':<7}{'feeds':<6}{'route':<10}{'requests':>9}{'p50 ms':>8}"
        f"{'p99 ms':>8}{'x idle':>8}{'errors':>8}"
    )
    ctx = mp.get_context("spawn")

    def load(url: str, interval: float) -> dict[str, Any] | None:
        conn, child = ctx.Pipe()
        proc = ctx.Process(
            target=_rest_main,
            args=(url, feeds, args.clients, args.seconds, interval, child, 1.0),
        )
        proc.start()
        result: dict[str, Any] | None = conn.recv() if conn.poll(args.seconds + 121) else None
        proc.join(30)
        return result

    for workers in (0, args.workers):
        zport, aport = free_port(), free_port()
        env = {
            "STILLPOINT_API_KEY": BENCH_KEY,
            "STILLPOINT_API_PORT": str(aport),
            "STILLPOINT_ZENOH_LISTEN": f"tcp/127.0.0.1:{zport}",
            "STILLPOINT_STATE_FILE": "",
            "STILLPOINT_RESULTS_DIR": tempfile.mkdtemp(prefix="stillpoint-bench-"),
            "STILLPOINT_WORKERS": str(workers),
            "STILLPOINT_LOG_LEVEL": "WARNING",
        }
        base = {k: v for k, v in os.environ.items() if not k.startswith("STILLPOINT_")}
        serve = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve"], cwd=ROOT, env={**base, **env},
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        url = f"http://127.0.0.1:{aport}"
        where = "1 process (threads)" if workers == 0 else f"{workers} worker processes"
        try:
            with httpx.Client(base_url=url, headers={"X-API-Key": BENCH_KEY}) as http:
                deadline = time.monotonic() + 60
                while time.monotonic() < deadline:
                    try:
                        http.get("/health")
                        break
                    except httpx.HTTPError:
                        time.sleep(0.3)
                for f in feeds:
                    http.post("/feeds", json={"id": f}).raise_for_status()
            time.sleep(args.warmup)
            paces = {"flood": 0.0, "paced": args.interval}
            idle = {name: load(url, pace) for name, pace in paces.items()}
            opts = ZenohOptions(mode="client", connect=(f"tcp/127.0.0.1:{zport}",), listen=())
            with Transport(opts) as t:
                viewer = Viewer()
                t.subscribe("stillpoint/*/meta", viewer.on_meta)
                camera = Camera(t, feeds, frames, 25.0)
                wait_metas(viewer, feeds)
                time.sleep(args.warmup)
                busy = {name: load(url, pace) for name, pace in paces.items()}
                camera.close()
            for pace in paces:
                for state, result in (("idle", idle[pace]), ("busy", busy[pace])):
                    if result is None:
                        print(f"{where:<22}{pace:<7}{state:<6}the REST load did not finish")
                        continue
                    for name, values in result["times"].items():
                        p50, p99 = latency_percentiles(values)
                        ref = idle[pace]
                        base99 = latency_percentiles(ref["times"][name])[1] if ref else None
                        ratio = (p99 or 0) / base99 if base99 else float("nan")
                        print(f"{where:<22}{pace:<7}{state:<6}{name:<10}{len(values):>9}"
                              f"{p50 or 0:>8.0f}{p99 or 0:>8.0f}{ratio:>8.2f}"
                              f"{result['errors'][name]:>8}", flush=True)  # fmt: skip
        finally:
            serve.send_signal(signal.SIGTERM)
            try:
                serve.wait(30)
            except subprocess.TimeoutExpired:
                serve.kill()


def _opencv_threads(value: str) -> str:
    """A ``STILLPOINT_OPENCV_THREADS`` value, checked as the workers' Settings check it."""
    try:
        return str(TypeAdapter(OpenCvThreads).validate_python(value))
    except ValidationError as exc:
        raise argparse.ArgumentTypeError("auto, or a number of threads from 0 to 256") from exc


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "what", nargs="?", default="all", choices=["capacity", "failover", "rest", "all"]
    )
    p.add_argument("--clients", type=int, default=50, help="rest: concurrent REST clients")
    p.add_argument(
        "--interval", type=float, default=0.2, help="rest: s between a paced client's polls"
    )
    p.add_argument("--feeds", type=int, nargs="+", default=[2, 4, 6], help="720p25 feed counts")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 2)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--warmup", type=float, default=3.0)
    p.add_argument("--kills", type=int, default=10)
    p.add_argument(
        "--shm",
        action="store_true",
        help="capacity: also run the worker processes with zenoh shared memory off, then on",
    )
    p.add_argument(
        "--opencv-threads",
        type=_opencv_threads,
        metavar="N",
        help="capacity: also run the worker processes with STILLPOINT_OPENCV_THREADS=N "
        "(auto, 0: OpenCV's default pool, or a number of threads)",
    )
    p.add_argument(
        "--watch",
        action="store_true",
        help="capacity: the viewer subscribes to the stabilized frames too (rendered, encoded)",
    )
    p.add_argument(
        "--gone",
        type=int,
        default=0,
        metavar="N",
        help="capacity: the last N feeds of each run look elsewhere after 2 s (another "
        "scene); the other feeds' figures are printed apart from theirs",
    )
    args = p.parse_args(argv)
    print(f"cluster bench on {os.cpu_count()} cores (shared with whatever else runs)")
    if args.what in ("failover", "all"):
        failover(args)
    if args.what in ("capacity", "all"):
        capacity(args)
    if args.what in ("rest", "all"):
        rest(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
