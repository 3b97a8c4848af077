"""Reliability benchmarks on loopback: ``python -m bench.reliability_bench SCENARIO``.

Processes as in a deployment: the **service** (Transport + FeedManager + the REST API on
uvicorn, the real engine, default method combi-per, as ``stillpoint serve`` assembles
them), a **publisher** (pre-encoded JPEG frames of a synthetic clip, each stamped with
``time.time()``; ``bench.e2e_bench``'s), a **REST load** process, and this process as
the **viewer** (subscribes to the stabilized frames). Every loop is bounded in count and
time and targets 127.0.0.1 only.

Scenarios (each run ``governed``: the default frame governor, one frame in flight per
CPU, and feed threads at nice +10; and, for ``overload`` and ``rest``, ``ungoverned``:
no governor, nice 0, i.e. the service before issue 10, for comparison):

* ``overload``: 8 feeds of 720p at 25 fps on this machine (2x what it sustains on 2
  cores): per-feed processed fps, added latency p50/p99 (viewer reception of the
  stabilized frame - publish timestamp of its input), drop share (latest-frame-wins
  drops / frames received) per feed, and the capacity the service reports.
* ``rest``: 50 concurrent REST clients (stats, snapshot, health in turn) while 4 feeds of
  720p25 run: p50/p99 per route (target p99 <= 100 ms).
* ``soak --minutes N``: 4 feeds of 720p25 for N minutes; RSS, threads and open fds of
  the service every 30 s; growth after the warm-up (target RSS <= +5 %, threads and fds
  flat).
* ``contract --examples N``: schemathesis (every check) against ``stillpoint demo``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from bench.e2e_bench import FeedLoad, _cpu_seconds, _free_port, _publisher_main, _rss_mb, _Viewer
from service.feeds.stats import latency_percentiles

ROOT = Path(__file__).resolve().parents[1]
BENCH_KEY = "bench-reliability-key-" + "Zq8vT3xW9kLm2Rp7"


# ---- service process ----------------------------------------------------------------------
def _service_main(
    zenoh_port: int,
    api_port: int,
    feeds: list[str],
    governed: bool,
    conn: Connection,
    slots: int | None = None,
    feed_nice: int = 10,
    switch_ms: float | None = None,
) -> None:
    if switch_ms is not None:
        sys.setswitchinterval(switch_ms / 1e3)
    from service.api import create_app
    from service.feeds import FeedManager, MemoryStore
    from service.feeds.governor import FrameGovernor
    from service.feeds.models import FeedSpec
    from service.runtime.server import ApiServer
    from service.settings import Settings
    from service.transport import Transport
    from service.transport.config import loopback_options

    settings = Settings(
        api_key=BENCH_KEY,
        api_port=api_port,
        state_file=None,
        zenoh_listen=(f"tcp/127.0.0.1:{zenoh_port}",),
        log_level="WARNING",
    )
    governor = FrameGovernor(slots if governed else 256)
    with (
        Transport(loopback_options(zenoh_port, listen=True)) as transport,
        FeedManager(
            transport, MemoryStore(), governor=governor, feed_nice=feed_nice if governed else 0
        ) as mgr,
    ):
        for feed in feeds:
            mgr.create(FeedSpec(id=feed))
        server = ApiServer(create_app(settings, mgr, transport=transport), "127.0.0.1", api_port,
                           "warning")  # fmt: skip
        server.start()
        conn.send("ready")
        while True:
            cmd = conn.recv()
            if cmd == "stats":
                cap = mgr.capacity()
                conn.send(
                    {
                        "feeds": [s.model_dump(mode="json") for s in mgr.all_stats()],
                        "capacity": {
                            "slots": cap.slots,
                            "busy": cap.busy,
                            "frame_ms": cap.frame_ms,
                            "capacity_fps": cap.capacity_fps,
                            "saturated": cap.saturated,
                        },
                    }
                )
            else:
                break
        server.stop()
    conn.send("stopped")


# ---- REST load process --------------------------------------------------------------------
def _rest_main(
    url: str,
    feeds: list[str],
    clients: int,
    duration: float,
    interval: float,
    conn: Connection,
    warmup: float = 0.0,
) -> None:
    """``clients`` threads request stats, snapshot and health in turn for ``duration`` s
    (each waits ``interval`` s between requests; 0: closed loop) and send the latencies
    (ms) per route. Requests sent in the first ``warmup`` s are made but not recorded (the
    read cache's first computations, the clients' connections).

    Each client keeps one HTTP/1.1 connection (the standard library's ``http.client``): the
    load shares the cores with the server, and httpx's client cost 1.3-1.5 ms of CPU per
    request against the server's 0.4 ms, so a closed loop of httpx clients measured
    mostly itself (912 answers/s with the clients at 115 % CPU and the server at 38 %;
    with http.client 2241/s, clients 61 %, server 77 %; 2026-12-24, idle feeds)."""
    import http.client
    from urllib.parse import urlsplit

    where = urlsplit(url)
    host, port = where.hostname or "127.0.0.1", where.port or 80
    headers = {"X-API-Key": BENCH_KEY}
    routes = {
        "stats": [f"/feeds/{f}/stats" for f in feeds],
        "snapshot": [f"/feeds/{f}/snapshot.jpg" for f in feeds],
        "health": ["/health"],
    }
    times: dict[str, list[float]] = {name: [] for name in routes}
    errors: dict[str, int] = dict.fromkeys(routes, 0)
    lock = threading.Lock()
    recording = time.monotonic() + warmup
    deadline = recording + duration
    max_requests = 200_000  # the bound on the loop, whatever the speed

    def client(n: int) -> None:
        http_conn = http.client.HTTPConnection(host, port, timeout=30.0)
        if interval > 0:  # spread the clients over the interval: no synchronized bursts
            time.sleep(interval * n / clients)
        i = n
        while time.monotonic() < deadline:
            name = ("stats", "snapshot", "health")[i % 3]
            paths = routes[name]
            path = paths[i % len(paths)]
            record = time.monotonic() >= recording
            t0 = time.perf_counter()
            try:
                http_conn.request("GET", path, headers=headers)
                answer = http_conn.getresponse()
                answer.read()
                ok = answer.status < 500 or name == "health"
            except (OSError, http.client.HTTPException):
                ok = False
                http_conn.close()  # the next request reconnects
            ms = (time.perf_counter() - t0) * 1e3
            if record:
                with lock:
                    times[name].append(ms)
                    errors[name] += not ok
                    if sum(len(v) for v in times.values()) >= max_requests:
                        break
            i += 1
            if interval > 0:
                time.sleep(interval)
        http_conn.close()

    threads = [threading.Thread(target=client, args=(n,), daemon=True) for n in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(duration + 60)
    conn.send({"times": times, "errors": errors})


# ---- running a scenario ---------------------------------------------------------------------
@dataclass
class Running:
    service: Any
    svc_conn: Connection
    publisher: Any
    pub_conn: Connection
    zenoh_port: int
    api_port: int

    def stats(self) -> dict[str, Any]:
        self.svc_conn.send("stats")
        result: dict[str, Any] = self.svc_conn.recv()
        return result

    @property
    def pid(self) -> int:
        return int(self.service.pid or 0)


SLOTS: int | None = None  # --slots: frames in flight of the governed variant (None: CPUs)
FEED_NICE = 10  # --feed-nice: nice increment of the governed variant's feed threads
SWITCH_MS: float | None = None  # --switch-ms: the service's GIL switch interval


def start(loads: list[FeedLoad], governed: bool, n_frames: int = 60) -> Running:
    ctx = mp.get_context("spawn")
    zport, aport = _free_port(), _free_port()
    feeds = [load.feed for load in loads]
    svc_conn, svc_child = ctx.Pipe()
    service = ctx.Process(
        target=_service_main,
        args=(zport, aport, feeds, governed, svc_child, SLOTS, FEED_NICE, SWITCH_MS),
    )
    service.start()
    if not svc_conn.poll(120) or svc_conn.recv() != "ready":
        raise RuntimeError("the service did not start")
    pub_conn, pub_child = ctx.Pipe()
    pub = ctx.Process(target=_publisher_main, args=(zport, loads, n_frames, pub_child))
    pub.start()
    if not pub_conn.poll(120) or pub_conn.recv() != "ready":
        raise RuntimeError("the publisher did not start")
    return Running(service, svc_conn, pub, pub_conn, zport, aport)


def stop(run: Running) -> None:
    try:
        run.pub_conn.send("stop")
        run.pub_conn.poll(30) and run.pub_conn.recv()
    finally:
        run.svc_conn.send("stop")
        run.service.join(30)
        run.publisher.join(30)
        for proc in (run.service, run.publisher):
            if proc.is_alive():
                proc.terminate()
                proc.join(10)


def _fmt(v: float | None, spec: str = ".1f") -> str:
    return "-" if v is None else format(v, spec)


def overload(governed: bool, feeds: int, warmup: float, duration: float) -> dict[str, Any]:
    """``feeds`` x 720p25; per-feed fps, latency and drop share."""
    from service.transport import Transport
    from service.transport.config import loopback_options

    loads = [FeedLoad(f"ov{i}", 1280, 720, 25.0) for i in range(feeds)]
    names = [load.feed for load in loads]
    run = start(loads, governed)
    per_feed_lat: dict[str, list[float]] = {}
    try:
        with Transport(loopback_options(run.zenoh_port, listen=False)) as transport:
            viewer = _PerFeedViewer(transport, names)
            time.sleep(0.5)
            run.pub_conn.send("go")
            time.sleep(warmup)
            before = {s["id"]: s for s in run.stats()["feeds"]}
            cpu0 = _cpu_seconds(run.pid)
            viewer.start()
            t0 = time.perf_counter()
            time.sleep(duration)
            elapsed = time.perf_counter() - t0
            counts, per_feed_lat = viewer.stop()
            cpu = (_cpu_seconds(run.pid) - cpu0) / elapsed * 100
            after_doc = run.stats()
            after = {s["id"]: s for s in after_doc["feeds"]}
            rss = _rss_mb(run.pid)
    finally:
        stop(run)
    rows = []
    for f in names:
        rec = after[f]["frames_received"] - before[f]["frames_received"]
        drop = after[f]["frames_dropped"] - before[f]["frames_dropped"]
        proc = after[f]["frames_processed"] - before[f]["frames_processed"]
        p50, p99 = latency_percentiles(per_feed_lat.get(f, []))
        rows.append(
            {
                "feed": f,
                "processed_fps": proc / elapsed,
                "viewer_fps": counts.get(f, 0) / elapsed,
                "p50_ms": p50,
                "p99_ms": p99,
                "drop_share": drop / rec if rec else None,
            }
        )
    all_lat = [v for lst in per_feed_lat.values() for v in lst]
    p50, p99 = latency_percentiles(all_lat)
    return {
        "governed": governed,
        "feeds": rows,
        "total_fps": sum(r["processed_fps"] for r in rows),
        "p50_ms": p50,
        "p99_ms": p99,
        "cpu_pct": cpu,
        "rss_mb": rss,
        "capacity": after_doc["capacity"],
    }


class _PerFeedViewer(_Viewer):
    """The e2e viewer, keeping latencies per feed."""

    def __init__(self, transport: Any, feeds: Sequence[str]) -> None:
        from service.transport import Message
        from service.transport.wire import parse_header

        self._plock = threading.Lock()
        self.per_feed: dict[str, list[float]] = {f: [] for f in feeds}
        self.on = False
        self.seen: dict[str, int] = dict.fromkeys(feeds, 0)

        def make(feed: str) -> Any:
            def on_frame(msg: Message) -> None:
                now = time.time()
                if not self.on:
                    return
                ts = parse_header(msg.attachment).ts
                with self._plock:
                    self.seen[feed] += 1
                    if ts is not None:
                        self.per_feed[feed].append((now - ts) * 1e3)

            return on_frame

        for feed in feeds:
            transport.subscribe(f"stillpoint/{feed}/stabilized", make(feed))

    def start(self) -> None:
        with self._plock:
            self.per_feed = {f: [] for f in self.per_feed}
            self.seen = dict.fromkeys(self.seen, 0)
            self.on = True

    def stop(self) -> tuple[dict[str, int], dict[str, list[float]]]:  # type: ignore[override]
        with self._plock:
            self.on = False
            return dict(self.seen), {k: list(v) for k, v in self.per_feed.items()}


def rest(
    governed: bool, clients: int, warmup: float, duration: float, interval: float = 0.0
) -> dict[str, Any]:
    """4 x 720p25 and ``clients`` concurrent REST clients (each pausing ``interval`` s
    between requests; 0: closed loop, as fast as answers come); p50/p99 per route."""
    from service.transport import Transport
    from service.transport.config import loopback_options

    loads = [FeedLoad(f"r{i}", 1280, 720, 25.0) for i in range(4)]
    names = [load.feed for load in loads]
    run = start(loads, governed)
    ctx = mp.get_context("spawn")
    try:
        with Transport(loopback_options(run.zenoh_port, listen=False)) as transport:
            viewer = _PerFeedViewer(transport, names)  # feeds render and publish
            time.sleep(0.5)
            run.pub_conn.send("go")
            time.sleep(warmup)
            viewer.start()
            before = {s["id"]: s for s in run.stats()["feeds"]}
            conn, child = ctx.Pipe()
            load = ctx.Process(
                target=_rest_main,
                args=(
                    f"http://127.0.0.1:{run.api_port}",
                    names,
                    clients,
                    duration,
                    interval,
                    child,
                ),
            )
            t0 = time.perf_counter()
            load.start()
            if not conn.poll(duration + 120):
                raise RuntimeError("the REST load did not finish")
            result = conn.recv()
            load.join(30)
            elapsed = time.perf_counter() - t0
            after = {s["id"]: s for s in run.stats()["feeds"]}
            _, lat = viewer.stop()
    finally:
        stop(run)
    routes = {}
    for name, values in result["times"].items():
        p50, p99 = latency_percentiles(values)
        routes[name] = {
            "requests": len(values),
            "rps": len(values) / elapsed,
            "p50_ms": p50,
            "p99_ms": p99,
            "max_ms": max(values) if values else None,
            "errors": result["errors"][name],
        }
    fps = [(after[f]["frames_processed"] - before[f]["frames_processed"]) / elapsed for f in names]
    all_lat = [v for lst in lat.values() for v in lst]
    f50, f99 = latency_percentiles(all_lat)
    return {
        "governed": governed,
        "routes": routes,
        "feed_fps": fps,
        "frame_p50_ms": f50,
        "frame_p99_ms": f99,
    }


def _threads_fds(pid: int) -> tuple[int, int]:
    threads = 0
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("Threads:"):
                threads = int(line.split()[1])
    return threads, len(os.listdir(f"/proc/{pid}/fd"))


def soak(minutes: float, warmup_min: float, every_s: float) -> dict[str, Any]:
    """4 x 720p25 for ``minutes``; RSS / threads / fds samples and growth after warm-up."""
    from service.transport import Transport
    from service.transport.config import loopback_options

    loads = [FeedLoad(f"s{i}", 1280, 720, 25.0) for i in range(4)]
    names = [load.feed for load in loads]
    run = start(loads, governed=True)
    samples: list[tuple[float, float, int, int]] = []
    try:
        with Transport(loopback_options(run.zenoh_port, listen=False)) as transport:
            viewer = _PerFeedViewer(transport, names)
            time.sleep(0.5)
            run.pub_conn.send("go")
            viewer.start()
            t0 = time.monotonic()
            end = t0 + minutes * 60
            while True:
                now = time.monotonic()
                threads, fds = _threads_fds(run.pid)
                samples.append((now - t0, _rss_mb(run.pid), threads, fds))
                t, rss, th, fd = samples[-1]
                print(f"  soak t={t:6.0f} s  RSS {rss:7.1f} MB  threads {th}  fds {fd}", flush=True)
                if now >= end:
                    break
                time.sleep(min(every_s, max(0.0, end - now)))
            stats = run.stats()["feeds"]
            counts, _ = viewer.stop()
    finally:
        stop(run)
    after = [s for s in samples if s[0] >= warmup_min * 60] or samples
    base = after[0]
    rss_after = [s[1] for s in after]
    return {
        "minutes": minutes,
        "samples": samples,
        "rss_at_warmup_mb": base[1],
        "rss_final_mb": samples[-1][1],
        "rss_max_after_warmup_mb": max(rss_after),
        "rss_growth_pct": 100.0 * (samples[-1][1] - base[1]) / base[1],
        "threads": sorted({s[2] for s in after}),
        "fds": sorted({s[3] for s in after}),
        "processed": {s["id"]: s["frames_processed"] for s in stats},
        "viewer_frames": counts,
    }


def contract(examples: int, seed: int) -> dict[str, Any]:
    """schemathesis --checks all against a fresh ``stillpoint demo``."""
    from tests.api.test_contract import parse_summary, schemathesis_command

    port, zport = _free_port(), _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("STILLPOINT_")}
    demo = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "demo", f"--port={port}", f"--zenoh-port={zport}",
         "--width=320", "--height=180", "--fps=5", "--stats-every=3600"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        key = None
        assert demo.stdout is not None
        for line in demo.stdout:
            if "API key" in line:
                key = line.split()[2]
            if "Ctrl-C to stop" in line:
                break
        assert key is not None, "the demo printed no API key"
        t0 = time.perf_counter()
        run = subprocess.run(
            schemathesis_command(f"http://127.0.0.1:{port}", key, examples, seed),
            cwd=ROOT, capture_output=True, text=True, timeout=3600,
        )  # fmt: skip
        elapsed = time.perf_counter() - t0
    finally:
        demo.terminate()
        demo.wait(30)
    out = run.stdout + run.stderr
    generated, passed = parse_summary(out)
    tail = "\n".join(line for line in out.splitlines() if line.strip())[-3000:]
    return {
        "examples": examples,
        "generated": generated,
        "passed": passed,
        "exit": run.returncode,
        "no_issues": "No issues found" in out,
        "seconds": elapsed,
        "tail": tail,
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.reliability_bench", description=__doc__)
    parser.add_argument("scenario", choices=("overload", "rest", "soak", "contract"))
    parser.add_argument("--feeds", type=int, default=8, help="overload: feeds of 720p25")
    parser.add_argument("--clients", type=int, default=50, help="rest: concurrent clients")
    parser.add_argument(
        "--interval", type=float, default=0.0, help="rest: s each client waits between requests"
    )
    parser.add_argument("--warmup", type=float, default=5.0, help="unmeasured s first")
    parser.add_argument("--duration", type=float, default=20.0, help="measured s")
    parser.add_argument("--minutes", type=float, default=30.0, help="soak: minutes")
    parser.add_argument("--soak-warmup", type=float, default=3.0, help="soak: warm-up minutes")
    parser.add_argument("--every", type=float, default=30.0, help="soak: s between samples")
    parser.add_argument("--examples", type=int, default=300, help="contract: per operation")
    parser.add_argument("--seed", type=int, default=1, help="contract: schemathesis seed")
    parser.add_argument("--only", choices=("governed", "ungoverned"), help="one variant")
    parser.add_argument("--slots", type=int, help="governed: frames in flight (default: CPUs)")
    parser.add_argument("--feed-nice", type=int, default=10, help="governed: feed thread nice")
    parser.add_argument("--switch-ms", type=float, help="the service's GIL switch interval, ms")
    parser.add_argument("--json", help="also write the results to this file")
    args = parser.parse_args(argv)
    global SLOTS, FEED_NICE, SWITCH_MS
    SLOTS, FEED_NICE, SWITCH_MS = args.slots, args.feed_nice, args.switch_ms
    print(f"reliability bench {args.scenario}: {os.cpu_count()} CPUs", flush=True)
    variants = [
        v == "governed" for v in ((args.only,) if args.only else ("governed", "ungoverned"))
    ]
    results: list[dict[str, Any]] = []
    if args.scenario == "overload":
        for governed in variants:
            r = overload(governed, args.feeds, args.warmup, args.duration)
            results.append(r)
            name = "governed" if governed else "ungoverned"
            print(
                f"{name}: {args.feeds} x 720p25, total {r['total_fps']:.1f} fps processed, "
                f"added latency p50 {_fmt(r['p50_ms'])} / p99 {_fmt(r['p99_ms'])} ms, "
                f"CPU {r['cpu_pct']:.0f} %, RSS {r['rss_mb']:.0f} MB, capacity {r['capacity']}",
                flush=True,
            )
            for row in r["feeds"]:
                share = row["drop_share"]
                print(
                    f"   {row['feed']:5s} {row['processed_fps']:5.1f} fps  p50 "
                    f"{_fmt(row['p50_ms'])} ms  p99 {_fmt(row['p99_ms'])} ms  drops "
                    f"{_fmt(None if share is None else 100 * share)} %",
                    flush=True,
                )
    elif args.scenario == "rest":
        for governed in variants:
            r = rest(governed, args.clients, args.warmup, args.duration, args.interval)
            results.append(r)
            name = "governed" if governed else "ungoverned"
            pace = f", {args.interval:g} s between requests" if args.interval else ", closed loop"
            print(
                f"{name}: {args.clients} REST clients{pace} + 4 x 720p25 (feeds "
                + ", ".join(f"{v:.1f}" for v in r["feed_fps"])
                + f" fps, frame latency p50 {_fmt(r['frame_p50_ms'])} / p99 "
                f"{_fmt(r['frame_p99_ms'])} ms)",
                flush=True,
            )
            for route, v in r["routes"].items():
                print(
                    f"   {route:8s} {v['requests']:6d} requests ({v['rps']:.0f}/s)  p50 "
                    f"{_fmt(v['p50_ms'])} ms  p99 {_fmt(v['p99_ms'])} ms  max "
                    f"{_fmt(v['max_ms'])} ms  errors {v['errors']}  (target p99 <= 100 ms)",
                    flush=True,
                )
    elif args.scenario == "soak":
        r = soak(args.minutes, args.soak_warmup, args.every)
        results.append(r)
        print(
            f"soak {args.minutes:.0f} min: RSS {r['rss_at_warmup_mb']:.1f} MB after warm-up -> "
            f"{r['rss_final_mb']:.1f} MB ({r['rss_growth_pct']:+.1f} %, max "
            f"{r['rss_max_after_warmup_mb']:.1f}), threads {r['threads']}, fds {r['fds']}, "
            f"processed {r['processed']}",
            flush=True,
        )
    else:
        r = contract(args.examples, args.seed)
        results.append(r)
        print(r["tail"], flush=True)
        print(
            f"contract: {r['generated']} cases generated, {r['passed']} passed, exit {r['exit']}, "
            f"{'no issues' if r['no_issues'] else 'ISSUES FOUND'}, {r['seconds']:.0f} s",
            flush=True,
        )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2, default=str)
    return 0


if __name__ == "__main__":
    sys.exit(main())
