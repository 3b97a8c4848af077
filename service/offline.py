"""``stillpoint stabilize IN OUT``: stabilize / register a video file offline.

With ``--imu LOG`` (a recorded gyro log, ``service.media.imu_log``) the gyro settings are
available (``combi-per-gyro``, ``regkal-per-gyro``, ``gyro-slerp``, ``gyro-ukf`` and the
offline ``gyro-regression``: the constrained manifold regression over the whole clip's
orientations, run as a first pass, then rendered), every setting gets the gyro's
rolling-shutter rows, and the camera model (``--camera``, a ``CameraConfig`` JSON; or the
``camera`` of ``--config``) is calibrated online. Frame times: ``--timestamps`` or
index / fps.

Reads any video OpenCV can open, runs the engine (stages overlapped on threads, results
identical to sequential processing), writes the rendered video and, with ``--report``, a
per-frame report: CSV or JSON by the file's extension. Columns / keys per frame:

- ``index``, ``lock``, ``registration_ok``, ``reference_reset``,
  ``short_tracked``, ``short_inliers``, ``reg_tracked``, ``reg_inliers``;
- ``h00`` .. ``h22``: the applied warp (input px -> output px, docs/CONVENTIONS.md);
- ``c0x, c0y`` .. ``c3x, c3y``: displacement of the corners TL, TR, BR, BL under it (px);
- ``prepare_ms`` .. ``render_ms``, ``sensor_ms``, ``total_ms``: stage timings;
- with ``--imu``: ``f_px``, ``readout_ms``, ``delay_ms``, ``bias_mrad_s`` (norm) and their
  standard deviations (``*_std``): the online calibration after the frame;
- ``fd`` (full-res px), ``mpvd`` (gray levels), and ``fgr`` with ``--fgr``: the paper's
  quality measures of the output (``service.quality``), unless ``--no-metrics``.

JSON adds a header (input, method, size, fps, counters, means). Exit codes: 0 done,
2 bad arguments / unreadable input / unwritable output.

``--method emd`` runs the offline EMD stabilizer instead (``service.emd``: two passes over
the whole clip, so it sees the future; ``--complete`` fills the lost border from
neighbouring frames) through :func:`service.media.emd_file.stabilize_file`, the same path
as the REST batch jobs; ``.mp4`` outputs are H.264 (browser-playable). Its report columns
are listed there; ``--config`` then reads an ``EmdConfig`` JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from service.argtypes import positive
from service.emd import EmdConfig, EmdError
from service.engine import (
    BorderMode,
    EngineConfig,
    FrameResult,
    Method,
    PipelinedStabilizer,
    Stabilizer,
)
from service.engine.config import Mode
from service.gyro.camera import CameraModel
from service.gyro.imu import ImuBuffer, ImuBufferConfig
from service.gyro.regression import RegressionConfig, solve
from service.gyro.smoothing import BorderConstraint
from service.media.emd_file import stabilize_file
from service.media.imu_log import ImuLogError, read_imu_log, read_timestamps
from service.media.tables import warp_columns, write_table
from service.media.video import VideoFileError, VideoSink, probe, read_frames
from service.quality import QualityMeter


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", type=Path, help="input video (anything OpenCV reads)")
    parser.add_argument("output", type=Path, help="stabilized video (.mp4, .avi, .mkv, .mov)")
    parser.add_argument(
        "--method",
        default=Method.COMBI_PER.value,
        choices=[*(m.value for m in Method), EMD],
        help="live engine setting (default combi-per), or emd: the offline two-pass "
        "stabilizer (sees the whole clip)",
    )
    parser.add_argument(
        "--complete",
        action="store_true",
        help="emd: fill the lost border from neighbouring frames (video completion)",
    )
    parser.add_argument(
        "--cropping-rate",
        action="store_true",
        help="emd: also measure the paper's Cropping Rate (SIFT on every output frame)",
    )
    parser.add_argument(
        "--border",
        default=BorderMode.BLACK.value,
        choices=[b.value for b in BorderMode],
        help="border policy of the output",
    )
    parser.add_argument("--report", type=Path, default=None, help="per-frame report .csv/.json")
    parser.add_argument(
        "--config", type=Path, default=None, help="EngineConfig (emd: EmdConfig) as JSON file"
    )
    parser.add_argument(
        "--max-frames", type=positive(int), default=None, help="stop after N frames"
    )
    parser.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads")
    parser.add_argument("--no-metrics", action="store_true", help="skip fd / mpvd")
    parser.add_argument("--fgr", action="store_true", help="also compute fgr (ViBe, slower)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--imu", type=Path, default=None, help="IMU log: t, gx, gy, gz[, ax, ay, az] per line"
    )
    parser.add_argument(
        "--timestamps", type=Path, default=None, help="frame timestamps, one per line"
    )
    parser.add_argument(
        "--time-scale",
        type=positive(float),
        default=1.0,
        help="unit of the IMU and timestamp clocks in s (1e-9: nanoseconds)",
    )
    parser.add_argument("--camera", type=Path, default=None, help="CameraConfig as JSON file")


EMD = "emd"


def _fail(msg: str) -> int:
    print(f"stillpoint stabilize: {msg}", file=sys.stderr)
    return 2


def _open_input(args: argparse.Namespace) -> tuple[float, int | None] | None:
    """Apply ``--threads``, probe the input: (fps, frames to process or None when
    unknown), or None when it cannot be read."""
    if args.threads is not None:
        cv2.setNumThreads(max(0, args.threads))
    try:
        _, _, fps, count = probe(args.input)
    except VideoFileError:
        return None
    return fps, min(count, args.max_frames or count) or None


def _engine_config(args: argparse.Namespace) -> EngineConfig:
    base: dict[str, Any] = {}
    if args.config is not None:
        base = json.loads(args.config.read_text())
    base["method"] = args.method
    base["border"] = args.border
    if getattr(args, "camera", None) is not None:
        base["camera"] = json.loads(args.camera.read_text())
    return EngineConfig.model_validate(base)


def _row(res: FrameResult, metrics: dict[str, float]) -> dict[str, Any]:
    t = res.timings
    return {
        **res.scalars(),
        **warp_columns(res.warp, res.corners),
        "prepare_ms": t.prepare_ms,
        "track_ms": t.track_ms,
        "register_ms": t.register_ms,
        "filter_ms": t.filter_ms,
        "render_ms": t.render_ms,
        "sensor_ms": t.sensor_ms,
        "total_ms": t.total_ms,
        **_calibration(res),
        **metrics,
    }


def _calibration(res: FrameResult) -> dict[str, float]:
    e = res.calibration
    if e is None:
        return {}
    c, sd = e.camera, e.std
    return {
        "f_px": c.f,
        "readout_ms": c.readout_s * 1e3,
        "delay_ms": c.gyro_delay_s * 1e3,
        "bias_mrad_s": float(np.linalg.norm(c.bias)) * 1e3,
        "f_px_std": sd.f_px,
        "readout_ms_std": sd.readout_s * 1e3,
        "delay_ms_std": sd.delay_s * 1e3,
    }


class _Clock:
    """Frame timestamps: the file's, else index / fps."""

    def __init__(self, fps: float, stamps: np.ndarray | None) -> None:
        self._fps = fps if fps > 0 else 25.0
        self._stamps = stamps

    def __call__(self, i: int) -> float:
        s = self._stamps
        if s is not None and i < len(s):
            return float(s[i])
        return i / self._fps


