"""End-to-end benchmark over zenoh on loopback: ``python -m bench.e2e_bench``.

Three processes, as in a deployment: the **service** (Transport + FeedManager, the real
engine, default method combi-per), a **publisher** (pre-encoded JPEG frames of a
synthetic hovering-drone clip, played back and forth, each stamped with ``time.time()``
at publish), and this process as the **viewer** (subscribes to the stabilized frames).
Scenarios:

0. zenoh alone (no service): delivery and latency of 1080p JPEG at 100 fps and of
   raw BGR8 1080p at 25 fps, over shared memory and over TCP, default settings;
1. one 1080p feed published at ``--max-rate`` (default 100 fps): sustained throughput;
2. one 1080p feed at 25 fps: drops and added latency;
3. four 720p feeds at 25 fps each.

Per scenario, after ``--warmup`` s: frames/s received by the viewer, frames dropped by
the service (latest-frame-wins) and rejected, added latency p50/p99 = viewer reception
of the stabilized frame - publish timestamp of its input frame, service CPU (100 % =
one core) and RSS. ``--soak MIN`` then runs scenario 3 for MIN minutes and prints the
service RSS every 30 s (target: flat). A cost breakdown first times, one frame at a
time in this process (on OpenCV's own pool), 1080p JPEG decode,
engine ``process`` (estimate + render) and JPEG encode: their sum is the serial per-frame
cost the pipelined service is compared to, and the loop's CPU time per frame bounds what
the cores can do with that work at all. The CPU floor follows: every stage of a frame as
the worker calls it, each on one thread with OpenCV on one thread (1080p alternated frame
by frame with the serial loop, then 720p), summed for a watched and an unwatched frame:
``cpus * 1000 / floor`` frames/s is the most the cores can do, in frames/s, in feeds of
25 fps, and as a multiple of the serial rate (docs/DEPLOY.md, "What the cores can hold").

All figures come from a synthetic clip, on whatever else this machine is running.
"""

from __future__ import annotations

import argparse
import itertools
import json
import multiprocessing as mp
import os
import socket
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from service.feeds.stats import latency_percentiles

TARGETS = {
    "1080p max": "sustained >= 50 fps",
    "1080p25": "0 drops, p99 added latency <= 40 ms",
    "4x720p25": "real time (4 x 25 fps), 0 drops, RSS <= 400 MB",
}


@dataclass(frozen=True)
class FeedLoad:
    """One published feed: frame size (px), publish rate (frames/s)."""

    feed: str
    width: int
    height: int
    fps: float
    raw: bool = False  # publish BGR8 raw frames instead of JPEG (transport check only)


@dataclass
class ScenarioResult:
    name: str
    feeds: int
    published_fps: float
    received_fps: float
    dropped: int
    rejected: int
    lat_p50_ms: float | None
    lat_p99_ms: float | None
    cpu_pct: float
    rss_mb: float
    peak_rss_mb: float
    per_feed_fps: list[float] = field(default_factory=list)


# ---- /proc sampling (Linux) ----------------------------------------------------------
def _cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _rss_mb(pid: int, key: str = "VmRSS") -> float:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _clip_jpegs(width: int, height: int, n: int, seed: int) -> list[bytes]:
    """``n`` JPEG frames (quality 85) of a windy synthetic clip, played back and forth."""
    import cv2

    from service.sim.synthetic import SceneConfig, SyntheticClip

    clip = SyntheticClip(
        SceneConfig.windy(width=width, height=height, n_frames=n, fps=25.0, seed=seed)
    )
    jpegs = [
        bytes(cv2.imencode(".jpg", clip.frame(i), [cv2.IMWRITE_JPEG_QUALITY, 85])[1])
        for i in range(n)
    ]
    return jpegs + jpegs[-2:0:-1]


