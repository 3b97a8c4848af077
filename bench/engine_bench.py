"""Engine benchmark: the paper's Tables 1-2-3 (fd, mpvd, fgr) for every ``Method``, the
ground-truth registration error on a synthetic clip, and engine throughput.

Run ``make bench-engine`` (= ``python -m bench.engine_bench``); ``--quick`` for a smoke run,
``--json OUT`` to keep the numbers. Sequences:

1. A synthetic hovering clip (default 1920x1080, 3000 frames at 25 fps, ``windy`` preset: drift,
   sway, vibration, gusts, two yaw turns, an altitude change; 30 moving cars), textured with a
   real orthophoto from ``<shared>/aerial`` when present, else the procedural texture.
   Frames are rendered on the fly (deterministic, ~5 ms each), never stored.
2. A low-altitude synthetic clip (768x432, 400 frames at 12.5 fps, ``low_altitude`` preset:
   a 30 m wide view where a few slow cars cover a large share of the frame, auto-exposure
   swings), procedural texture: a ground-truth stand-in for the real clip.
3. The real clip ``<shared>/media/topdown_parkinglot_intel_768x432.mp4`` (skipped if absent).

Inputs are the evaluation's clip sources (``service.evaluation.clips``) and every setting
sees the same frames through the evaluation's lockstep loop
(``service.evaluation.runner.lockstep``: over frames and, inside, over settings).
fd / mpvd / fgr are computed on the warped *input* at processing resolution (576 px wide,
:class:`service.quality.MetricWarper`), fd reported in full-res px. Throughput is the
wall time of ``Stabilizer.process(frame, render=True)`` (estimation plus the full-resolution
warp) summed over the clip; the baseline is a bare ``cv2.warpPerspective`` of the same frame
with the same warp, timed in the same loop. A dedicated timing pass then runs one setting
(CombiPer) on 100 pre-rendered frames (played back and forth, 600 frames): sequential
``process``, the engine's ``PipelinedStabilizer`` (stages overlapped on threads), and the bare
warp, with their ratio. Last, a look-away pass (``--look-away-frames``): the reference
view, then another scene (a camera turned elsewhere: the reference out of view, so the
engine coasts, then is lost), then the reference view again, with the cost of
``Stabilizer.estimate`` per frame by lock state against the locked frames of the same run,
and the frames it takes to re-lock.
Timings on a shared machine are noisy.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from service.arrays import F64, U8
from service.engine import FrameResult, PipelinedStabilizer, Stabilizer
from service.engine.config import EngineConfig, Method
from service.engine.result import LockState
from service.evaluation.clips import Profile, Source, SyntheticSpec, open_source, video_source
from service.evaluation.meter import Timing
from service.evaluation.runner import lockstep
from service.media.shared import find_shared_dir
from service.quality import MetricWarper, QualityMeter, registration_error
from service.runtime.threads import (
    DEFAULT_BLAS_THREADS,
    DEFAULT_OPENCV_THREADS,
    OpenCvPool,
    limit_blas,
)

REAL_CLIP = "media/topdown_parkinglot_intel_768x432.mp4"
# (file in <shared>/aerial, approximate ground sampling distance in m/px, from SOURCES.md)
AERIAL = (
    ("campus_roundabout_orthophoto_cropped_2612x3940.jpg", 0.125),
    ("park_loop_road_parking_dji_4000x2250.jpg", 0.017),
    ("urban_street_parking_kite_2304x1536.jpg", 0.09),
)
PRESETS: dict[str, Profile] = {"calm": "calm", "windy": "windy", "heavy": "heavy_traffic"}


@dataclass
class MethodRun:
    """Everything measured for one setting on one sequence."""

    method: str
    fd: float = math.nan
    fd_median: float = math.nan  # median over frames: robust to occlusion episodes
    mpvd: float = math.nan
    fgr: float = math.nan
    process_s: float = 0.0
    frames: int = 0
    locked: int = 0
    coasting: int = 0
    lost: int = 0
    registration: dict[str, float] | None = None
    warps: list[F64] = field(default_factory=list, repr=False)

    @property
    def fps(self) -> float:
        return self.frames / self.process_s if self.process_s > 0 else math.nan


@dataclass
class SequenceRun:
    name: str
    size: tuple[int, int]
    fps: float
    note: str
    methods: list[MethodRun]
    baseline_s: float = 0.0
    frames: int = 0
    wall_s: float = 0.0

    @property
    def baseline_fps(self) -> float:
        return self.frames / self.baseline_s if self.baseline_s > 0 else math.nan


# ------------------------------------------------------------------------- inputs
def orthophotos(shared: Path | None) -> list[tuple[str, float]]:
    """The orthophotos of :data:`AERIAL` present in ``<shared>/aerial``, (file, m/px)."""
    return [(n, g) for n, g in AERIAL if shared is not None and (shared / "aerial" / n).is_file()]


def synthetic_spec(args: argparse.Namespace, shared: Path | None) -> tuple[SyntheticSpec, str]:
    """The main synthetic clip: ``--texture`` auto (the first orthophoto found, else
    procedural), procedural, or a path. Returns (spec, note)."""
    texture: str | None = None
    gsd: float | None = None
    note = "procedural texture"
    if args.texture == "auto":
        found = orthophotos(shared)
        if found:
            texture, gsd = found[0]
            note = f"real orthophoto aerial/{texture}"
        else:
            note = "procedural texture (no orthophoto found in <shared>/aerial)"
    elif args.texture != "procedural":
        texture, note = args.texture, f"texture {args.texture}"
    spec = SyntheticSpec(
        "synthetic",
        PRESETS[args.preset],
        args.width,
        args.height,
        args.frames,
        texture,
        seed=args.seed,
        gsd_m=gsd,  # one texel per pixel at the reference view: cars to the photo's scale
        scene=(("n_cars", args.cars),),
    )
    return spec, note


def look_away_spec(args: argparse.Namespace, shared: Path | None) -> tuple[SyntheticSpec, str]:
    """Another scene of the main clip's size for the look-away pass: the second orthophoto
    found (the first is the main clip's), else the procedural texture at another seed.
    Returns (spec, note)."""
    found = orthophotos(shared)
    texture, gsd, note = None, None, "a procedural scene"
    if args.texture == "auto" and len(found) > 1:
        texture, gsd = found[1]
        note = f"another scene (aerial/{texture})"
    spec = SyntheticSpec(
        "elsewhere",
        PRESETS[args.preset],
        args.width,
        args.height,
        args.look_away_frames,
        texture,
        seed=args.seed + 1,
        gsd_m=gsd,
        scene=(("n_cars", args.cars),),
    )
    return spec, f"{args.look_away_frames} frames of {note}"


# ------------------------------------------------------------------------- the loop
def run_sequence(
    name: str,
    source: Source,
    methods: Sequence[Method],
    note: str,
    proc_width: int,
    progress: bool,
) -> SequenceRun:
    """Feed every frame to every setting (the evaluation's :func:`lockstep`); returns the
    per-setting measurements. (Computing the metrics on a worker thread, overlapped with the
    engine, was measured slower here: the engine already keeps both cores busy.)"""
    t_start = time.perf_counter()
    size = (source.width, source.height)
    stabs = {m.value: Stabilizer(EngineConfig(method=m)) for m in methods}
    meters = {m.value: QualityMeter(size, proc_width) for m in methods}
    runs = {m.value: MethodRun(m.value) for m in methods}
    timings = {m.value: Timing() for m in methods}
    warper = MetricWarper(size, proc_width)
    base = (Method.COMBI_PER if Method.COMBI_PER in methods else methods[-1]).value
    seq = SequenceRun(name, size, source.fps, note, list(runs.values()))
    small: list[U8] = []

    def before(i: int, frame: U8) -> None:
        small[:] = [warper.downsize(frame)]

    def observe(method: str, i: int, frame: U8, res: FrameResult) -> None:
        warp = np.asarray(res.warp, dtype=np.float64)
        runs[method].warps.append(warp)
        meters[method].update_warped(warper.warp_small(small[0], warp))
        if method == base:
            t0 = time.perf_counter()
            cv2.warpPerspective(frame, warp, size, flags=cv2.INTER_LINEAR)
            seq.baseline_s += time.perf_counter() - t0

    def report(i: int) -> None:
        if progress and (i + 1) % 100 == 0:
            elapsed = time.perf_counter() - t_start
            print(f"  {name}: {i + 1} frames, {elapsed:.0f} s", file=sys.stderr, flush=True)

    seq.frames = lockstep(source.frames(), stabs, observe, timings, before=before, progress=report)
    for m in methods:
        q = meters[m.value].summary()
        c = stabs[m.value].counters
        r = runs[m.value]
        r.process_s, r.frames = timings[m.value].seconds, timings[m.value].frames
        r.fd, r.mpvd, r.fgr = q.fd, q.mpvd, q.fgr
        r.fd_median = float(np.nanmedian(meters[m.value].fd_values)) if r.frames else math.nan
        r.locked, r.coasting, r.lost = c.locked, c.coasting, c.lost
    seq.wall_s = time.perf_counter() - t_start
    return seq


def add_ground_truth(seq: SequenceRun, source: Source) -> None:
    truths = source.ground_truths(seq.frames)
    for r in seq.methods:
        s = registration_error(r.warps, truths, seq.size, seq.fps)
        r.registration = {
            "mean_px": s.mean_px,
            "p95_px": s.p95_px,
            "max_px": s.max_px,
            "drift_px_per_min": s.drift_px_per_min,
            "jitter_rms_px": s.jitter_rms_px,
            "slow_start_px": s.slow_start_px,
            "slow_end_px": s.slow_end_px,
        }


# ------------------------------------------------------------------------- throughput
@dataclass
class Throughput:
    """Dedicated timing pass of one setting on pre-rendered frames (frames/s): the threads
    as the service runs its feeds (``auto``: OpenCV on one thread, each render in one band
    per core), and OpenCV's own pool with each render in one call (``0``)."""

    method: str
    size: tuple[int, int]
    frames: int
    sequential_fps: float
    pipelined_fps: float
    pool_sequential_fps: float
    pool_pipelined_fps: float
    warp_fps: float


def ping_pong(n: int, total: int) -> list[int]:
    """Frame indices 0..n-1, n-2..0, 1.. repeated to ``total``: continuous motion."""
    if n < 2:
        return [0] * total
    cycle = list(range(n)) + list(range(n - 2, 0, -1))
    return [cycle[k % len(cycle)] for k in range(total)]


def _engine_rates(
    frames: Sequence[U8], method: Method, order: Sequence[int]
) -> tuple[float, float, list[F64]]:
    """(sequential, pipelined) frames/s of ``method`` over ``frames[k] for k in order``, and
    the sequential run's warps."""
    stab = Stabilizer(EngineConfig(method=method))
    warps: list[F64] = []
    t0 = time.perf_counter()
    for k in order:
        warps.append(np.asarray(stab.process(frames[k], render=True).warp))
    sequential = len(order) / (time.perf_counter() - t0)
    with PipelinedStabilizer(Stabilizer(EngineConfig(method=method)), render=True) as pipe:
        t0 = time.perf_counter()
        for _frame, _res in pipe.run(frames[k] for k in order):
            pass
        pipelined = len(order) / (time.perf_counter() - t0)
    return sequential, pipelined, warps


def measure_throughput(
    frames: Sequence[U8], method: Method, total: int, size: tuple[int, int]
) -> Throughput:
    """``process(frame, render=True)`` back to back (sequential), the engine's
    :class:`PipelinedStabilizer` (prepare, estimate and render overlapped on threads), each
    with the service's threads and with OpenCV's own pool, and a bare
    ``cv2.warpPerspective`` of the same frames (OpenCV's pool) with the engine's warps."""
    order = ping_pong(len(frames), total)
    pool = OpenCvPool()
    before = cv2.getNumThreads()
    try:
        pool.configure(DEFAULT_OPENCV_THREADS)
        sequential, pipelined, _warps = _engine_rates(frames, method, order)
        cv2.setNumThreads(before)
        pool.configure(0)
        pool_sequential, pool_pipelined, warps = _engine_rates(frames, method, order)
    finally:
        cv2.setNumThreads(before)
        pool.configure(0)
    t0 = time.perf_counter()
    for k, w in zip(order, warps, strict=True):
        cv2.warpPerspective(frames[k], w, size, flags=cv2.INTER_LINEAR)
    warp_only = total / (time.perf_counter() - t0)
    return Throughput(
        method.value,
        size,
        total,
        sequential,
        pipelined,
        pool_sequential,
        pool_pipelined,
        warp_only,
    )


def format_throughput(t: Throughput) -> str:
    w, h = t.size
    return "\n".join(
        [
            f"== throughput: {t.method} at {w}x{h} input, {t.frames} frames (pre-rendered "
            "synthetic frames; estimation + full-resolution warp)",
            "   threads as the service runs feeds (OpenCV on one thread, renders in bands):",
            f"     sequential process(render=True):         {t.sequential_fps:7.1f} frames/s",
            f"     PipelinedStabilizer (stages on threads): {t.pipelined_fps:7.1f} frames/s",
            "   OpenCV's own pool, each render in one call:",
            f"     sequential process(render=True):         {t.pool_sequential_fps:7.1f} frames/s",
            f"     PipelinedStabilizer (stages on threads): {t.pool_pipelined_fps:7.1f} frames/s",
            f"   baseline bare cv2.warpPerspective:           {t.warp_fps:7.1f} frames/s",
            f"   ratio engine / bare warp: sequential {t.sequential_fps / t.warp_fps:.2f}, "
            f"overlapped {t.pipelined_fps / t.warp_fps:.2f} (OpenCV's pool: "
            f"{t.pool_sequential_fps / t.warp_fps:.2f}, {t.pool_pipelined_fps / t.warp_fps:.2f})",
        ]
    )


@dataclass
class LookAway:
    """Per-frame cost of ``Stabilizer.estimate`` while the camera looks elsewhere.

    ms: estimation time per frame (ms), keyed by "phase, lock state"; relock_frames: frames
    after the reference view returned until the first locked one (None: never)."""

    method: str
    size: tuple[int, int]
    away_note: str
    ms: dict[str, list[float]]
    relock_frames: int | None


def measure_look_away(
    ref: Source, away: Source, method: Method, note: str, before: int = 40, after: int = 40
) -> LookAway:
    """``before`` frames of ``ref`` (the reference view), every frame of ``away`` (another
    scene: a camera turned elsewhere, the reference out of view), then ``after`` more of
    ``ref``: what a view that is gone costs, by lock state, against the locked frames of
    the same run, and how soon the engine re-locks when the view is back."""
    assert ref.clip is not None and away.clip is not None
    stab = Stabilizer(EngineConfig(method=method))
    ms: dict[str, list[float]] = {}
    relock: int | None = None
    phases = (
        ("reference view", ref.clip, range(before)),
        ("elsewhere", away.clip, range(away.n_frames)),
        ("back", ref.clip, range(before, before + after)),
    )
    for phase, clip, indices in phases:
        for k, i in enumerate(indices):
            frame = clip.frame(i)
            t0 = time.perf_counter()
            res = stab.estimate(frame)
            dt = (time.perf_counter() - t0) * 1e3
            ms.setdefault(f"{phase}, {res.lock.value}", []).append(dt)
            if phase == "back" and relock is None and res.lock is LockState.LOCKED:
                relock = k
    return LookAway(method.value, (ref.width, ref.height), note, ms, relock)


def format_look_away(r: LookAway) -> str:
    w, h = r.size
    lines = [
        f"== a view that is gone: {r.method} at {w}x{h}, the reference view, then "
        f"{r.away_note}, then the reference view again (SYNTHETIC); Stabilizer.estimate "
        "per frame, ms"
    ]
    for key, v in r.ms.items():
        lines.append(
            f"   {key:<28} {len(v):4d} frames  median {np.median(v):6.1f}  "
            f"mean {np.mean(v):6.1f}  max {np.max(v):6.0f}"
        )
    locked = r.ms.get("reference view, locked", [])
    gone = [x for key, v in r.ms.items() if key.startswith("elsewhere") for x in v]
    if locked and gone:
        lines.append(
            f"   ratio mean elsewhere / mean locked (baseline, same run): "
            f"{np.mean(gone) / np.mean(locked):.1f}"
        )
    back = "never" if r.relock_frames is None else f"after {r.relock_frames} frame(s)"
    lines.append(f"   re-locked {back} of the reference view's return")
    return "\n".join(lines)


# ------------------------------------------------------------------------- report
def _f(v: float, nd: int = 2) -> str:
    return "-" if not math.isfinite(v) else f"{v:.{nd}f}"


def _columns(seq: SequenceRun) -> list[tuple[str, int, int, bool, Any]]:
    """(header, width, decimals, rank by lowest |value|, value of a MethodRun)."""
    base = seq.baseline_fps
    cols: list[tuple[str, int, int, bool, Any]] = [
        ("fd", 8, 2, True, lambda r: r.fd),
        ("fd med", 8, 2, True, lambda r: r.fd_median),
        ("mpvd", 7, 2, True, lambda r: r.mpvd),
        ("fgr%", 7, 2, True, lambda r: 100.0 * r.fgr),
        ("lock%", 7, 1, False, lambda r: 100.0 * r.locked / r.frames if r.frames else math.nan),
        ("fps", 8, 1, False, lambda r: r.fps),
        ("x warp", 8, 2, False, lambda r: r.fps / base if base else math.nan),
    ]
    if any(r.registration for r in seq.methods):

        def g(key: str) -> Any:
            return lambda r: r.registration[key] if r.registration else math.nan

        cols += [
            ("err", 8, 3, True, g("mean_px")),
            ("p95", 8, 3, True, g("p95_px")),
            ("max", 8, 2, True, g("max_px")),
            ("drift/min", 10, 3, True, g("drift_px_per_min")),
            ("jitter", 8, 3, True, g("jitter_rms_px")),
        ]
    return cols


def format_sequence(seq: SequenceRun) -> str:
    """The paper-style table of one sequence; ``*`` marks the best setting of a column."""
    w, h = seq.size
    lines = [
        f"== {seq.name}: {w}x{h}, {seq.frames} frames at {seq.fps:g} fps; {seq.note}",
        f"   (bench wall time {seq.wall_s:.0f} s; fd in full-res px, mpvd in gray levels, "
        "fgr in % of valid pixels, metrics at 576 px wide; fd = mean over frames as in the "
        "paper, fd med = median over frames; fps = in-loop process() rate (see also the "
        "throughput pass); err/p95/max/drift/jitter: "
        "ground-truth registration error in full-res px, drift in px/min)",
    ]
    cols = _columns(seq)
    lines.append(f"{'setting':<13}" + "".join(f"{c[0]:>{c[1] + 1}}" for c in cols))
    best: list[float] = []
    for _, _, nd, rank, fn in cols:
        vals = [abs(float(fn(r))) for r in seq.methods]
        finite = [round(v, nd) for v in vals if math.isfinite(v)]
        best.append(min(finite) if rank and finite else math.nan)
    for r in seq.methods:
        row = f"{r.method:<13}"
        for (_, width, nd, _, fn), b in zip(cols, best, strict=True):
            v = float(fn(r))
            mark = "*" if math.isfinite(v) and round(abs(v), nd) == b else " "
            row += f"{_f(v, nd):>{width}}{mark}"
        lines.append(row)
    lines.append(
        f"baseline: bare cv2.warpPerspective of the same {w}x{h} frames: "
        f"{_f(seq.baseline_fps, 1)} frames/s ('x warp' = setting fps / baseline fps)"
    )
    return "\n".join(lines)


def to_json(
    seqs: Sequence[SequenceRun],
    thr: Throughput | None,
    args: argparse.Namespace,
    away: LookAway | None = None,
) -> dict[str, Any]:
    out: dict[str, Any] = {"args": {k: v for k, v in vars(args).items() if k != "json"}}
    out["opencv"] = cv2.__version__
    out["throughput"] = None if thr is None else asdict(thr)
    out["look_away"] = None if away is None else asdict(away)
    out["sequences"] = []
    for s in seqs:
        methods = []
        for r in s.methods:
            d = asdict(r)
            d.pop("warps")
            d["fps"] = r.fps
            methods.append(d)
        out["sequences"].append(
            {
                "name": s.name,
                "size": list(s.size),
                "fps": s.fps,
                "note": s.note,
                "frames": s.frames,
                "wall_s": s.wall_s,
                "baseline_fps": s.baseline_fps,
                "methods": methods,
            }
        )
    return out


# ------------------------------------------------------------------------- CLI
def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m bench.engine_bench", description=__doc__)
    p.add_argument("--frames", type=int, default=None, help="synthetic clip length (3000)")
    p.add_argument("--settings", default="all", help="comma-separated Method values, or all")
    p.add_argument("--quick", action="store_true", help="small smoke run (640x360, 200 frames)")
    p.add_argument("--json", type=Path, default=None, help="write all numbers to this file")
    p.add_argument("--width", type=int, default=None, help="synthetic width px (1920)")
    p.add_argument("--height", type=int, default=None, help="synthetic height px (1080)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="windy")
    p.add_argument("--cars", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--texture", default="auto", help="auto | procedural | PATH")
    p.add_argument("--real", default="auto", help="auto (shared clip) | none | PATH")
    p.add_argument("--real-frames", type=int, default=None, help="limit the real clip")
    p.add_argument(
        "--low-altitude-frames",
        type=int,
        default=None,
        help="length of the low-altitude 768x432 ground-truth clip (400; 0 = off)",
    )
    p.add_argument("--proc-width", type=int, default=576, help="metrics processing width px")
    p.add_argument(
        "--throughput-frames", type=int, default=None, help="timing pass length (600, 0 = off)"
    )
    p.add_argument("--throughput-method", default="combi-per", help="setting of the timing pass")
    p.add_argument(
        "--look-away-frames",
        type=int,
        default=None,
        help="frames of another scene in the look-away pass (100, 0 = off)",
    )
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    args.width = args.width or (640 if args.quick else 1920)
    args.height = args.height or (360 if args.quick else 1080)
    args.frames = args.frames or (200 if args.quick else 3000)
    if args.low_altitude_frames is None:
        args.low_altitude_frames = 60 if args.quick else 400
    if args.throughput_frames is None:
        args.throughput_frames = 100 if args.quick else 600
    if args.look_away_frames is None:
        args.look_away_frames = 30 if args.quick else 100
    if args.quick and args.real_frames is None:
        args.real_frames = 100
    return args


def parse_settings(spec: str) -> list[Method]:
    if spec == "all":
        return list(Method)
    try:
        return [Method(s.strip()) for s in spec.split(",") if s.strip()]
    except ValueError as exc:
        choices = ", ".join(m.value for m in Method)
        raise SystemExit(f"{exc}; choose from: {choices}") from exc


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    limit_blas(DEFAULT_BLAS_THREADS)  # as the service runs its feeds (service/runtime/threads.py)
    methods = parse_settings(args.settings)
    if args.frames < 2 or args.width < 64 or args.height < 64:
        raise SystemExit("need --frames >= 2 and a frame of at least 64x64")
    shared = find_shared_dir()
    progress = not args.no_progress
    seqs: list[SequenceRun] = []

    spec, note = synthetic_spec(args, shared)
    source = open_source(spec, shared)
    clip = source.clip
    assert clip is not None
    note += f", {clip.texels_per_px:.2f} texels/px, preset {args.preset}, {args.cars} cars"
    syn = run_sequence(
        "synthetic", source, methods, "SYNTHETIC, " + note, args.proc_width, progress
    )
    add_ground_truth(syn, source)
    seqs.append(syn)
    print(format_sequence(syn), flush=True)

    if args.low_altitude_frames > 0:
        low_spec = SyntheticSpec(
            "synthetic-low-altitude",
            "low_altitude",
            768,
            432,
            args.low_altitude_frames,
            None,
            fps=12.5,
            seed=args.seed,
        )
        low = open_source(low_spec, shared)
        seq = run_sequence(
            low_spec.name,
            low,
            methods,
            "SYNTHETIC, procedural texture, preset low_altitude (30 m wide view, 8 large slow "
            "cars, 3 auto-exposure swings): a ground-truth stand-in for the real clip below",
            args.proc_width,
            progress,
        )
        add_ground_truth(seq, low)
        seqs.append(seq)
        print("\n" + format_sequence(seq), flush=True)

    real: Path | None = None
    if args.real == "auto":
        real = shared / REAL_CLIP if shared is not None else None
    elif args.real != "none":
        real = Path(args.real)
    if real is None or not real.is_file():
        if args.real != "none":
            print(f"\n== real clip skipped: {real or REAL_CLIP} not found", flush=True)
    else:
        real_source = video_source(real.name, real, args.real_frames)
        seq = run_sequence(
            real.name, real_source, methods, "REAL clip, no ground truth", args.proc_width, progress
        )
        seqs.append(seq)
        print("\n" + format_sequence(seq), flush=True)

    thr: Throughput | None = None
    if args.throughput_frames > 0:
        method = parse_settings(args.throughput_method)[0]
        cached = [clip.frame(i) for i in range(min(len(clip), 100))]
        size = (source.width, source.height)
        thr = measure_throughput(cached, method, args.throughput_frames, size)
        del cached
        print("\n" + format_throughput(thr), flush=True)

    away: LookAway | None = None
    if args.look_away_frames > 0:
        away_spec, away_note = look_away_spec(args, shared)
        away = measure_look_away(
            source,
            open_source(away_spec, shared),
            parse_settings(args.throughput_method)[0],
            away_note,
            before=min(40, len(clip) // 2),
            after=min(40, len(clip) - min(40, len(clip) // 2)),
        )
        print("\n" + format_look_away(away), flush=True)

    if args.json is not None:
        args.json.write_text(json.dumps(to_json(seqs, thr, args, away), indent=2, default=str))
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
