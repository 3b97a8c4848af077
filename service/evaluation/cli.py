"""``stillpoint evaluate``: score Stillpoint's settings against peer stabilizers.

Examples::

    stillpoint evaluate --quick --out eval-quick          # a few minutes on 2 cores
    stillpoint evaluate --out eval-full                    # full mode (long; see METRICS.md)
    stillpoint evaluate --quick --methods combi-per,raw,deshake --clips syn-calm
    stillpoint evaluate --list                             # clips, methods, peer availability

Writes ``report.md``, ``results.json`` and ``plots/*.png`` to ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import importlib.metadata
import logging
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from tqdm import tqdm

from service.evaluation.clips import (
    ClipSpec,
    SyntheticSpec,
    full_suite,
    open_source,
    quick_suite,
)
from service.evaluation.peers import Peer, default_peers
from service.evaluation.plots import plot_bars, plot_clip
from service.evaluation.report import (
    registration_targets,
    render_markdown,
    throughput_targets,
    write_json,
)
from service.evaluation.runner import (
    DEFAULT_METHODS,
    OFFLINE,
    RAW,
    STILLPOINT,
    RunOptions,
    evaluate_clip,
)
from service.media.shared import find_shared_dir

log = logging.getLogger("stillpoint.evaluate")

#: at most this many ECC residuals per method and clip (the stride grows on long clips)
MAX_ECC_SAMPLES = 600
#: at most this many Cropping Rate samples (SIFT on input and output) per method and clip
MAX_PAPER_SAMPLES = 300


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``stillpoint evaluate``."""
    parser.add_argument(
        "--quick", action="store_true", help="short, small clips: a few minutes on 2 cores"
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("evaluation"),
        help="output directory (default: %(default)s)",
    )
    settings = ", ".join(STILLPOINT)
    parser.add_argument(
        "--methods",
        default=",".join(DEFAULT_METHODS),
        help=f"comma-separated methods: Stillpoint settings ({settings}), the offline "
        "stabilizer (emd, emd-complete), raw, peers (vidstab, vidstab-tripod, deshake, "
        "pyvidstab); default: %(default)s",
    )
    parser.add_argument("--clips", default="", help="comma-separated clip names (default: all)")
    parser.add_argument(
        "--shared", type=Path, default=None, help="shared materials dir (default: ../shared)"
    )
    parser.add_argument(
        "--ecc-stride",
        type=int,
        default=0,
        help="ECC residual every N frames (default: 3; grows on long clips)",
    )
    parser.add_argument(
        "--workdir", type=Path, default=None, help="where intermediate videos go (default: tmp)"
    )
    parser.add_argument(
        "--keep-videos", action="store_true", help="keep the intermediate lossless videos"
    )
    parser.add_argument(
        "--max-frames", type=int, default=0, help="cap every clip at N frames (0: no cap)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--list", action="store_true", help="list clips and methods, then exit")


def _versions() -> dict[str, str]:
    import cv2
    import numpy

    out = {"opencv": cv2.__version__, "numpy": numpy.__version__}
    try:
        out["vidstab"] = importlib.metadata.version("vidstab")
    except importlib.metadata.PackageNotFoundError:
        out["vidstab"] = "absent"
    exe = shutil.which("ffmpeg")
    if exe:
        first = subprocess.run([exe, "-version"], capture_output=True, text=True, check=False)
        parts = first.stdout.split()
        out["ffmpeg"] = parts[2] if len(parts) > 2 else "?"
    else:
        out["ffmpeg"] = "absent"
    return out


def _select(args: argparse.Namespace) -> tuple[list[ClipSpec], list[str]] | str:
    suite = quick_suite() if args.quick else full_suite()
    if args.clips:
        wanted = [c.strip() for c in args.clips.split(",") if c.strip()]
        names = {c.name for c in suite}
        unknown = [w for w in wanted if w not in names]
        if unknown:
            return f"unknown clip(s) {unknown}; this mode has: {sorted(names)}"
        suite = [c for c in suite if c.name in wanted]
    if args.max_frames < 0:
        return "--max-frames must be >= 0"
    if args.max_frames:
        suite = [_capped(c, args.max_frames) for c in suite]
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    valid = {*STILLPOINT, *OFFLINE, RAW, "vidstab", "vidstab-tripod", "deshake", "pyvidstab"}
    bad = [m for m in methods if m not in valid]
    if bad:
        return f"unknown method(s) {bad}; choose from {sorted(valid)}"
    return suite, methods