# ---- service process -------------------------------------------------------------------
def _service_main(
    port: int, feeds: list[str], method: str, conn: Connection, switch_ms: float | None = None
) -> None:
    if switch_ms is not None:
        sys.setswitchinterval(switch_ms / 1e3)
    from pydantic import TypeAdapter

    from service.runtime.threads import (
        DEFAULT_BLAS_THREADS,
        DEFAULT_OPENCV_THREADS,
        OpenCvThreads,
        limit_threads,
    )

    # as `stillpoint serve` runs its feeds (STILLPOINT_BLAS_THREADS: 0 measures without
    # its limit; STILLPOINT_OPENCV_THREADS: auto, 0 for OpenCV's default, or N threads)
    opencv = os.environ.get("STILLPOINT_OPENCV_THREADS", DEFAULT_OPENCV_THREADS)
    limit_threads(
        int(os.environ.get("STILLPOINT_BLAS_THREADS", DEFAULT_BLAS_THREADS)),
        TypeAdapter(OpenCvThreads).validate_python(opencv),
    )
    from service.engine.config import EngineConfig, Method
    from service.feeds import FeedManager
    from service.feeds.models import FeedSpec
    from service.transport import Transport
    from service.transport.config import loopback_options

    with (
        Transport(loopback_options(port, listen=True)) as transport,
        FeedManager(transport) as mgr,
    ):
        for feed in feeds:
            mgr.create(FeedSpec(id=feed, engine=EngineConfig(method=Method(method))))
        conn.send("ready")
        while True:
            cmd = conn.recv()
            if cmd == "stats":
                conn.send([s.model_dump(mode="json") for s in mgr.all_stats()])
            else:
                break
    conn.send("stopped")


# ---- publisher process -----------------------------------------------------------------
def _publisher_main(
    port: int,
    loads: list[FeedLoad],
    n_frames: int,
    conn: Connection,
    listen: bool = False,
    shm: bool | None = None,
) -> None:
    import cv2

    from service.transport import Channel, FrameHeader, Transport
    from service.transport.config import loopback_options

    clips: dict[tuple[int, int, bool], list[bytes]] = {}
    for load in loads:
        key = (load.width, load.height, load.raw)
        if key not in clips:
            jpegs = _clip_jpegs(load.width, load.height, n_frames if not load.raw else 6, 1)
            clips[key] = (
                [np.asarray(cv2.imdecode(np.frombuffer(j, np.uint8), 1)).tobytes() for j in jpegs]
                if load.raw
                else jpegs
            )
    stop = threading.Event()
    sent = dict.fromkeys((load.feed for load in loads), 0)
    options = loopback_options(port, listen=listen).model_copy(update={"shared_memory": shm})
    with Transport(options) as transport:
        pubs = {
            load.feed: transport.publisher(f"stillpoint/{load.feed}/raw", Channel.FRAMES)
            for load in loads
        }
        conn.send("ready")
        assert conn.recv() == "go"

        def pump(load: FeedLoad) -> None:
            payloads = clips[(load.width, load.height, load.raw)]
            pub, period = pubs[load.feed], 1.0 / load.fps
            encoding = "video/raw;bgr8" if load.raw else "image/jpeg"
            due = time.perf_counter()
            i = 0
            while not stop.is_set():
                header = FrameHeader(
                    index=i,
                    ts=time.time(),
                    width=load.width if load.raw else None,
                    height=load.height if load.raw else None,
                ).to_bytes()
                pub.put(payloads[i % len(payloads)], encoding=encoding, attachment=header)
                i += 1
                sent[load.feed] = i
                due += period
                delay = due - time.perf_counter()
                if delay > 0:
                    stop.wait(delay)
                elif delay < -0.5:
                    due = time.perf_counter()

        threads = [threading.Thread(target=pump, args=(load,), daemon=True) for load in loads]
        for t in threads:
            t.start()
        conn.recv()  # "stop"
        stop.set()
        for t in threads:
            t.join(5)
    conn.send(sent)


# ---- viewer (this process) -------------------------------------------------------------
class _Viewer:
    """Counts stabilized frames per feed and their added latency (reception - source ts)."""

    def __init__(self, transport: Any, feeds: Sequence[str], suffix: str = "stabilized") -> None:
        from service.transport import Message
        from service.transport.wire import parse_header

        self._lock = threading.Lock()
        self.recording = False
        self.counts = dict.fromkeys(feeds, 0)
        self.latencies: list[float] = []
        self.total = 0

        def make(feed: str) -> Any:
            def on_frame(msg: Message) -> None:
                now = time.time()
                self.total += 1
                if not self.recording:
                    return
                ts = parse_header(msg.attachment).ts
                with self._lock:
                    self.counts[feed] += 1
                    if ts is not None:
                        self.latencies.append((now - ts) * 1e3)

            return on_frame

        for feed in feeds:
            transport.subscribe(f"stillpoint/{feed}/{suffix}", make(feed))

    def start(self) -> None:
        with self._lock:
            self.counts = dict.fromkeys(self.counts, 0)
            self.latencies = []
            self.recording = True

    def stop(self) -> tuple[dict[str, int], list[float]]:
        with self._lock:
            self.recording = False
            return dict(self.counts), list(self.latencies)


