"""A video file through the offline EMD stabilizer: the one path of ``stillpoint stabilize
--method emd`` and of the REST batch jobs (``service.jobs``).

- :class:`ClipFrames`: the re-iterable frame source both passes read. Pass 1 decodes the
  file and keeps the decoded frames while they fit ``cache_bytes``; pass 2 then reads them
  from memory instead of decoding the file again (a 720p H.264 clip costs about as much
  to decode as its SIFT pass).
- :func:`stabilize_file`: both passes, the stabilized video (H.264 MP4 for ``.mp4`` /
  ``.m4v`` / ``.mov``, browser-playable; OpenCV's writer for other suffixes), optionally a
  browser-playable copy of the input (``preview``: the dashboard plays it beside the
  result) and the report (CSV or JSON by suffix, :mod:`service.media.tables`).

Report, per frame: ``index``, ``motion_ok``, ``features``, ``matches``, ``inliers``,
``missing`` (share of the output the frame does not cover), ``filled``, ``extrapolated``,
``neighbours_used``, ``completion_ms``, ``h00`` .. ``h22`` (the homography fitted to the
frame's mesh warp, input px -> output px) and the corner displacements ``c0x`` .. ``c3y``.
The JSON header adds the configuration, stage times, CPU seconds, and the summary
measures of :func:`plan_measures` (and the paper's Cropping Rate with ``cropping_rate``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from service.arrays import U8, Matrix
from service.emd import EmdConfig, EmdStabilizer, RenderedFrame, StabilizationResult
from service.emd.metrics import OutputMeter, output_path, path_components, stability_rate
from service.emd.planner import path_from_signal
from service.emd.results import Analysis, Plan, Report
from service.evaluation.liu import cropping_ratio, distortion, stability_score
from service.media.h264 import H264Writer, is_h264_path
from service.media.tables import warp_columns, write_table
from service.media.video import VideoSink, probe, read_frames

ProgressFn = Callable[[str, float], None]
StopFn = Callable[[], bool]

#: decoded frames kept between the passes by default (a 720p frame is 2.8 MB)
DEFAULT_CACHE_BYTES = 1 << 30


class FrameWriter(Protocol):
    def write(self, frame: U8) -> None: ...

    def close(self) -> None: ...


def open_writer(path: Path, fps: float) -> FrameWriter:
    """H.264 MP4 for the suffixes of :data:`service.media.h264.H264_SUFFIXES`, else
    OpenCV's :class:`VideoSink`."""
    return H264Writer(path, fps) if is_h264_path(path) else VideoSink(path, fps)


class ClipFrames:
    """Re-iterable frames of a video file: ``frames()`` starts a fresh pass.

    The first pass decodes the file and keeps its frames while their total stays within
    ``cache_bytes``; once a pass has read the whole clip into the cache, later passes
    replay it. max_frames: stop after this many frames (None: all).
    """

    def __init__(self, path: Path, max_frames: int | None = None, cache_bytes: int = 0) -> None:
        self.path, self.max_frames, self.cache_bytes = path, max_frames, cache_bytes
        self.decoded_passes = 0
        self._cache: list[U8] | None = None

    def __call__(self) -> Iterator[U8]:
        if self._cache is not None:
            return iter(self._cache)
        return self._decode()

    def _decode(self) -> Iterator[U8]:
        self.decoded_passes += 1
        keep: list[U8] | None = [] if self.cache_bytes > 0 else None
        used = 0
        for frame in read_frames(self.path, self.max_frames):
            if keep is not None:
                used += frame.nbytes
                if used <= self.cache_bytes:
                    keep.append(frame)
                else:
                    keep = None  # too long to cache: every pass decodes
            yield frame
        if keep is not None and keep:
            self._cache = keep


@dataclass
class FileResult:
    """What :func:`stabilize_file` did. ``result``: the stabilizer's values; ``measures``:
    :func:`plan_measures` (plus ``cropping_rate`` when asked); ``cpu_seconds``: CPU time of
    this process over the run (all threads); ``rows``: the per-frame report."""

    result: StabilizationResult
    fps: float
    seconds: float
    cpu_seconds: float
    measures: dict[str, float]
    rows: list[dict[str, Any]] = field(default_factory=list)

    @property
    def frames(self) -> int:
        return self.result.analysis.n_frames


def _corners(warp: Matrix, w: int, h: int) -> Matrix:
    """(4, 2) displacement of the corners TL, TR, BR, BL under ``warp`` (px)."""
    c = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype=np.float64)
    homo = np.column_stack([c, np.ones(4)]) @ warp.T
    return np.asarray(homo[:, :2] / homo[:, 2:3] - c, dtype=np.float64)


def plan_measures(analysis: Analysis, plan: Plan) -> dict[str, float]:
    """Summary measures from the plan itself (no extra image work): Liu et al.'s stability,
    cropping ratio and distortion, and the paper's Stability Rate, computed on the fitted
    warps ``W_t`` and the estimated input path ``S_t`` (output path ``P_t = S_t W_t^-1``).

    These are the stabilizer's own view of its output (its path estimate is the reference);
    ``stillpoint evaluate`` and ``bench/emd_bench.py`` measure outputs from the images.
    """
    w, h = analysis.width, analysis.height
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    s_path = path_from_signal(plan.original, centre)
    warps = [np.asarray(m, dtype=np.float64) for m in plan.warps]
    p = output_path(s_path, warps)
    inter = [np.linalg.inv(p[t]) @ p[t - 1] for t in range(1, len(p))]
    sr = stability_rate(path_components(p, w, h))
    return {
        "liu_stability": stability_score(inter),
        "liu_cropping": cropping_ratio(warps),
        "liu_distortion": distortion(warps),
        "stability_rate": sr.value,
        "stability_rate_translation": sr.translation,
        "stability_rate_rotation": sr.rotation,
    }