def _capped(spec: ClipSpec, n: int) -> ClipSpec:
    if isinstance(spec, SyntheticSpec):
        return dataclasses.replace(spec, n_frames=min(spec.n_frames, n))
    return dataclasses.replace(spec, max_frames=min(spec.max_frames or n, n))


def _list(suite: list[ClipSpec], peers: dict[str, Peer], shared: Path | None) -> None:
    print("clips:")
    for c in suite:
        print(f"  {c.name} ({c.kind})")
    print("methods: " + ", ".join([*STILLPOINT, *OFFLINE, RAW]))
    for name, p in peers.items():
        why = p.unavailable_reason()
        print(f"  peer {name}: {'available' if why is None else 'unavailable: ' + why}")
    print(f"shared: {shared or 'not found'}")


def run(args: argparse.Namespace) -> int:
    """Run the evaluation; returns a process exit code (0 ok, 2 bad arguments / no data)."""
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    picked = _select(args)
    if isinstance(picked, str):
        print(f"stillpoint evaluate: {picked}", file=sys.stderr)
        return 2
    suite, methods = picked
    shared = find_shared_dir(args.shared)
    peers = {p.name: p for p in default_peers()}
    if args.list:
        _list(suite, peers, shared)
        return 0
    if shared is None:
        print(
            "stillpoint evaluate: shared materials not found (use --shared DIR or set "
            "STILLPOINT_SHARED)",
            file=sys.stderr,
        )
        return 2
    out: Path = args.out
    (out / "plots").mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="stillpoint-eval-") as tmp:
        workdir = args.workdir or Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        return _run_suite(args, suite, methods, shared, peers, out, workdir)


def _run_suite(
    args: argparse.Namespace,
    suite: list[ClipSpec],
    methods: list[str],
    shared: Path,
    peers: dict[str, Peer],
    out: Path,
    workdir: Path,
) -> int:
    t0 = time.perf_counter()
    base_stride = args.ecc_stride or 3
    payload: dict[str, Any] = {
        "run": {
            "mode": "quick" if args.quick else "full",
            "started": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M"),
            "cpus": os.cpu_count(),
            "versions": _versions(),
            "methods": methods,
            "seconds": 0.0,
        },
        "clips": [],
        "missing_clips": {},
    }
    for spec in tqdm(suite, desc="clips", unit="clip", disable=args.no_progress):
        try:
            source = open_source(spec, shared)
        except FileNotFoundError as exc:
            payload["missing_clips"][spec.name] = str(exc)
            log.warning("skipping clip %s: %s", spec.name, exc)
            continue
        stride = max(base_stride, math.ceil(source.n_frames / MAX_ECC_SAMPLES))
        opts = RunOptions(
            methods=methods,
            ecc_stride=stride,
            workdir=workdir,
            progress=not args.no_progress,
            keep_videos=args.keep_videos,
            paper_stride=max(1, math.ceil(source.n_frames / MAX_PAPER_SAMPLES)),
        )
        payload["clips"].append(evaluate_clip(source, peers, opts))
        payload["run"]["seconds"] = time.perf_counter() - t0
        write_json(out / "results.json", payload)  # partial results survive an interruption
    if not payload["clips"]:
        write_json(out / "results.json", payload)
        print(
            f"stillpoint evaluate: none of the {len(suite)} clip(s) could be read (the "
            f"orthophotos and media are looked for in {shared}: --shared or STILLPOINT_SHARED)",
            file=sys.stderr,
        )
        return 2
    payload["targets"] = {
        "registration": registration_targets(payload["clips"]),
        "throughput": throughput_targets(payload["clips"]),
    }
    plots: list[str] = []
    for clip in payload["clips"]:
        plots += [str(p.relative_to(out)) for p in plot_clip(clip, out / "plots")]
    if payload["clips"]:
        plots += [str(p.relative_to(out)) for p in plot_bars(payload["clips"], out / "plots")]
    payload["run"]["seconds"] = time.perf_counter() - t0
    write_json(out / "results.json", payload)
    (out / "report.md").write_text(render_markdown(payload, plots))
    print(f"wrote {out / 'report.md'}, {out / 'results.json'} and {len(plots)} plots")
    print(f"evaluation took {payload['run']['seconds']:.0f} s")
    return 0