def run_scenario(
    name: str, loads: list[FeedLoad], *, method: str, warmup: float, duration: float,
    n_frames: int, soak_minutes: float = 0.0, switch_ms: float | None = None,
) -> ScenarioResult:  # fmt: skip
    """Run one scenario in fresh service and publisher processes."""
    from service.transport import Transport
    from service.transport.config import loopback_options

    ctx = mp.get_context("spawn")
    port = _free_port()
    feeds = [load.feed for load in loads]
    svc_conn, svc_child = ctx.Pipe()
    service = ctx.Process(target=_service_main, args=(port, feeds, method, svc_child, switch_ms))
    service.start()
    assert svc_conn.recv() == "ready"
    pub_conn, pub_child = ctx.Pipe()
    pub = ctx.Process(target=_publisher_main, args=(port, loads, n_frames, pub_child))
    pub.start()
    try:
        with Transport(loopback_options(port, listen=False)) as transport:
            viewer = _Viewer(transport, feeds)
            assert pub_conn.recv() == "ready"
            time.sleep(0.5)  # let the routes settle
            pub_conn.send("go")
            time.sleep(warmup)
            svc_conn.send("stats")
            before = {s["id"]: s for s in svc_conn.recv()}
            cpu0 = _cpu_seconds(service.pid or 0)
            viewer.start()
            t0 = time.perf_counter()
            if soak_minutes > 0:
                _soak(service.pid or 0, soak_minutes)
            else:
                time.sleep(duration)
            elapsed = time.perf_counter() - t0
            counts, lat = viewer.stop()
            cpu = (_cpu_seconds(service.pid or 0) - cpu0) / elapsed * 100
            rss, peak = _rss_mb(service.pid or 0), _rss_mb(service.pid or 0, "VmHWM")
            svc_conn.send("stats")
            after = {s["id"]: s for s in svc_conn.recv()}
        pub_conn.send("stop")
        pub_conn.recv()  # the publisher's per-feed counts: it has stopped
    finally:
        svc_conn.send("stop")
        service.join(20)
        pub.join(20)
        for proc in (service, pub):
            if proc.is_alive():
                proc.terminate()
    dropped = sum(after[f]["frames_dropped"] - before[f]["frames_dropped"] for f in feeds)
    rejected = sum(after[f]["frames_rejected"] - before[f]["frames_rejected"] for f in feeds)
    p50, p99 = latency_percentiles(lat)
    return ScenarioResult(
        name=name,
        feeds=len(loads),
        published_fps=sum(load.fps for load in loads),
        received_fps=sum(counts.values()) / elapsed,
        dropped=dropped,
        rejected=rejected,
        lat_p50_ms=p50,
        lat_p99_ms=p99,
        cpu_pct=cpu,
        rss_mb=rss,
        peak_rss_mb=peak,
        per_feed_fps=[counts[f] / elapsed for f in feeds],
    )


@dataclass
class DeliveryResult:
    name: str
    sent: int
    received: int
    lat_p50_ms: float | None
    lat_p99_ms: float | None


def transport_delivery(
    name: str, load: FeedLoad, duration: float, shm: bool | None = None
) -> DeliveryResult:
    """zenoh alone, default settings: a publisher process puts ``load`` for ``duration`` s
    to a subscriber in this process; delivered / sent and transport latency."""
    from service.transport import Transport
    from service.transport.config import loopback_options

    ctx = mp.get_context("spawn")
    port = _free_port()
    pub_conn, pub_child = ctx.Pipe()
    pub = ctx.Process(target=_publisher_main, args=(port, [load], 12, pub_child, True, shm))
    pub.start()
    try:
        assert pub_conn.recv() == "ready"
        options = loopback_options(port, listen=False).model_copy(update={"shared_memory": shm})
        with Transport(options) as transport:
            viewer = _Viewer(transport, [load.feed], suffix="raw")
            time.sleep(1.0)  # let the route settle before the first put
            viewer.start()
            pub_conn.send("go")
            time.sleep(duration)
            pub_conn.send("stop")
            sent = pub_conn.recv()[load.feed]
            time.sleep(0.5)  # in flight
            counts, lat = viewer.stop()
    finally:
        pub.join(20)
        if pub.is_alive():
            pub.terminate()
    return DeliveryResult(name, sent, counts[load.feed], *latency_percentiles(lat))


