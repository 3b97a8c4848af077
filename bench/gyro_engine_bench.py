"""The gyro and rolling shutter in the engine: ``python -m bench.gyro_engine_bench``.

All clips are SYNTHETIC (``service.sim``, the exact ground truth of every sensor row);
numbers are printed, never asserted. Sections:

1. The rolling-shutter preset (720p, 30 ms readout, 2-4 px vibration at 8-20 Hz, cars, the
   preset's 400 Hz MEMS IMU): the single-homography bound (the best homography per frame
   against ``true_points``: what no per-frame homography can beat) and the mean error of
   each setting, with and without IMU.
2. Per-row error on a 1080p clip of the same kind (every sensor row against its true pose,
   full-res px): the 2D settings (no rolling-shutter model; with the readout given), the
   2D settings with the gyro's rows, combi-per with the gyro's short-term motion, and the
   gyro-only settings (their rectification: the per-row error left after the frame's best
   homography, since they do not register).
3. Calibration error over time from a rough start (t_d = t_r = 0, a nominal 70 deg field
   of view, no bias, q_c = identity) on the 1080p clip, with a consumer MEMS gyro
   (2.4e-4 rad/s/sqrt(Hz)) and with the preset's gyro (4e-3, 17 times noisier).
4. Throughput at 1080p: each engine setting against a bare ``cv2.warpPerspective`` of the
   same frame, alternating frame by frame (ratios under the same load).
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from service.arrays import F64, U8
from service.engine import (
    EngineConfig,
    GyroConfig,
    Method,
    RollingShutterConfig,
    RollingShutterSource,
    Stabilizer,
)
from service.engine.config import CameraConfig
from service.engine.warps import apply_matrix
from service.evaluation.stress import camera_config
from service.gyro.imu import ImuBatch, ImuBuffer, ImuBufferConfig
from service.runtime.threads import DEFAULT_BLAS_THREADS, limit_blas
from service.sim.synthetic import SceneConfig, SyntheticClip

REALISTIC_GYRO = 2.4e-4  # rad/s/sqrt(Hz): a consumer MEMS gyro (0.014 deg/s/sqrt(Hz))


@dataclass(frozen=True)
class Setting:
    name: str
    method: Method
    camera: str  # "none" (default model), "lens" (K, lens, readout), "gyro" (+ t_d, q_c)
    imu: bool
    rows: RollingShutterSource = RollingShutterSource.AUTO
    calibrate: bool = True


SETTINGS = (
    Setting("combi-per (no RS model)", Method.COMBI_PER, "none", False),
    Setting("reglpos-per (no RS model)", Method.REGLPOS_PER, "none", False),
    Setting("combi-per, readout given (image RS)", Method.COMBI_PER, "lens", False),
    Setting("reglpos-per, readout given (image RS)", Method.REGLPOS_PER, "lens", False),
    Setting(
        "combi-per + IMU (gyro rows only)",
        Method.COMBI_PER,
        "lens",
        True,
        RollingShutterSource.GYRO,
    ),
    Setting("combi-per + IMU (gyro rows + image)", Method.COMBI_PER, "lens", True),
    Setting("combi-per-gyro (gyro S_i, rows + image)", Method.COMBI_PER_GYRO, "lens", True),
    Setting(
        "combi-per-gyro (gyro S_i, gyro rows)",
        Method.COMBI_PER_GYRO,
        "lens",
        True,
        RollingShutterSource.GYRO,
    ),
    Setting("gyro-slerp", Method.GYRO_SLERP, "lens", True, RollingShutterSource.GYRO),
    Setting("gyro-ukf", Method.GYRO_UKF, "lens", True, RollingShutterSource.GYRO),
)


def build(clip: SyntheticClip, s: Setting) -> Stabilizer:
    cam = (
        CameraConfig()
        if s.camera == "none"
        else camera_config(clip.calibration, s.camera == "gyro")
    )
    cfg = EngineConfig(
        method=s.method,
        camera=cam,
        rolling_shutter=RollingShutterConfig(source=s.rows),
        gyro=GyroConfig(calibrate=s.calibrate, fps=clip.config.fps),
    )
    stab = Stabilizer(cfg)
    if s.imu:
        log = clip.imu()
        buf = ImuBuffer(ImuBufferConfig(retention_s=3600.0))
        buf.push(ImuBatch(log.t, log.gyro, log.accel))
        stab.attach_imu(buf)
    return stab


def best_homography_error(src: F64, truth: F64) -> tuple[F64, F64]:
    """The best single homography src -> truth (least squares) and its residual vectors."""
    m = np.asarray(cv2.findHomography(src, truth, 0)[0], dtype=np.float64)
    return m, apply_matrix(m, src) - truth


def row_grid(w: int, h: int, rows: int, cols: int) -> F64:
    ys = np.linspace(0.0, h - 1.0, rows)
    xs = np.linspace(0.02 * w, 0.98 * w, cols)
    gx, gy = np.meshgrid(xs, ys)
    return np.column_stack([gx.ravel(), gy.ravel()])


def run(clip: SyntheticClip, settings: tuple[Setting, ...], n: int, rows: int = 45) -> None:
    w, h = clip.config.width, clip.config.height
    cols = 32
    pts = row_grid(w, h, rows, cols)
    stabs = {s.name: build(clip, s) for s in settings}
    per_row: dict[str, list[F64]] = {s.name: [] for s in settings}
    rect_row: dict[str, list[F64]] = {s.name: [] for s in settings}
    bound: list[float] = []
    t_run = {s.name: 0.0 for s in settings}
    for i in range(n):
        frame = clip.frame(i)
        truth = clip.true_points(i, pts)
        if i > 0:
            bound.append(float(np.linalg.norm(best_homography_error(pts, truth)[1], axis=1).mean()))
        for s in settings:
            t0 = time.perf_counter()
            res = stabs[s.name].process(frame, render=False, ts=clip.frame_time(i))
            t_run[s.name] += time.perf_counter() - t0
            out = res.map_points(pts)
            err = np.linalg.norm(out - truth, axis=1).reshape(rows, cols).mean(axis=1)
            _, resid = best_homography_error(out, truth)
            rect = np.linalg.norm(resid, axis=1).reshape(rows, cols).mean(axis=1)
            if i > 0:
                per_row[s.name].append(err)
                rect_row[s.name].append(rect)
    print(
        f"single-homography bound (best homography per frame vs true_points, {cols}x{rows} "
        f"grid): mean {np.mean(bound):.3f} px, max {np.max(bound):.3f} px over {n - 1} frames"
    )
    print(
        f"{'setting':42s} {'row mean':>8s} {'row p95':>8s} {'row max':>8s} "
        f"{'rect mean':>9s} {'ms/frame':>8s} {'RS fits':>7s} {'IMU fr':>6s}"
    )
    for s in settings:
        e = np.asarray(per_row[s.name])
        r = np.asarray(rect_row[s.name])
        c = stabs[s.name].counters
        print(
            f"{s.name:42s} {e.mean():8.3f} {np.percentile(e, 95):8.3f} {e.max():8.3f} "
            f"{r.mean():9.3f} {t_run[s.name] / n * 1e3:8.1f} {c.rolling_fits:7d} "
            f"{c.imu_frames:6d}"
        )
    print(
        "(row: every sensor row's mean error against its true pose in the reference view; "
        "rect: the same after the frame's best homography, i.e. what is left within the frame "
        "- the measure for the gyro-only settings, which do not register)"
    )


def calibration(clip: SyntheticClip, n: int, label: str) -> None:
    cal = clip.calibration
    w, x, y, z = cal.cam_from_gyro_wxyz
    r_true = Rotation.from_quat([x, y, z, w])
    rough = CameraConfig(fov_deg=70.0)
    stab = Stabilizer(EngineConfig(method=Method.COMBI_PER_GYRO, camera=rough))
    log = clip.imu()
    buf = ImuBuffer(ImuBufferConfig(retention_s=3600.0))
    buf.push(ImuBatch(log.t, log.gyro))
    stab.attach_imu(buf)
    f0 = float(cal.k[0, 0])
    print(
        f"-- {label}: truth f {f0:.1f} px, t_r {cal.readout_s * 1e3:.1f} ms, t_d "
        f"{cal.gyro_delay_s * 1e3:.1f} ms, q_c {math.degrees(r_true.magnitude()):.2f} deg; "
        f"start f {rough.focal(cal.width):.1f} px (70 deg), t_r = t_d = 0, q_c = identity"
    )
    print(
        f"{'t (s)':>6} {'f %':>7} {'t_r ms':>7} {'t_d ms':>7} {'q_c deg':>7} {'b mrad/s':>8} "
        f"{'sd f %':>6} {'sd t_d':>6} {'sd t_r':>6} {'updates':>7} {'ms/upd':>6}"
    )
    marks = {round(s * clip.config.fps) - 1 for s in (1, 2, 5, 10, 15, 20)}
    for i in range(n):
        res = stab.process(clip.frame(i), render=False, ts=clip.frame_time(i))
        if i in marks or i == n - 1:
            e = res.calibration
            if e is None:
                continue
            c, sd = e.camera, e.std
            k = min(int(np.searchsorted(log.t, clip.frame_time(i))), len(log.t) - 1)
            bt = log.gyro_bias[k]
            spent = stab.calibration_ms
            print(
                f"{clip.frame_time(i) + 1 / clip.config.fps:6.1f} {100 * (c.f / f0 - 1):+7.2f} "
                f"{1e3 * (c.readout_s - cal.readout_s):+7.2f} "
                f"{1e3 * (c.gyro_delay_s - cal.gyro_delay_s):+7.2f} "
                f"{math.degrees((c.r_cg * r_true.inv()).magnitude()):7.2f} "
                f"{1e3 * float(np.linalg.norm(c.bias - bt)):8.2f} {100 * sd.f_px / f0:6.2f} "
                f"{sd.delay_s * 1e3:6.2f} {sd.readout_s * 1e3:6.2f} {e.updates:7d} "
                f"{spent / max(e.updates, 1):6.1f}"
            )


def throughput(clip: SyntheticClip, n: int) -> None:
    frames: list[U8] = [clip.frame(i) for i in range(min(n, len(clip)))]
    w, h = clip.config.width, clip.config.height
    h_bare = np.array([[1.001, 0.002, 3.0], [-0.001, 1.0, 2.0], [1e-7, 0.0, 1.0]])

    def bare(frame: U8) -> None:
        cv2.warpPerspective(frame, h_bare, (w, h))

    cases: dict[str, Callable[[], Stabilizer]] = {
        "combi-per (default 2D path)": lambda: Stabilizer(EngineConfig()),
        "combi-per-gyro + rectification (gyro rows)": lambda: build(
            clip, Setting("", Method.COMBI_PER_GYRO, "lens", True, RollingShutterSource.GYRO)
        ),
        "combi-per-gyro + rectification (rows + image)": lambda: build(
            clip, Setting("", Method.COMBI_PER_GYRO, "lens", True)
        ),
        "gyro-slerp + rectification": lambda: build(
            clip, Setting("", Method.GYRO_SLERP, "lens", True, RollingShutterSource.GYRO)
        ),
        "gyro-slerp + rectification, no calibration": lambda: build(
            clip,
            Setting("", Method.GYRO_SLERP, "lens", True, RollingShutterSource.GYRO, False),
        ),
    }
    print(
        f"(machine load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; each setting "
        "alternates with a bare warpPerspective frame by frame; process() = estimate + render, "
        "one thread; the calibration on the same thread: every frame pair in its burst "
        "(gyro.calibration_burst: the whole run here), then every 3rd; mean and median per "
        "frame)"
    )
    for label, make in cases.items():
        stab = make()
        tb: list[float] = []
        tg: list[float] = []
        stages: list[tuple[float, ...]] = []
        for i in range(n):
            frame = frames[i % len(frames)]
            t0 = time.perf_counter()
            bare(frame)
            t1 = time.perf_counter()
            res = stab.process(frame, ts=i / clip.config.fps)
            tg.append(time.perf_counter() - t1)
            t = res.timings
            stages.append(
                (t.prepare_ms, t.track_ms, t.register_ms, t.filter_ms, t.sensor_ms, t.render_ms)
            )
            tb.append(t1 - t0)
        mb, mg = float(np.median(tb)), float(np.median(tg))
        print(
            f"{label:48s}: {1 / float(np.mean(tg)):6.1f} frames/s mean, {1 / mg:6.1f} median "
            f"({mg * 1e3:6.2f} ms); bare warpPerspective {1 / mb:6.1f} frames/s "
            f"({mb * 1e3:5.2f} ms); ratio {mg / mb:5.2f} x bare (medians)"
        )
        med = np.median(np.asarray(stages), axis=0) / (mb * 1e3)
        names = ("prepare", "track", "register", "filter", "sensor", "render")
        print(
            "    stages (median, x bare): "
            + ", ".join(f"{k} {v:.2f}" for k, v in zip(names, med, strict=True))
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="short clips")
    ap.add_argument("--sections", default="1,2,3,4")
    args = ap.parse_args()
    limit_blas(DEFAULT_BLAS_THREADS)  # as the service runs its feeds (service/runtime/threads.py)
    sections = {int(s) for s in args.sections.split(",") if s}
    q = args.quick
    if 1 in sections:
        print("\n== 1. rolling-shutter preset, 720p (SYNTHETIC) ==")
        clip = SyntheticClip(SceneConfig.rolling_shutter())
        run(clip, SETTINGS, 100 if q else 300)
    if 2 in sections:
        print(
            "\n== 2. per-row error, 1080p, 30 ms readout, 2-4 px vibration 8-20 Hz, cars "
            "(SYNTHETIC) =="
        )
        hd = SyntheticClip(SceneConfig.rolling_shutter(width=1920, height=1080))
        run(hd, SETTINGS, 60 if q else 250)
    if 3 in sections:
        print("\n== 3. calibration error over time, 1080p (SYNTHETIC) ==")
        n = 125 if q else 500
        for noise, label in ((REALISTIC_GYRO, "consumer MEMS gyro"), (4e-3, "the preset's gyro")):
            hd = SyntheticClip(
                SceneConfig.rolling_shutter(width=1920, height=1080, gyro_noise=noise)
            )
            calibration(hd, n, label)
    if 4 in sections:
        print("\n== 4. throughput, 1920x1080 BGR ==")
        hd = SyntheticClip(
            SceneConfig.rolling_shutter(width=1920, height=1080, n_frames=60 if q else 200)
        )
        throughput(hd, 60 if q else 200)


if __name__ == "__main__":
    main()
