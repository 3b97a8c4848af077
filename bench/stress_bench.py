"""The stress sweep benchmark: ``python -m bench.stress_bench`` (``make bench-stress``).

Every chosen setting on the simulator's seeded stress sweep (``service.sim.sweep``: 50
short 720p clips across gusts, yaw turns, altitude changes, blanks, occluders, rolling
shutter, lens distortion, motion blur, low light, H.264, roofs, illumination and drift,
and their mixes), over real orthophotos from ``<shared>/aerial`` when present (else the
procedural texture), scored against the clips' exact ground truth
(``service.evaluation.stress``). Prints per clip and setting the mean, p95, max, drift,
jitter and lock share, then the sweep's aggregates: mean over clips, the worst clip max,
the share of clips where combi-per is worse than reglpos-per by more than 0.05 px, and
the lock share on the real top-down parking-lot clip. Compressed clips are scored against
the decoded content too (``service.evaluation.stress``: how far the output shows the
ground from its reference place, when the codec itself has moved the content): columns
``c.mean``, ``c.max``, ``c.jitter`` and ``codec`` (the codec's own displacement). The named
30 s clip of the low-light target (``SceneConfig.low_light``: gain 0.35, noise, 20 ms
blur, H.264 crf 30) follows the sweep, then a named 10 s clip over featureless ground
with sensor noise (what the direct ECC fallback registers; ``--no-named`` skips both).
Each engine gets the clip's camera model (intrinsics, lens, readout time;
``--no-camera``: the default model), as an operator would configure it; the gyro
settings also get the clip's IMU. All figures are from SYNTHETIC clips except the
parking-lot line. Numbers are printed, never asserted.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from service.arrays import U8
from service.engine import EngineConfig, Method, Stabilizer
from service.evaluation.clips import Source, synthetic_source
from service.evaluation.stress import ClipScore, score_clip, sweep_source
from service.media.shared import find_shared_dir, load_texture
from service.media.video import read_frames
from service.sim import SceneConfig
from service.sim.sweep import stress_sweep
from service.sim.synthetic import featureless_ground

TEXTURES = (
    "campus_roundabout_orthophoto_cropped_2612x3940.jpg",
    "park_loop_road_parking_dji_4000x2250.jpg",
    "urban_street_parking_kite_2304x1536.jpg",
    "parking_lot_road_junction_sequoia_4608x3456.jpg",
    "construction_dirt_roads_4000x3000.jpg",
)
PARKING = "media/topdown_parkinglot_intel_768x432.mp4"
WORSE_PX = 0.05


def _textures(shared: Path | None) -> list[U8]:
    if shared is None:
        return []
    out = []
    for name in TEXTURES:
        path = shared / "aerial" / name
        if path.is_file():
            out.append(load_texture(path))
    return out


def parking_lock_share(path: Path, method: Method) -> tuple[float, int]:
    """Share of frames locked on the real parking-lot clip, and its frame count."""
    stab = Stabilizer(EngineConfig(method=method))
    locked = n = 0
    for frame in read_frames(path):
        locked += stab.process(frame, render=False).lock.value == "locked"
        n += 1
    return (locked / n if n else math.nan), n


def _row(s: ClipScore, compressed: bool) -> str:
    content = (
        f" {s.content_mean_px:7.3f} {s.content_max_px:7.2f} {s.content_jitter_rms_px:8.3f} "
        f"{s.codec_px:6.3f}"
        if compressed
        else f" {'':7} {'':7} {'':8} {'':6}"
    )
    return (
        f"{s.clip:<34} {s.method:<12} {s.mean_px:8.3f} {s.p95_px:8.3f} {s.max_px:8.2f} "
        f"{s.drift_px_per_min:9.3f} {s.jitter_rms_px:8.3f} {100 * s.lock_share:6.1f} "
        f"{s.observable:4d}/{s.frames:<4d} {s.fps:6.0f}{content}"
    )


HEADER = (
    f"{'clip':<34} {'setting':<12} {'mean':>8} {'p95':>8} {'max':>8} {'drift/min':>9} "
    f"{'jitter':>8} {'lock%':>6} {'obs/frames':>9} {'fps':>6} {'c.mean':>7} {'c.max':>7} "
    f"{'c.jitter':>8} {'codec':>6}"
)


def named_low_light(texture: U8 | None, seconds: float) -> Source:
    """The low-light target's clip: ``SceneConfig.low_light`` at 720p for ``seconds``."""
    cfg = SceneConfig.low_light(n_frames=max(2, round(25.0 * seconds)), texture=texture)
    return synthetic_source("named-low_light (gain 0.35, crf 30)", cfg)