def _soak(pid: int, minutes: float) -> None:
    end = time.monotonic() + minutes * 60
    samples: list[float] = []
    t0 = time.monotonic()
    while time.monotonic() < end:
        samples.append(_rss_mb(pid))
        print(f"  soak t={time.monotonic() - t0:6.0f} s  RSS {samples[-1]:7.1f} MB", flush=True)
        time.sleep(min(30.0, max(0.0, end - time.monotonic())))
    samples.append(_rss_mb(pid))
    if len(samples) >= 3:
        half = len(samples) // 2
        print(
            f"  soak RSS first half mean {np.mean(samples[:half]):.1f} MB, "
            f"second half mean {np.mean(samples[half:]):.1f} MB, "
            f"min {min(samples):.1f}, max {max(samples):.1f}",
            flush=True,
        )


# ---- serial cost breakdown ------------------------------------------------------------
STAGES = ("decode", "decode grey", "prepare", "estimate", "render", "encode", "quality")
WATCHED = ("decode", "prepare", "estimate", "render", "encode", "quality")
UNWATCHED = ("decode grey", "prepare", "estimate", "quality")


class _Floor:
    """One frame's stages as a feed's worker calls them (``decode_frame`` in colour and in
    grey, ``Stabilizer.prepare`` / ``estimate`` / ``render``, ``encode_frame``, the online
    quality meter), each timed by the CPU time of the calling thread with OpenCV on one
    thread and no band pool: their sum is the least CPU a watched or unwatched frame costs,
    before any transport, threading or bookkeeping."""

    def __init__(self, method: str, width: int, height: int) -> None:
        from service.engine import Stabilizer
        from service.engine.config import EngineConfig, Method
        from service.quality import FeedQualityMeter

        self.size = (width, height)
        self.stab = Stabilizer(EngineConfig(method=Method(method)))
        self.meter = FeedQualityMeter()
        self.times: dict[str, list[float]] = {k: [] for k in STAGES}

    def frame(self, data: bytes, record: bool) -> None:
        import cv2

        from service.engine.bands import BAND_POOL
        from service.transport.wire import decode_frame, encode_frame

        threads, bands = cv2.getNumThreads(), BAND_POOL.threads
        cv2.setNumThreads(1)
        BAND_POOL.configure(0)
        clock = time.thread_time
        try:
            t = [clock()]
            image = decode_frame(data, "image/jpeg").image
            t.append(clock())
            decode_frame(data, "image/jpeg", gray=True)
            t.append(clock())
            prepared = self.stab.prepare(image)
            t.append(clock())
            res = self.stab.estimate(image, prepared)
            t.append(clock())
            res = self.stab.render(image, res)
            t.append(clock())
            encode_frame(res.output if res.output is not None else image, jpeg_quality=85)
            t.append(clock())
            self.meter.update(self.meter.small_gray(prepared.gray), res.warp, self.size)
            t.append(clock())
        finally:
            cv2.setNumThreads(threads)
            BAND_POOL.configure(bands)
        if record:
            for k, (a, b) in zip(STAGES, itertools.pairwise(t), strict=True):
                self.times[k].append((b - a) * 1e3)

    def medians(self) -> dict[str, float]:
        out = {k: float(np.median(v)) for k, v in self.times.items()}
        out["watched_ms"] = sum(out[k] for k in WATCHED)
        out["unwatched_ms"] = sum(out[k] for k in UNWATCHED)
        return out


