"""``stillpoint stabilize IN OUT``: stabilize / register a video file offline.

Reads any video OpenCV can open, runs the engine (stages overlapped on threads, results
identical to sequential processing), writes the rendered video and, with ``--report``, a
per-frame report: CSV or JSON by the file's extension. Columns / keys per frame:

- ``index``, ``lock``, ``registration_ok``, ``reference_reset``,
  ``short_tracked``, ``short_inliers``, ``reg_tracked``, ``reg_inliers``;
- ``h00`` .. ``h22``: the applied warp (input px -> output px, docs/CONVENTIONS.md);
- ``c0x, c0y`` .. ``c3x, c3y``: displacement of the corners TL, TR, BR, BL under it (px);
- ``prepare_ms`` .. ``render_ms``, ``total_ms``: stage timings;
- ``fd`` (full-res px), ``mpvd`` (gray levels), and ``fgr`` with ``--fgr``: the paper's
  quality measures of the output (``service.quality``), unless ``--no-metrics``.

JSON adds a header (input, method, size, fps, counters, means). Exit codes: 0 done,
2 bad arguments / unreadable input / unwritable output.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from service.engine import (
    BorderMode,
    EngineConfig,
    FrameResult,
    Method,
    PipelinedStabilizer,
    Stabilizer,
)
from service.quality import QualityMeter

_FOURCC = {".mp4": "mp4v", ".m4v": "mp4v", ".mov": "mp4v", ".avi": "MJPG", ".mkv": "XVID"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", type=Path, help="input video (anything OpenCV reads)")
    parser.add_argument("output", type=Path, help="stabilized video (.mp4, .avi, .mkv, .mov)")
    parser.add_argument(
        "--method",
        default=Method.COMBI_PER.value,
        choices=[m.value for m in Method],
        help="evaluation setting (default combi-per)",
    )
    parser.add_argument(
        "--border",
        default=BorderMode.BLACK.value,
        choices=[b.value for b in BorderMode],
        help="border policy of the output",
    )
    parser.add_argument("--report", type=Path, default=None, help="per-frame report .csv/.json")
    parser.add_argument("--config", type=Path, default=None, help="EngineConfig as JSON file")
    parser.add_argument("--max-frames", type=int, default=None, help="stop after N frames")
    parser.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads")
    parser.add_argument("--no-metrics", action="store_true", help="skip fd / mpvd")
    parser.add_argument("--fgr", action="store_true", help="also compute fgr (ViBe, slower)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _fail(msg: str) -> int:
    print(f"stillpoint stabilize: {msg}", file=sys.stderr)
    return 2


def _engine_config(args: argparse.Namespace) -> EngineConfig:
    base: dict[str, Any] = {}
    if args.config is not None:
        base = json.loads(args.config.read_text())
    base["method"] = args.method
    base["border"] = args.border
    return EngineConfig.model_validate(base)


def _frames(cap: Any, limit: int | None) -> Iterator[NDArray[np.uint8]]:
    n = 0
    while limit is None or n < limit:
        ok, frame = cap.read()
        if not ok or frame is None:
            return
        n += 1
        yield np.asarray(frame, dtype=np.uint8)


def _row(res: FrameResult, metrics: dict[str, float]) -> dict[str, Any]:
    row: dict[str, Any] = {
        "index": res.index,
        "lock": res.lock.value,
        "registration_ok": res.registration_ok,
        "reference_reset": res.reference_reset,
        "short_tracked": res.short_tracked,
        "short_inliers": res.short_inliers,
        "reg_tracked": res.reg_tracked,
        "reg_inliers": res.reg_inliers,
    }
    for r in range(3):
        for c in range(3):
            row[f"h{r}{c}"] = float(res.warp[r, c])
    for k in range(4):
        row[f"c{k}x"] = float(res.corners[k, 0])
        row[f"c{k}y"] = float(res.corners[k, 1])
    t = res.timings
    row.update(
        prepare_ms=t.prepare_ms,
        track_ms=t.track_ms,
        register_ms=t.register_ms,
        filter_ms=t.filter_ms,
        render_ms=t.render_ms,
        total_ms=t.total_ms,
    )
    row.update(metrics)
    return row


def _clean(v: Any) -> Any:
    return None if isinstance(v, float) and not math.isfinite(v) else v


def write_report(path: Path, rows: list[dict[str, Any]], header: dict[str, Any]) -> None:
    """Write ``rows`` as CSV (header row of keys) or JSON (``header`` + ``frames``)."""
    if path.suffix.lower() == ".json":
        doc = {**header, "frames": [{k: _clean(v) for k, v in r.items()} for r in rows]}
        path.write_text(json.dumps(doc, indent=1, allow_nan=False))
        return
    with path.open("w", newline="") as fh:
        if not rows:
            return
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def run(args: argparse.Namespace) -> int:
    if args.report is not None and args.report.suffix.lower() not in (".csv", ".json"):
        return _fail(f"--report must end in .csv or .json: {args.report}")
    try:
        cfg = _engine_config(args)
    except (OSError, ValueError) as exc:
        return _fail(f"bad engine config: {exc}")
    if args.threads is not None:
        cv2.setNumThreads(max(0, args.threads))
    cap = cv2.VideoCapture(str(args.input))
    if not cap.isOpened():
        return _fail(f"cannot read video: {args.input}")
    try:
        return _process(cap, args, cfg)
    finally:
        cap.release()


def _process(cap: Any, args: argparse.Namespace, cfg: EngineConfig) -> int:
    fps = float(cap.get(cv2.CAP_PROP_FPS)) or 25.0
    if not math.isfinite(fps) or fps <= 0:
        fps = 25.0
    total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or None
    if total is not None and args.max_frames is not None:
        total = min(total, args.max_frames)
    fourcc = cv2.VideoWriter.fourcc(*_FOURCC.get(args.output.suffix.lower(), "mp4v"))
    writer: Any = None
    first_size: tuple[int, int] | None = None
    meter: QualityMeter | None = None
    rows: list[dict[str, Any]] = []
    stab = Stabilizer(cfg)
    t0 = time.perf_counter()
    bar = tqdm(total=total, unit="frame", disable=args.no_progress, desc="stabilize")
    try:
        with PipelinedStabilizer(stab, render=True) as pipe:
            for frame, res in pipe.run(_frames(cap, args.max_frames)):
                assert res.output is not None
                out: Any = res.output
                if out.ndim == 2:
                    out = cv2.cvtColor(out, cv2.COLOR_GRAY2BGR)
                size = (out.shape[1], out.shape[0])
                if writer is None:
                    writer = cv2.VideoWriter(str(args.output), fourcc, fps, size)
                    if not writer.isOpened():
                        return _fail(f"cannot write video: {args.output}")
                    first_size = size
                if size != first_size:  # a container holds one frame size
                    out = cv2.resize(out, first_size, interpolation=cv2.INTER_AREA)
                writer.write(out)
                metrics: dict[str, float] = {}
                if not args.no_metrics:
                    if meter is None or meter.warper.full_size != (frame.shape[1], frame.shape[0]):
                        meter = QualityMeter((frame.shape[1], frame.shape[0]), fgr=args.fgr)
                    elif res.reference_reset:
                        meter.reset_reference()
                    meter.update(frame, res.warp)
                    metrics["fd"] = meter.fd_values[-1]
                    metrics["mpvd"] = meter.mpvd_values[-1]
                    if args.fgr:
                        metrics["fgr"] = meter.fgr_values[-1]
                rows.append(_row(res, metrics))
                bar.update(1)
    finally:
        bar.close()
        if writer is not None:
            writer.release()
    if not rows:
        return _fail(f"no frames decoded from {args.input}")
    elapsed = time.perf_counter() - t0
    if args.report is not None:
        header = _header(args, cfg, stab, rows, fps, elapsed)
        try:
            write_report(args.report, rows, header)
        except OSError as exc:
            return _fail(f"cannot write report: {exc}")
    c = stab.counters
    print(
        f"{len(rows)} frames in {elapsed:.1f} s ({len(rows) / elapsed:.1f} frames/s), "
        f"locked {c.locked}, coasting {c.coasting}, lost {c.lost} -> {args.output}",
        file=sys.stderr,
    )
    return 0


def _mean(rows: list[dict[str, Any]], key: str) -> float | None:
    vals = [float(r[key]) for r in rows if key in r and math.isfinite(float(r[key]))]
    return float(np.mean(vals)) if vals else None


def _header(
    args: argparse.Namespace,
    cfg: EngineConfig,
    stab: Stabilizer,
    rows: list[dict[str, Any]],
    fps: float,
    elapsed: float,
) -> dict[str, Any]:
    c = stab.counters
    return {
        "input": str(args.input),
        "output": str(args.output),
        "method": cfg.method.value,
        "config": cfg.model_dump(mode="json"),
        "fps": fps,
        "frames_processed": len(rows),
        "elapsed_s": elapsed,
        "counters": {k: getattr(c, k) for k in c.__dataclass_fields__},
        "means": {k: _mean(rows, k) for k in ("fd", "mpvd", "fgr", "total_ms")},
    }
