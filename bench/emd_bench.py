"""Offline EMD stabilizer against vid.stab, the vidstab package and the live combi-per.

``python -m bench.emd_bench [--quick] [--clips NAME ...]``

For every clip (the real handheld clips of ``../shared/media`` and a synthetic 1280x720 clip
with ground truth) every method runs on the same frames in one run, and every output is
measured the same way (``service.emd.metrics.OutputMeter``: SIFT + MSAC fit of each output
frame to its input):

- Liu et al. 2013 (``service.evaluation.liu``): stability (from the output's inter-frame
  motion ``F_t = P_t^-1 P_{t-1}``), cropping ratio and distortion (from the fitted
  input -> output homographies ``W_t``);
- the paper's Cropping Rate and Stability Rate (``service.emd.metrics``);
- black: share of output pixels that are pure black (borders), minus the input's share;
- frames/s: frames over the method's wall-clock seconds (frames from memory for emd and
  combi-per; peers are whole processes, decoding and encoding included), and the ratio to
  a bare ``cv2.warpPerspective`` pass over the same frames, measured in the same run;
- CPU ms/frame: CPU time (all threads) per frame, the load-independent figure on a shared
  machine (peers: their child processes' CPU, decoding and encoding included).

``--proc-width N`` runs emd with SIFT on N-px-wide images, ``--threads N`` with that many
threads per pass; ``--methods`` picks methods.

No number is asserted. Peers that cannot run here are listed with the reason.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from service.arrays import U8 as Frame
from service.emd import CompletionConfig, EmdConfig, EmdStabilizer
from service.emd.geometry import apply
from service.emd.metrics import OutputMeter, output_path, path_components, stability_rate
from service.emd.planner import path_from_signal
from service.emd.synthetic import ShakeSpec, ShakyClip, procedural_texture
from service.engine import Stabilizer
from service.engine.config import EngineConfig, Method
from service.evaluation.liu import cropping_ratio, distortion, stability_score
from service.evaluation.peers import PeerError, PyVidStab, VidStabTwoPass
from service.media.shared import find_shared_dir

REAL = [
    ("meshflow-shaky", "handheld_shaky_meshflow_640x360.avi"),
    ("pysot-bag-pan", "handheld_pan_bag_pysot_480x360.avi"),
    ("phone-realshort", "handheld_phone_realshort_320x240.mp4"),
    ("cockatoo", "handheld_closeup_cockatoo_1280x720.mp4"),
]
TEXTURE = "campus_roundabout_orthophoto_cropped_2612x3940.jpg"


@dataclass
class Clip:
    name: str
    frames: list[Frame]
    fps: float
    truth: ShakyClip | None = None

    @property
    def size(self) -> tuple[int, int]:
        return self.frames[0].shape[1], self.frames[0].shape[0]


@dataclass
class Run:
    outputs: list[Frame]
    seconds: float
    extra: str = ""
    cpu: float = float("nan")


def read_clip(path: Path, max_frames: int | None) -> tuple[list[Frame], float]:
    cap = cv2.VideoCapture(str(path))
    fps = float(cap.get(cv2.CAP_PROP_FPS)) or 25.0
    frames: list[Frame] = []
    while max_frames is None or len(frames) < max_frames:
        ok, f = cap.read()
        if not ok or f is None:
            break
        frames.append(np.asarray(f, dtype=np.uint8))
    cap.release()
    return frames, fps


def synthetic_clip(shared: Path | None, n: int) -> Clip:
    """1280x720 ground-truth clip over an orthophoto (procedural texture without shared)."""
    tex = None
    if shared is not None and (shared / "aerial" / TEXTURE).is_file():
        tex = cv2.imread(str(shared / "aerial" / TEXTURE), cv2.IMREAD_COLOR)
    if tex is None:
        tex = procedural_texture(2600, 1400, seed=5)
    spec = ShakeSpec(width=1280, height=720, n_frames=n, pan=2.0, sway=30.0, jitter=10.0,
                     jitter_deg=0.5, seed=5)  # fmt: skip
    clip = ShakyClip(spec, np.asarray(tex, dtype=np.uint8))
    return Clip("synthetic-720p", [clip.frame(t) for t in range(n)], 25.0, clip)


# -- methods -----------------------------------------------------------------------------
def run_emd(
    clip: Clip, completion: bool, proc_width: int | None = None, threads: int | None = None
) -> tuple[Run, EmdStabilizer]:
    cfg = EmdConfig(completion=CompletionConfig(enabled=completion))
    if threads is not None:
        cfg = cfg.model_copy(update={"threads": threads})
    if proc_width is not None:
        cfg = cfg.model_copy(
            update={"motion": cfg.motion.model_copy(update={"proc_width": proc_width})}
        )
    stab = EmdStabilizer(cfg)
    outs: list[Frame] = []
    t0, c0 = time.perf_counter(), time.process_time()
    res = stab.stabilize(lambda: iter(clip.frames), sink=lambda r: outs.append(r.image))
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    r = res.report
    extra = (
        f"pass1 {r.analysis_seconds:.1f}s plan {r.plan_seconds:.1f}s render "
        f"{r.render_seconds:.1f}s, {len(clip.frames) / dc:.1f} frames per CPU-second; "
        f"view lost {100 * r.mean_missing:.2f}%"
    )
    if completion:
        back = [m.back_links for m in res.analysis.motions[1:]]
        ratios = [links[0].ratio for links in back if links]
        extra += (
            f", from neighbours {100 * r.mean_filled:.2f}%, "
            f"extrapolated {100 * r.mean_extrapolated:.2f}%; completion {r.completion_seconds:.1f}s"
            f"; backward range mean {np.mean([len(b) for b in back]):.1f} frames, "
            f"empty on {sum(1 for b in back if not b)} frames; "
            f"match ratio to t-1 median {np.median(ratios) if ratios else float('nan'):.2f}"
        )
    return Run(outs, dt, extra, dc), stab


def run_combi(clip: Clip) -> Run:
    stab = Stabilizer(EngineConfig(method=Method.COMBI_PER))
    outs: list[Frame] = []
    t0, c0 = time.perf_counter(), time.process_time()
    for f in clip.frames:
        res = stab.process(f, render=True)
        outs.append(res.output if res.output is not None else np.zeros_like(f))
    dc = time.process_time() - c0
    rate = f"{len(clip.frames) / dc:.1f} frames per CPU-second"
    return Run(outs, time.perf_counter() - t0, rate, dc)


def write_lossless(path: Path, frames: list[Frame], fps: float) -> None:
    h, w = frames[0].shape[:2]
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"FFV1"), fps, (w, h), True)
    if not wr.isOpened():
        raise RuntimeError(f"cannot write {path}")
    for f in frames:
        wr.write(f)
    wr.release()


def run_peer(peer: VidStabTwoPass | PyVidStab, clip: Clip, work: Path) -> Run | str:
    reason = peer.unavailable_reason()
    if reason is not None:
        return reason
    inp = work / f"{clip.name}.input.mkv"
    if not inp.exists():
        write_lossless(inp, clip.frames, clip.fps)
    out = work / f"{clip.name}.{peer.name}.mkv"
    try:
        run = peer.run(inp, out, len(clip.frames))
    except PeerError as exc:
        return f"failed: {exc}"
    frames, _ = read_clip(out, len(clip.frames))
    out.unlink(missing_ok=True)
    if len(frames) != len(clip.frames) or frames[0].shape != clip.frames[0].shape:
        return f"wrote {len(frames)} frames of {frames[0].shape if frames else None}"
    cpu = len(clip.frames) / run.cost.cpu if run.cost.cpu > 0 else float("nan")
    return Run(
        frames, run.cost.wall, f"{cpu:.1f} frames per CPU-second (whole process)", run.cost.cpu
    )


def baseline_fps(clip: Clip) -> tuple[float, float]:
    """(frames/s, CPU ms/frame) of a bare cv2.warpPerspective (bilinear, black border)."""
    w, h = clip.size
    m = cv2.getRotationMatrix2D((w / 2, h / 2), 0.5, 1.0)
    hom = np.vstack([m, [0, 0, 1]])
    t0, c0 = time.perf_counter(), time.process_time()
    for f in clip.frames:
        cv2.warpPerspective(f, hom, (w, h), flags=cv2.INTER_LINEAR)
    n = len(clip.frames)
    return n / (time.perf_counter() - t0), 1e3 * (time.process_time() - c0) / n


# -- measures ----------------------------------------------------------------------------
def black_share(frames: list[Frame]) -> float:
    return float(np.mean([np.mean(~f.any(axis=2)) for f in frames]))


def measure(clip: Clip, run: Run, input_path: NDArray[np.float64]) -> dict[str, float]:
    meter = OutputMeter()
    for fin, fout in zip(clip.frames, run.outputs, strict=True):
        meter.add(fin, fout)
    warps = meter.filled_warps()
    path = output_path(input_path, warps)
    inter = [np.linalg.inv(path[t]) @ path[t - 1] for t in range(1, len(path))]
    w, h = clip.size
    sr = stability_rate(path_components(path, w, h))
    out = {
        "liu_stab": stability_score(inter),
        "liu_crop": cropping_ratio(warps),
        "liu_dist": distortion(warps),
        "cr": meter.cropping_rate,
        "sr": sr.value,
        "black": black_share(run.outputs) - black_share(clip.frames),
        "fps": len(clip.frames) / run.seconds,
    }
    if clip.truth is not None:
        # residual shake of the output against the truth: RMS second difference of the
        # output path of the frame centre (px / frame^2), with the true input path
        truth = np.stack([clip.truth.path(t) for t in range(len(clip.frames))])
        p = path_components(output_path(truth, warps), w, h)
        out["accel"] = float(np.sqrt((np.diff(p[:, :2], n=2, axis=0) ** 2).sum(axis=1).mean()))
    return out


def path_error(clip: Clip, stab: EmdStabilizer) -> float:
    """Mean corner distance (px) between the estimated path S_t and the truth."""
    assert clip.truth is not None
    an = stab.analyse(lambda: iter(clip.frames))
    plan = stab.plan(an)
    w, h = clip.size
    s = path_from_signal(plan.original, np.array([(w - 1) / 2, (h - 1) / 2]))
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], float)
    errs = [
        np.linalg.norm(apply(s[t], corners) - apply(clip.truth.path(t), corners), axis=1).mean()
        for t in range(len(clip.frames))
    ]
    return float(np.mean(errs))


# -- report ------------------------------------------------------------------------------
def fmt(v: float, spec: str = ".3f") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


METHODS = ("emd", "emd+completion", "combi-per", "vidstab", "pyvidstab")


def bench_clip(
    clip: Clip,
    work: Path,
    log: Callable[[str], None],
    methods: tuple[str, ...] = METHODS,
    proc_width: int | None = None,
    threads: int | None = None,
) -> None:
    w, h = clip.size
    log(f"\n## {clip.name}: {w}x{h}, {len(clip.frames)} frames")
    base, base_cpu = baseline_fps(clip)
    emd_run, emd_stab = run_emd(clip, False, proc_width, threads)
    an = emd_stab.analyse(lambda: iter(clip.frames))
    plan = emd_stab.plan(an)
    input_path = path_from_signal(plan.original, np.array([(w - 1) / 2, (h - 1) / 2]))
    rows: list[tuple[str, Run | str]] = [("raw", Run(clip.frames, float("inf")))]
    if "emd" in methods:
        rows.append(("emd", emd_run))
    if "emd+completion" in methods:
        rows.append(("emd+completion", run_emd(clip, True, proc_width, threads)[0]))
    if "combi-per" in methods:
        rows.append(("combi-per", run_combi(clip)))
    if "vidstab" in methods:
        rows.append(("vidstab (2-pass)", run_peer(VidStabTwoPass(tripod=False), clip, work)))
    if "pyvidstab" in methods:
        rows.append(("pyvidstab", run_peer(PyVidStab(), clip, work)))
    gt = clip.truth is not None
    head = "| method | Liu stab | Liu crop | Liu dist | CR | SR | black | fps | x warp | CPU ms/f |"
    head += " accel px/f² |" if gt else ""
    log(head)
    log("|" + "---|" * (head.count("|") - 1))
    notes = []
    scores: dict[str, dict[str, float]] = {}
    for name, run in rows:
        if isinstance(run, str):
            log(f"| {name} | skipped: {run} |")
            continue
        m = measure(clip, run, input_path)
        scores[name] = m
        fps = m["fps"] if math.isfinite(run.seconds) else float("nan")
        line = (
            f"| {name} | {fmt(m['liu_stab'])} | {fmt(m['liu_crop'])} | {fmt(m['liu_dist'])} | "
            f"{fmt(m['cr'])} | {fmt(m['sr'])} | {fmt(100 * m['black'], '.1f')}% | "
            f"{fmt(fps, '.1f')} | {fmt(fps / base, '.3f')} | "
            f"{fmt(1e3 * run.cpu / len(clip.frames), '.1f')} |"
        )
        if gt:
            line += f" {fmt(m['accel'], '.2f')} |"
        log(line)
        if run.extra:
            notes.append(f"- {name}: {run.extra}")
        run.outputs = []
    log(f"\nbaseline cv2.warpPerspective: {base:.1f} frames/s, {base_cpu:.2f} CPU ms/frame")
    ref = scores.get("vidstab (2-pass)")
    if ref is not None and clip.truth is None:
        for name in ("emd", "emd+completion"):
            if name not in scores:
                continue
            m = scores[name]
            ok_s = m["liu_stab"] >= ref["liu_stab"]
            ok_c = m["liu_crop"] >= ref["liu_crop"]
            log(
                f"- target vs vid.stab, {name}: stability {m['liu_stab']:.4f} vs "
                f"{ref['liu_stab']:.4f} ({'met' if ok_s else 'NOT met'}), cropping "
                f"{m['liu_crop']:.4f} vs {ref['liu_crop']:.4f} ({'met' if ok_c else 'NOT met'})"
            )
    for n in notes:
        log(n)
    if gt:
        log(f"- emd path error against the truth: {path_error(clip, emd_stab):.3f} px (corners)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--quick", action="store_true", help="at most 120 frames per clip")
    p.add_argument("--clips", nargs="*", help="only these clip names")
    p.add_argument("--methods", nargs="*", default=list(METHODS), choices=METHODS)
    p.add_argument("--proc-width", type=int, default=None, help="emd: SIFT image width, px")
    p.add_argument("--threads", type=int, default=None, help="emd: EmdConfig.threads")
    a = p.parse_args(argv)
    limit = 120 if a.quick else None
    shared = find_shared_dir()
    clips: list[Clip] = []
    wanted = set(a.clips or [])
    if shared is None:
        print("../shared not found: real clips skipped", file=sys.stderr)
    for name, file in REAL:
        if wanted and name not in wanted:
            continue
        if shared is None or not (shared / "media" / file).is_file():
            print(f"{name}: {file} not found, skipped", file=sys.stderr)
            continue
        frames, fps = read_clip(shared / "media" / file, limit)
        clips.append(Clip(name, frames, fps))
    if not wanted or "synthetic-720p" in wanted:
        clips.append(synthetic_clip(shared, 120 if a.quick else 240))
    print(f"# EMD offline stabilizer benchmark ({'quick' if a.quick else 'full'})")
    print(f"load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    with tempfile.TemporaryDirectory(prefix="emd-bench-") as tmp:
        for clip in clips:
            bench_clip(
                clip,
                Path(tmp),
                lambda s: print(s, flush=True),
                tuple(a.methods),
                a.proc_width,
                a.threads,
            )
            clip.frames = []
    return 0


if __name__ == "__main__":
    sys.exit(main())
