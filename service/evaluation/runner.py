"""One clip, every method, in one run: Stillpoint settings, raw input, and the peers.

Stillpoint's settings and the raw input see the frames in memory, in lockstep
(:func:`lockstep`: each frame is rendered or decoded once and handed to every stabilizer's
``process()``, whose time alone is the method's throughput; the engine benchmark runs the
same loop). The same frames are written once to a lossless file for
the peers, which run as separate processes; their outputs are then read back in lockstep
with the input file and measured like every other method.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from service.arrays import U8
from service.emd import CompletionConfig, EmdConfig, EmdStabilizer
from service.engine.config import EngineConfig, Method
from service.engine.result import FrameResult
from service.engine.stabilizer import Stabilizer
from service.evaluation.clips import Source
from service.evaluation.ecc import EccResidualEstimator
from service.evaluation.meter import MethodMeter, Timing
from service.evaluation.peers import Cost, FfmpegPeer, Peer, PeerError, PeerRun, VidStabTwoPass
from service.media.video import LosslessWriter, read_frames

log = logging.getLogger(__name__)

RAW = "raw"
STILLPOINT: dict[str, Method] = {m.value: m for m in Method if m is not Method.RAW}
DEFAULT_STILLPOINT = ["combi-per", "combi-rig", "reglpos-per", "stabkal-per"]
DEFAULT_PEERS = ["vidstab", "vidstab-tripod", "deshake", "pyvidstab"]
#: offline methods (whole clip seen first) -> video completion on
OFFLINE: dict[str, bool] = {"emd": False, "emd-complete": True}
DEFAULT_METHODS = [*DEFAULT_STILLPOINT, *OFFLINE, RAW, *DEFAULT_PEERS]
#: FFmpeg decode/encode baselines (filter-only fps) are timed on clips at least this tall
CODEC_BASELINE_MIN_HEIGHT = 720


@dataclass
class RunOptions:
    """How to run a clip. ecc_stride: ECC residual every N frames. workdir: temporary videos.
    progress: show tqdm bars. keep_videos: leave the intermediate videos in workdir.
    paper_stride: the paper's Cropping Rate every N frames (SIFT on input and output)."""

    methods: list[str] = field(default_factory=lambda: list(DEFAULT_METHODS))
    ecc_stride: int = 1
    workdir: Path = Path(".")
    progress: bool = True
    keep_videos: bool = False
    paper_stride: int = 1


def _describe(name: str) -> str:
    if name == RAW:
        return "the input, unprocessed"
    return f"Stillpoint {name} (service.engine.Stabilizer, online)"


Observer = Callable[[str, int, U8, FrameResult], None]
"""Called with (setting name, frame index, input frame, engine result) after each step."""


def lockstep(
    frames: Iterable[U8],
    stabilizers: Mapping[str, Stabilizer],
    observe: Observer,
    timings: Mapping[str, Timing],
    *,
    before: Callable[[int, U8], None] | None = None,
    progress: Callable[[int], None] | None = None,
    ts: Callable[[int], float] | None = None,
) -> int:
    """Feed every frame to every stabilizer (``process(frame, render=True)``), in order.
    ``ts(i)``: frame i's timestamp (camera clock, s) for IMU feeds.

    Only ``process`` is timed (wall and CPU, into ``timings[name]``); ``before(i, frame)``
    runs first for each frame (e.g. writing the peers' input), ``observe`` after each step,
    ``progress(i)`` after each frame. Returns the number of frames.
    """
    n = 0
    for i, frame in enumerate(frames):
        if before is not None:
            before(i, frame)
        for name, stab in stabilizers.items():
            c0, t0 = time.process_time(), time.perf_counter()
            res = stab.process(frame, render=True, ts=None if ts is None else ts(i))
            timing = timings[name]
            timing.seconds += time.perf_counter() - t0
            timing.cpu_seconds += time.process_time() - c0
            timing.frames += 1
            observe(name, i, frame, res)
        n += 1
        if progress is not None:
            progress(i)
    return n