def stage_floor(method: str, width: int, height: int, n: int = 40) -> dict[str, float]:
    """:class:`_Floor`'s median CPU ms per stage of ``n`` frames, and their sums
    (``watched_ms``, ``unwatched_ms``): ``cpus * 1000 / sum`` frames/s is what the cores
    can do with that work at all."""
    floor = _Floor(method, width, height)
    for i, data in enumerate(_clip_jpegs(width, height, n // 2 + 1, seed=1)[:n]):
        floor.frame(data, record=i >= 5)  # past the reference's first frames
    return floor.medians()


def cost_breakdown(method: str, n: int = 40) -> tuple[dict[str, float], dict[str, float]]:
    """Median ms per 1080p frame of decode, engine process, encode, one frame at a time on
    OpenCV's own pool (the fastest way to do one frame at a time; the service's
    ``STILLPOINT_OPENCV_THREADS`` is not applied here), and the CPU time of that loop per
    frame (``time.process_time``: every thread of this process), so the best the 2 cores
    can do with that work is ``cpus * 1000 / cpu_ms`` frames/s. Each frame is then
    taken through :class:`_Floor` too, alternated with the serial loop so that the two
    see the machine at the same speed; the second dict is the floor's
    (:func:`stage_floor`)."""
    import cv2

    from service.engine import Stabilizer
    from service.engine.config import EngineConfig, Method

    jpegs = _clip_jpegs(1920, 1080, n // 2 + 1, seed=1)[:n]
    stab = Stabilizer(EngineConfig(method=Method(method)))
    floor = _Floor(method, 1920, 1080)
    dec, eng, enc = [], [], []
    cpu = 0.0
    for i, data in enumerate(jpegs):
        c0 = time.process_time()
        t0 = time.perf_counter()
        img = np.asarray(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), np.uint8)
        t1 = time.perf_counter()
        res = stab.process(img, render=True)
        t2 = time.perf_counter()
        rendered = res.output if res.output is not None else img
        cv2.imencode(".jpg", rendered, [cv2.IMWRITE_JPEG_QUALITY, 85])
        t3 = time.perf_counter()
        cpu += time.process_time() - c0
        dec.append(t1 - t0)
        eng.append(t2 - t1)
        enc.append(t3 - t2)
        floor.frame(data, record=i >= 5)
    out = {
        "cpu_ms": cpu / len(jpegs) * 1e3,
        "jpeg_kb": float(np.mean([len(j) for j in jpegs]) / 1024),
        "decode_ms": float(np.median(dec) * 1e3),
        "engine_ms": float(np.median(eng) * 1e3),
        "encode_ms": float(np.median(enc) * 1e3),
    }
    out["serial_ms"] = out["decode_ms"] + out["engine_ms"] + out["encode_ms"]
    out["serial_fps"] = 1e3 / out["serial_ms"]
    return out, floor.medians()


def _fmt(v: float | None, spec: str = ".1f") -> str:
    return "-" if v is None else format(v, spec)


def _print_floor(label: str, floor: dict[str, float], serial_fps: float | None = None) -> None:
    cpus = os.cpu_count() or 1
    watched, unwatched = 1e3 * cpus / floor["watched_ms"], 1e3 * cpus / floor["unwatched_ms"]
    print(
        f"{label} CPU floor per frame, one thread each: decode {floor['decode']:.1f} (grey "
        f"{floor['decode grey']:.1f}), "
        + ", ".join(f"{k} {floor[k]:.1f}" for k in STAGES[2:])
        + f" ms; watched {floor['watched_ms']:.1f} ms (on {cpus} cores at most {watched:.1f}"
        f" frames/s = {watched / 25:.2f} feeds of 25 fps"
        + (f", {watched / serial_fps:.2f}x the serial rate" if serial_fps else "")
        + f"), unwatched {floor['unwatched_ms']:.1f} ms (at most {unwatched / 25:.2f} feeds of"
        " 25 fps)",
        flush=True,
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.e2e_bench", description=__doc__)
    parser.add_argument("--duration", type=float, default=15.0, help="measured s per scenario")
    parser.add_argument("--warmup", type=float, default=3.0, help="unmeasured s first")
    parser.add_argument("--max-rate", type=float, default=100.0, help="fps of the max scenario")
    parser.add_argument("--method", default="combi-per", help="engine method (default combi-per)")
    parser.add_argument("--frames", type=int, default=60, help="distinct clip frames")
    parser.add_argument(
        "--only", choices=("transport", "max", "25", "4x720"), action="append", help="repeatable"
    )
    parser.add_argument("--soak", type=float, default=0.0, metavar="MIN", help="soak minutes")
    parser.add_argument(
        "--switch-interval",
        type=float,
        metavar="MS",
        help="the service process's GIL switch interval (Python default 5 ms)",
    )
    parser.add_argument("--json", help="also write the results to this file")
    args = parser.parse_args(argv)

    print(f"e2e bench: method {args.method}, {os.cpu_count()} CPUs, synthetic clip", flush=True)
    costs, floor_1080 = cost_breakdown(args.method)
    print(
        f"1080p serial cost per frame (this process, one frame at a time): JPEG "
        f"{costs['jpeg_kb']:.0f} KB, decode {costs['decode_ms']:.1f} ms + engine "
        f"{costs['engine_ms']:.1f} ms + encode {costs['encode_ms']:.1f} ms = "
        f"{costs['serial_ms']:.1f} ms ({costs['serial_fps']:.1f} fps serial); CPU time "
        f"{costs['cpu_ms']:.1f} ms per frame (OpenCV's threads included): on "
        f"{os.cpu_count()} cores at most {(os.cpu_count() or 1) * 1e3 / costs['cpu_ms']:.1f} fps",
        flush=True,
    )
    floors = {
        "1080p": floor_1080,
        "720p": stage_floor(args.method, 1280, 720),
    }
    _print_floor("1080p", floors["1080p"], costs["serial_fps"])
    _print_floor("720p ", floors["720p"])
    scenarios = {
        "max": ("1080p max", [FeedLoad("f1080max", 1920, 1080, args.max_rate)]),
        "25": ("1080p25", [FeedLoad("f1080", 1920, 1080, 25.0)]),
        "4x720": ("4x720p25", [FeedLoad(f"f720-{i}", 1280, 720, 25.0) for i in range(4)]),
    }
    results: list[ScenarioResult] = []
    deliveries: list[DeliveryResult] = []
    if not args.only or "transport" in args.only:
        for name, load, shm in (
            ("zenoh 1080p JPEG @ 100 fps, shm", FeedLoad("tj", 1920, 1080, 100.0), True),
            ("zenoh 1080p JPEG @ 100 fps, tcp", FeedLoad("tj", 1920, 1080, 100.0), False),
            ("zenoh 1080p BGR8 6.2 MB @ 25 fps, shm", FeedLoad("tr", 1920, 1080, 25.0, True), True),
            (
                "zenoh 1080p BGR8 6.2 MB @ 25 fps, tcp",
                FeedLoad("tr", 1920, 1080, 25.0, True),
                False,
            ),
        ):
            d = transport_delivery(name, load, min(args.duration, 10.0), shm)
            deliveries.append(d)
            print(
                f"{name}: delivered {d.received}/{d.sent} "
                f"({100.0 * d.received / max(d.sent, 1):.1f} %), transport latency p50 "
                f"{_fmt(d.lat_p50_ms, '.2f')} / p99 {_fmt(d.lat_p99_ms, '.2f')} ms",
                flush=True,
            )
    for key in [k for k in (args.only or list(scenarios)) if k in scenarios]:
        name, loads = scenarios[key]
        res = run_scenario(
            name, loads, method=args.method, warmup=args.warmup, duration=args.duration,
            n_frames=args.frames, switch_ms=args.switch_interval,
        )  # fmt: skip
        results.append(res)
        ratio = res.received_fps / costs["serial_fps"] if key == "max" else None
        print(
            f"{name:10s} published {res.published_fps:6.1f} fps  received {res.received_fps:6.1f}"
            f" fps  dropped {res.dropped:5d}  rejected {res.rejected}  added latency p50 "
            f"{_fmt(res.lat_p50_ms)} / p99 {_fmt(res.lat_p99_ms)} ms  service CPU "
            f"{res.cpu_pct:5.0f} %  RSS {res.rss_mb:6.1f} MB (peak {res.peak_rss_mb:.1f})"
            + (
                f"  [{ratio:.2f}x serial; CPU {10.0 * res.cpu_pct / res.received_fps:.1f} ms "
                f"per frame]"
                if ratio is not None and res.received_fps > 0
                else ""
            )
            + f"  target: {TARGETS[name]}",
            flush=True,
        )
        if res.feeds > 1:
            print("           per feed fps: " + ", ".join(f"{v:.1f}" for v in res.per_feed_fps))
    if args.soak > 0:
        print(f"soak: 4x720p25 for {args.soak:.0f} min", flush=True)
        name, loads = scenarios["4x720"]
        res = run_scenario(
            "4x720p25 soak", loads, method=args.method, warmup=args.warmup, duration=0.0,
            n_frames=args.frames, soak_minutes=args.soak, switch_ms=args.switch_interval,
        )  # fmt: skip
        results.append(res)
        print(
            f"soak: received {res.received_fps:.1f} fps, dropped {res.dropped}, "
            f"RSS {res.rss_mb:.1f} MB (peak {res.peak_rss_mb:.1f})",
            flush=True,
        )
    if args.json:
        with open(args.json, "w") as fh:
            doc = {
                "costs": costs,
                "floors": floors,
                "transport": [asdict(d) for d in deliveries],
                "scenarios": [asdict(r) for r in results],
            }
            json.dump(doc, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