def _imu_buffer(args: argparse.Namespace) -> ImuBuffer | None:
    """The whole IMU log in one buffer (retention: the whole clip)."""
    if args.imu is None:
        return None
    batch = read_imu_log(args.imu, args.time_scale)
    buf = ImuBuffer(ImuBufferConfig(retention_s=3600.0, max_jump_s=3600.0))
    buf.push(batch)
    return buf


def _stabilizer(cfg: EngineConfig, imu: ImuBuffer | None) -> Stabilizer:
    stab = Stabilizer(cfg)
    if imu is not None:
        stab.attach_imu(imu)
    return stab


def _regression_plan(
    args: argparse.Namespace, cfg: EngineConfig, imu: ImuBuffer, clock: _Clock
) -> Rotation | None:
    """First pass of gyro-regression: the measured orientation of every frame (the same
    engine without rendering), then the constrained manifold regression over them."""
    stab = _stabilizer(cfg, imu)
    quats: list[tuple[float, float, float, float]] = []
    last = (0.0, 0.0, 0.0, 1.0)
    size: tuple[int, int] | None = None
    for i, frame in enumerate(read_frames(args.input, args.max_frames)):
        res = stab.estimate(frame, ts=clock(i))
        size = (frame.shape[1], frame.shape[0])
        last = res.orientation or last
        quats.append(last)
    if not quats or size is None:
        return None
    measured = Rotation.from_quat(np.asarray(quats))
    camera = CameraModel.of(cfg.camera, *size)
    if stab.last_calibration is not None:
        camera = stab.last_calibration.camera
    g = cfg.gyro
    r0 = BorderConstraint(camera, g.zoom, g.margin_px).ball_radius()
    return solve(measured, RegressionConfig(alpha=g.regression_alpha, r0=max(r0, 1e-4))).rotations