def evaluate_clip(source: Source, peers: dict[str, Peer], opts: RunOptions) -> dict[str, Any]:
    """Run and measure every requested method on ``source``; returns JSON-ready results.

    ``peers`` maps peer names to instances; requested peers that are unavailable or fail
    are listed under ``skipped`` with the reason, never raised.
    """
    ecc = None
    if source.clean_reference is not None:
        ecc = EccResidualEstimator(source.clean_reference)
    known = [m for m in opts.methods if m == RAW or m in STILLPOINT]
    skipped: dict[str, str] = {}
    runnable: list[tuple[str, Peer]] = []
    for name in opts.methods:
        if name in known or name in OFFLINE:
            continue
        peer = peers.get(name)
        reason = "unknown method" if peer is None else peer.unavailable_reason()
        if peer is None or reason is not None:
            skipped[name] = reason or "unknown method"
            log.warning("%s: skipping %s: %s", source.name, name, skipped[name])
        else:
            runnable.append((name, peer))

    results: dict[str, dict[str, Any]] = {}
    input_path = _run_known(source, known, ecc, opts, results, write=bool(runnable))
    for name in (m for m in opts.methods if m in OFFLINE):
        results[name] = _run_offline(source, name, ecc, opts)
    if runnable:
        # decode/encode baseline for filter-only fps: where the throughput target is judged
        big = source.height >= CODEC_BASELINE_MIN_HEIGHT
        none = (Cost(), Cost())
        codec = _codec_baseline(input_path, opts.workdir, source.name) if big else none
        for name, peer in runnable:
            try:
                results[name] = _run_peer(source, name, peer, input_path, ecc, opts, codec)
            except PeerError as exc:
                skipped[name] = f"failed: {exc}"
                log.warning("%s: %s failed: %s", source.name, name, exc)
    if input_path is not None and not opts.keep_videos:
        input_path.unlink(missing_ok=True)
    return {
        "clip": {
            "name": source.name,
            "kind": source.kind,
            "width": source.width,
            "height": source.height,
            "fps": source.fps,
            "frames": source.n_frames,
            "ground_truth": source.has_ground_truth,
            "ecc_stride": opts.ecc_stride if ecc is not None else None,
        },
        "methods": {m: results[m] for m in opts.methods if m in results},
        "skipped": skipped,
    }


def _run_known(
    source: Source,
    names: list[str],
    ecc: EccResidualEstimator | None,
    opts: RunOptions,
    results: dict[str, dict[str, Any]],
    write: bool,
) -> Path | None:
    """Lockstep pass: Stillpoint settings and raw; writes the peers' input when ``write``."""
    stabs = {n: Stabilizer(EngineConfig(method=STILLPOINT[n])) for n in names if n != RAW}
    meters = {
        n: MethodMeter(source, known_warps=True, ecc=ecc, ecc_stride=opts.ecc_stride) for n in names
    }
    # the peers get exactly the frames measured here (a real clip may be cut short)
    path: Path | None = None
    writer = None
    if write:
        path = opts.workdir / f"{source.name}.input.mkv"
        writer = LosslessWriter(path, source.fps)
    eye = np.eye(3)
    bar = tqdm(
        total=source.n_frames,
        desc=f"{source.name}: {'+'.join(names) or 'input'}",
        disable=not opts.progress,
        unit="f",
        leave=False,
    )

    def before(i: int, frame: U8) -> None:
        if writer is not None:
            writer.write(frame)
        if RAW in meters:
            meters[RAW].add(i, frame, frame, eye)

    def observe(name: str, i: int, frame: U8, res: FrameResult) -> None:
        out = res.output if res.output is not None else np.zeros_like(frame)
        meters[name].add(i, frame, out, res.warp)

    try:
        timings = {n: meters[n].timing for n in stabs}
        lockstep(
            source.frames(), stabs, observe, timings, before=before, progress=lambda _: _tick(bar)
        )
    finally:
        bar.close()
        if writer is not None:
            writer.close()
    for n in names:
        r = meters[n].result()
        r["kind"] = "raw" if n == RAW else "stillpoint"
        r["description"] = _describe(n)
        r["lookahead_frames"] = 0
        if n != RAW:
            c = stabs[n].counters
            r["engine_counters"] = {
                "locked": c.locked,
                "coasting": c.coasting,
                "lost": c.lost,
                "rejected_registrations": c.rejected_registrations,
                "rejected_warps": c.rejected_warps,
            }
        else:
            r.pop("throughput_fps", None)
        results[n] = r
    return path


class _TimedFrames:
    """A pass over ``source.frames()`` whose own cost (rendering or decoding the clip) is
    summed, so that it can be left out of the method's time."""

    def __init__(self, source: Source) -> None:
        self.source = source
        self.wall = self.cpu = 0.0

    def __call__(self) -> Iterator[U8]:
        it = iter(self.source.frames())
        while True:
            c0, t0 = time.process_time(), time.perf_counter()
            frame = next(it, None)
            self.wall += time.perf_counter() - t0
            self.cpu += time.process_time() - c0
            if frame is None:
                return
            yield frame