def named_texture_poor(seconds: float) -> Source:
    """Ground with nothing for a corner detector (``featureless_ground``: snow, water,
    fresh asphalt) at 720p for ``seconds``, a calm hover, six cars, sensor noise of 3 grey
    levels: what the direct (ECC) fallback registers."""
    cfg = SceneConfig.calm(
        width=1280,
        height=720,
        n_frames=max(2, round(25.0 * seconds)),
        seed=2,
        texture=featureless_ground(1),
        n_cars=6,
        ground_width_m=160.0,
        noise=3.0,
    )
    return synthetic_source("named-texture_poor (featureless, noise 3)", cfg)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.stress_bench", description=__doc__)
    p.add_argument("--n", type=int, default=50, help="clips in the sweep (50)")
    p.add_argument("--seconds", type=float, default=4.0, help="clip length, s (4)")
    p.add_argument("--width", type=int, default=1280)
    p.add_argument("--height", type=int, default=720)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--methods", default="combi-per,reglpos-per")
    p.add_argument("--procedural", action="store_true", help="no orthophoto textures")
    p.add_argument("--quick", action="store_true", help="13 clips, 640x360, 3 s")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument(
        "--no-camera",
        action="store_true",
        help="engines with the default camera model, not the clip's (intrinsics, lens, readout)",
    )
    p.add_argument(
        "--no-named", action="store_true", help="skip the named clips (low light, texture-poor)"
    )
    p.add_argument(
        "--named-seconds", type=float, default=30.0, help="the low-light clip's length, s (30)"
    )
    p.add_argument(
        "--texture-poor-seconds",
        type=float,
        default=10.0,
        help="length of the named texture-poor clip, s (10)",
    )
    p.add_argument(
        "--only",
        default="",
        help="comma-separated disturbances: only the clips that carry one of them",
    )
    args = p.parse_args(argv)
    if args.quick:
        args.n, args.width, args.height, args.seconds = 13, 640, 360, 3.0
    methods = [Method(m.strip()) for m in args.methods.split(",") if m.strip()]
    shared = find_shared_dir()
    textures = [] if args.procedural else _textures(shared)
    sweep = stress_sweep(args.n, args.seed, args.width, args.height, args.seconds)
    only = {d.strip() for d in args.only.split(",") if d.strip()}
    if only:
        sweep = [item for item in sweep if only & set(item.disturbances)]
    print(
        f"== stress sweep: {len(sweep)} SYNTHETIC clips {args.width}x{args.height}, "
        f"{args.seconds:g} s each, textures: "
        f"{len(textures)} real orthophotos"
        if textures
        else "procedural",
        flush=True,
    )
    print(HEADER)
    scores: list[ClipScore] = []
    t0 = time.perf_counter()
    squeezed = {item.name for item in sweep if item.config.compressed}
    for k, item in enumerate(sweep):
        tex = textures[k % len(textures)] if textures else None
        for s in score_clip(sweep_source(item, tex), methods, camera=not args.no_camera):
            scores.append(s)
            print(_row(s, item.name in squeezed), flush=True)
    by = {(s.clip, s.method): s for s in scores}
    wall = time.perf_counter() - t0
    print(f"\n== aggregates over {len(sweep)} clips (sweep wall time {wall:.0f} s)")
    for m in methods:
        mine = [s for s in scores if s.method == m.value]
        if not mine:
            continue
        worst = max(mine, key=lambda s: s.max_px)
        print(
            f"{m.value:<12} mean of clip means {np.mean([s.mean_px for s in mine]):.3f} px, "
            f"worst max {worst.max_px:.2f} px ({worst.clip}), "
            f"mean lock {100 * np.mean([s.lock_share for s in mine]):.1f} %"
        )
        coded = [s for s in mine if s.clip in squeezed]
        if coded:
            felt = max(coded, key=lambda s: s.content_max_px)
            print(
                f"{'':<12} on the {len(coded)} compressed clips: mean jitter "
                f"{np.mean([s.jitter_rms_px for s in coded]):.3f} px against the ground truth, "
                f"{np.mean([s.content_jitter_rms_px for s in coded]):.3f} px against the "
                f"decoded content; worst content max {felt.content_max_px:.2f} px "
                f"({felt.clip}); the codec moved the content by "
                f"{np.mean([s.codec_px for s in coded]):.3f} px on average"
            )
    if Method.COMBI_PER in methods and Method.REGLPOS_PER in methods and sweep:
        clips = [item.name for item in sweep]
        worse = [
            c
            for c in clips
            if by[(c, "combi-per")].mean_px > by[(c, "reglpos-per")].mean_px + WORSE_PX
        ]
        print(
            f"clips where combi-per is worse than reglpos-per by > {WORSE_PX} px: "
            f"{len(worse)}/{len(clips)} ({100 * len(worse) / len(clips):.0f} %) {worse}"
        )
    named: list[ClipScore] = []
    if not args.no_named:
        tex = textures[0] if textures else None
        source = named_low_light(tex, args.named_seconds)
        print(f"\n== named clip: {source.name}, {source.n_frames} SYNTHETIC frames at 720p")
        print(HEADER)
        for s in score_clip(source, methods, camera=not args.no_camera):
            named.append(s)
            print(_row(s, True), flush=True)
        source = named_texture_poor(args.texture_poor_seconds)
        print(f"\n== named clip: {source.name}, {source.n_frames} SYNTHETIC frames at 720p")
        print(HEADER)
        for s in score_clip(source, methods, camera=not args.no_camera):
            named.append(s)
            print(_row(s, False), flush=True)
    parking: dict[str, Any] = {}
    if shared is not None and (shared / PARKING).is_file():
        for m in methods:
            share, n = parking_lock_share(shared / PARKING, m)
            parking[m.value] = share
            print(f"REAL parking-lot clip ({n} frames): {m.value} locked {100 * share:.1f} %")
    else:
        print("REAL parking-lot clip: skipped (../shared not found)")
    if args.json is not None:
        rows = [
            {k: v for k, v in asdict(s).items() if k not in ("per_frame", "per_row", "row_ys")}
            for s in scores + named
        ]
        args.json.write_text(
            json.dumps(
                {"args": vars(args) | {"json": str(args.json)}, "scores": rows, "parking": parking},
                indent=1,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