def _row(out: RenderedFrame, analysis: Analysis, plan: Plan) -> dict[str, Any]:
    m = analysis.motions[out.index]
    warp = np.asarray(plan.warps[out.index], dtype=np.float64)
    return {
        "index": out.index,
        "motion_ok": m.ok,
        "features": m.features,
        "matches": m.matches,
        "inliers": m.inliers,
        "missing": out.missing,
        "filled": out.filled,
        "extrapolated": out.extrapolated,
        "neighbours_used": out.neighbours_used,
        "completion_ms": 1e3 * out.completion_seconds,
        **warp_columns(warp, _corners(warp, analysis.width, analysis.height)),
    }


def stabilize_file(
    input_path: Path,
    output: Path,
    config: EmdConfig,
    *,
    report: Path | None = None,
    preview: Path | None = None,
    max_frames: int | None = None,
    progress: ProgressFn | None = None,
    should_stop: StopFn | None = None,
    cache_bytes: int = DEFAULT_CACHE_BYTES,
    cropping_rate: bool = False,
) -> FileResult:
    """Stabilize ``input_path`` into ``output`` (see the module docstring).

    progress(stage, fraction): stages "analyse", "plan", "render" as the stabilizer reports
    them. should_stop: polled between frames (raises ``service.emd.Cancelled``). Raises
    VideoFileError (unreadable input, unwritable output), ``service.emd.EmdError``
    (no frames, frames of changing size, ...). Outputs may be partial on an error: write
    them to temporary names and move them on success (``service.jobs`` does).
    """
    _, _, fps, count = probe(input_path)
    total = min(count, max_frames) if (count and max_frames) else (count or max_frames)
    source = ClipFrames(input_path, max_frames, cache_bytes)
    stab = EmdStabilizer(config)
    c0, t0 = time.process_time(), time.perf_counter()
    rows: list[dict[str, Any]] = []
    meter = OutputMeter(config.motion) if cropping_rate else None
    writer = open_writer(output, fps)
    pre = open_writer(preview, fps) if preview is not None else None
    keep_inputs = pre is not None or meter is not None
    pending: dict[int, U8] = {}  # input frames read by pass 2 and not yet written

    def render_source() -> Iterator[U8]:
        for i, frame in enumerate(source()):
            if keep_inputs:
                pending[i] = frame
            yield frame

    try:
        analysis = stab.analyse(source, progress, should_stop, total or None)
        plan = stab.plan(analysis, progress)
        for out in stab.render(render_source, analysis, plan, progress, should_stop):
            writer.write(out.image)
            if keep_inputs:
                frame = pending.pop(out.index)
                if pre is not None:
                    pre.write(frame)
                if meter is not None:
                    meter.add(frame, out.image)
            rows.append(_row(out, analysis, plan))
    finally:
        writer.close()
        if pre is not None:
            pre.close()
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    result = _result(stab, analysis, plan, rows)
    measures = plan_measures(analysis, plan)
    if meter is not None:
        measures["cropping_rate"] = meter.cropping_rate
    done = FileResult(result, fps, seconds, cpu, measures, rows)
    if report is not None:
        write_table(report, rows, _header(input_path, output, config, done))
    return done


def _result(
    stab: EmdStabilizer, analysis: Analysis, plan: Plan, rows: list[dict[str, Any]]
) -> StabilizationResult:
    """The stabilizer's report rebuilt from the rendered rows (render ran frame by frame)."""
    n = max(1, len(rows))
    report = Report(
        frames=analysis.n_frames,
        failed_frames=analysis.failed_frames,
        mean_missing=sum(r["missing"] for r in rows) / n,
        mean_filled=sum(r["filled"] for r in rows) / n,
        mean_extrapolated=sum(r["extrapolated"] for r in rows) / n,
        analysis_seconds=analysis.seconds,
        plan_seconds=plan.seconds,
        render_seconds=0.0,
        completion=stab.config.completion.enabled,
        completion_seconds=sum(r["completion_ms"] for r in rows) / 1e3,
    )
    return StabilizationResult(analysis, plan, report)


def _header(input_path: Path, output: Path, config: EmdConfig, done: FileResult) -> dict[str, Any]:
    r = done.result.report
    return {
        "input": str(input_path),
        "output": str(output),
        "method": "emd",
        "complete": config.completion.enabled,
        "config": config.model_dump(mode="json"),
        "fps": done.fps,
        "frames_processed": done.frames,
        "failed_frames": r.failed_frames,
        "elapsed_s": done.seconds,
        "cpu_s": done.cpu_seconds,
        "cpu_s_per_frame": done.cpu_seconds / max(1, done.frames),
        "stages_s": {
            "analyse": r.analysis_seconds,
            "plan": r.plan_seconds,
            "render": max(0.0, done.seconds - r.analysis_seconds - r.plan_seconds),
            "completion": r.completion_seconds,
        },
        "means": {
            "missing": r.mean_missing,
            "filled": r.mean_filled,
            "extrapolated": r.mean_extrapolated,
        },
        "measures": {k: (v if math.isfinite(v) else None) for k, v in done.measures.items()},
        "lookahead": "whole clip (two passes: the path of every frame is planned first)",
    }