def run(args: argparse.Namespace) -> int:
    if args.report is not None and args.report.suffix.lower() not in (".csv", ".json"):
        return _fail(f"--report must end in .csv or .json: {args.report}")
    if args.method == EMD:
        if args.imu is not None or args.camera is not None:
            return _fail("--imu and --camera apply to the live settings, not to emd")
        return _run_emd(args)
    try:
        cfg = _engine_config(args)
    except (OSError, ValueError) as exc:
        return _fail(f"bad engine config: {exc}")
    opened = _open_input(args)
    if opened is None:
        return _fail(f"cannot read video: {args.input}")
    fps, total = opened
    try:
        imu = _imu_buffer(args)
        stamps = (
            read_timestamps(args.timestamps, args.time_scale)
            if args.timestamps is not None
            else None
        )
    except (OSError, ImuLogError) as exc:
        return _fail(f"bad IMU log or timestamps: {exc}")
    if cfg.method.needs_imu and imu is None:
        return _fail(f"--method {cfg.method.value} needs --imu")
    cfg = cfg.model_copy(update={"gyro": cfg.gyro.model_copy(update={"fps": fps or 25.0})})
    clock = _Clock(fps, stamps)
    try:
        return _process(args, cfg, fps, total, imu, clock)
    except VideoFileError as exc:
        return _fail(str(exc))


def _process(
    args: argparse.Namespace,
    cfg: EngineConfig,
    fps: float,
    total: int | None,
    imu: ImuBuffer | None,
    clock: _Clock,
) -> int:
    meter: QualityMeter | None = None
    rows: list[dict[str, Any]] = []
    plan = None
    if cfg.method.mode is Mode.REGRESSION and imu is not None:
        plan = _regression_plan(args, cfg, imu, clock)
    stab = _stabilizer(cfg, imu)
    if plan is not None:
        stab.set_plan(plan)
    t0 = time.perf_counter()
    bar = tqdm(total=total, unit="frame", disable=args.no_progress, desc="stabilize")
    try:
        with (
            VideoSink(args.output, fps) as sink,
            PipelinedStabilizer(stab, render=True) as pipe,
        ):
            for frame, res in pipe.run(read_frames(args.input, args.max_frames), ts=clock):
                assert res.output is not None
                sink.write(res.output)
                metrics: dict[str, float] = {}
                if not args.no_metrics:
                    if meter is None or meter.warper.full_size != (frame.shape[1], frame.shape[0]):
                        meter = QualityMeter((frame.shape[1], frame.shape[0]), fgr=args.fgr)
                    elif res.reference_reset:
                        meter.reset_reference()
                    meter.update(frame, res.warp, res.geometry)
                    metrics["fd"] = meter.fd_values[-1]
                    metrics["mpvd"] = meter.mpvd_values[-1]
                    if args.fgr:
                        metrics["fgr"] = meter.fgr_values[-1]
                rows.append(_row(res, metrics))
                bar.update(1)
    finally:
        bar.close()
    if not rows:
        return _fail(f"no frames decoded from {args.input}")
    elapsed = time.perf_counter() - t0
    if args.report is not None:
        header = _header(args, cfg, stab, rows, fps, elapsed)
        try:
            write_table(args.report, rows, header)
        except OSError as exc:
            return _fail(f"cannot write report: {exc}")
    c = stab.counters
    print(
        f"{len(rows)} frames in {elapsed:.1f} s ({len(rows) / elapsed:.1f} frames/s), "
        f"locked {c.locked}, coasting {c.coasting}, lost {c.lost} -> {args.output}",
        file=sys.stderr,
    )
    return 0