def _run_offline(
    source: Source, name: str, ecc: EccResidualEstimator | None, opts: RunOptions
) -> dict[str, Any]:
    """One offline EMD method on the clip: both passes, every output measured as it is
    rendered (the input frame of each output is kept until then)."""
    complete = OFFLINE[name]
    stab = EmdStabilizer(EmdConfig(completion=CompletionConfig(enabled=complete)))
    meter = MethodMeter(
        source,
        known_warps=True,
        ecc=ecc,
        ecc_stride=opts.ecc_stride,
        paper_stride=opts.paper_stride,
    )
    frames = _TimedFrames(source)
    pending: dict[int, U8] = {}
    spent = [0.0, 0.0]  # measurement wall, CPU

    def render_source() -> Iterator[U8]:
        for i, frame in enumerate(frames()):
            pending[i] = frame
            yield frame

    bar = tqdm(
        total=2 * source.n_frames,
        desc=f"{source.name}: {name}",
        disable=not opts.progress,
        unit="f",
        leave=False,
    )
    c0, t0 = time.process_time(), time.perf_counter()
    try:
        analysis = stab.analyse(frames, progress=None, n_frames=source.n_frames)
        bar.update(analysis.n_frames)
        plan = stab.plan(analysis)
        for out in stab.render(render_source, analysis, plan):
            m0, w0 = time.process_time(), time.perf_counter()
            meter.add(out.index, pending.pop(out.index), out.image, plan.warps[out.index])
            spent[0] += time.perf_counter() - w0
            spent[1] += time.process_time() - m0
            bar.update(1)
    finally:
        bar.close()
    meter.timing = Timing(
        seconds=time.perf_counter() - t0 - spent[0] - frames.wall,
        cpu_seconds=time.process_time() - c0 - spent[1] - frames.cpu,
        frames=analysis.n_frames,
    )
    r = meter.result()
    r["kind"] = "offline"
    r["description"] = (
        "Stillpoint offline EMD stabilizer (service.emd, two passes"
        + (", video completion" if complete else "")
        + "); Liu warps: the homography fitted to each frame's mesh warp"
    )
    r["lookahead_frames"] = analysis.n_frames
    r["two_pass"] = True
    r["warp_source_liu"] = "mesh fit"
    return r


def _tick(bar: tqdm[Any]) -> None:
    bar.update(1)


def _codec_baseline(input_path: Path | None, workdir: Path, name: str) -> tuple[Cost, Cost]:
    """(decode only, decode + lossless encode) costs of the input with the system FFmpeg."""
    if input_path is None:
        return Cost(), Cost()
    probe = FfmpegPeer()
    if probe.unavailable_reason() is not None:
        return Cost(), Cost()
    out = workdir / f"{name}.baseline.mkv"
    dec = probe.codec_cost(input_path, out, passes=2)
    enc = probe.codec_cost(input_path, out, passes=1)
    return Cost(max(0.0, dec.wall - enc.wall), max(0.0, dec.cpu - enc.cpu)), enc


def _run_peer(
    source: Source,
    name: str,
    peer: Peer,
    input_path: Path | None,
    ecc: EccResidualEstimator | None,
    opts: RunOptions,
    codec: tuple[Cost, Cost],
) -> dict[str, Any]:
    assert input_path is not None
    out_path = opts.workdir / f"{source.name}.{name}.mkv"
    bar = tqdm(
        total=source.n_frames,
        desc=f"{source.name}: {name}",
        disable=not opts.progress,
        unit="f",
        leave=False,
    )
    try:
        bar.set_postfix_str("stabilizing")
        run: PeerRun = peer.run(input_path, out_path, source.n_frames)
        if isinstance(peer, FfmpegPeer) and codec[1].wall > 0:
            dec, enc = codec
            extra = run.passes - 1
            run = replace(run, codec=Cost(extra * dec.wall, extra * dec.cpu) + enc)
        bar.set_postfix_str("measuring")
        meter = MethodMeter(source, known_warps=False, ecc=ecc, ecc_stride=opts.ecc_stride)
        meter.timing = Timing(
            seconds=run.cost.wall,
            cpu_seconds=run.cost.cpu,
            frames=source.n_frames,
            codec_seconds=run.codec.wall,
            codec_cpu_seconds=run.codec.cpu,
        )
        pairs = zip(
            read_frames(input_path, source.n_frames),
            read_frames(out_path, source.n_frames),
            strict=False,
        )
        for i, (fin, fout) in enumerate(pairs):
            if fout.shape != fin.shape:
                raise PeerError(f"{name} wrote {fout.shape} frames for {fin.shape} input")
            meter.add(i, fin, fout)
            bar.update(1)
    finally:
        bar.close()
    r = meter.result()
    r["kind"] = "peer"
    r["description"] = peer.description
    r["lookahead_frames"] = run.lookahead_frames
    r["commands"] = [" ".join(c) for c in run.commands]
    r["two_pass"] = isinstance(peer, VidStabTwoPass)
    if meter.frames < source.n_frames:
        r["short_output"] = f"{meter.frames} of {source.n_frames} frames"
    if not opts.keep_videos:
        out_path.unlink(missing_ok=True)
    return r