def _calibration_header(stab: Stabilizer) -> dict[str, Any] | None:
    e = stab.last_calibration
    if e is None:
        return None
    return {
        "camera": e.camera.config.model_dump(mode="json"),
        "std": dataclasses.asdict(e.std),
        "updates": e.updates,
        "frozen": e.frozen,
    }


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
        "calibration": _calibration_header(stab),
        "means": {k: _mean(rows, k) for k in ("fd", "mpvd", "fgr", "total_ms")},
    }


def _emd_config(args: argparse.Namespace) -> EmdConfig:
    base: dict[str, Any] = {}
    if args.config is not None:
        base = json.loads(args.config.read_text())
    cfg = EmdConfig.model_validate(base)
    if args.complete:
        cfg = cfg.model_copy(
            update={"completion": cfg.completion.model_copy(update={"enabled": True})}
        )
    return cfg


class _StageBar:
    """One tqdm bar per stage of the offline stabilizer (analyse, plan, render)."""

    def __init__(self, total: int | None, disable: bool) -> None:
        self.total, self.disable = total, disable
        self._bar: tqdm[Any] | None = None
        self._stage = ""

    def __call__(self, stage: str, fraction: float) -> None:
        if stage != self._stage:
            self.close()
            self._stage = stage
            total = 100 if stage == "plan" or not self.total else self.total
            unit = "%" if total == 100 and stage == "plan" else "frame"
            self._bar = tqdm(total=total, unit=unit, desc=stage, disable=self.disable)
        assert self._bar is not None
        n = round(fraction * (self._bar.total or 0))
        if n != self._bar.n:
            self._bar.update(n - self._bar.n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def _run_emd(args: argparse.Namespace) -> int:
    try:
        cfg = _emd_config(args)
    except (OSError, ValueError) as exc:
        return _fail(f"bad EMD config: {exc}")
    opened = _open_input(args)
    if opened is None:
        return _fail(f"cannot read video: {args.input}")
    total = opened[1]
    bar = _StageBar(total, args.no_progress)
    try:
        done = stabilize_file(
            args.input,
            args.output,
            cfg,
            report=args.report,
            max_frames=args.max_frames,
            progress=bar,
            cropping_rate=args.cropping_rate,
        )
    except (VideoFileError, EmdError) as exc:
        return _fail(str(exc))
    except OSError as exc:
        return _fail(f"cannot write: {exc}")
    finally:
        bar.close()
    r, m = done.result.report, done.measures
    print(
        f"{done.frames} frames in {done.seconds:.1f} s ({done.frames / done.seconds:.1f} "
        f"frames/s, {1e3 * done.cpu_seconds / done.frames:.1f} CPU-ms/frame), emd"
        f"{' with completion' if cfg.completion.enabled else ''}: view lost "
        f"{100 * r.mean_missing:.1f} %, filled {100 * (r.mean_filled + r.mean_extrapolated):.1f}"
        f" %, Liu stability {m['liu_stability']:.3f}, Stability Rate {m['stability_rate']:.3f}"
        f" -> {args.output}",
        file=sys.stderr,
    )
    return 0
