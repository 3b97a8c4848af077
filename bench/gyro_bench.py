"""Gyro stack benchmark: calibration from a rough start, 1080p rectification throughput,
smoother and regression costs, and the EuRoC clip against the dataset's calibration.

Run ``python -m bench.gyro_bench`` (``--quick`` for a short run). Numbers are printed, never
asserted. Sections:

1. Calibration error over time from a rough start (t_d = 0, t_r = 0, f from a nominal
   70 deg FOV, centred principal point, zero bias, identity cam_from_gyro) on SYNTHETIC
   tracks (service.gyro.synthetic) on a hovering rig (40-80 m depth, 2 cm/s) and a walking
   rig (2-10 m depth, 1.6 m/s): the default (auto: no-parallax rows on pairs without
   parallax, else the coplanarity as an epipolar distance with the translation direction
   eliminated), each form alone, and the thesis's triplet determinant.
2. Rectification + stabilization + full-resolution warp at 1920x1080 BGR (row rotations
   from the IMU buffer, SLERP smoother, coarse map, one remap) against a bare
   ``cv2.warpPerspective`` of the same frame in the same run; then the same loop with the
   calibration EKF running on a second thread.
3. Smoother cost per frame (SLERP, UKF, both with the border projection).
4. Regression cost per iteration on a 20 s clip, both solvers, and their convergence.
5. Per-row registration error on a SYNTHETIC 1920x1080 rolling-shutter clip (30 ms readout,
   2-4 px vibration at 8-20 Hz, a MEMS gyro with delay, bias walk and a 5 deg mounting,
   cars; over the roundabout orthophoto when present): the error of every grid row (16 x 54
   points) against its own true pose (``service.evaluation.stress.score_clip``), for the 2D
   settings and the gyro ones, each given the clip's camera model, against the issue's
   targets (at most 1/3 of the best 2D setting, at most 0.3 px); the gyro settings twice:
   with the preset's gyro (4e-3 rad/s/sqrt(Hz), a vibrating mount) and with a consumer
   MEMS gyro's datasheet noise (2.4e-4), on the same frames; then the engine settings with
   the gyro low-passed at 30 Hz (``gyro.lowpass_hz``, above the 8-20 Hz vibration) with
   each gyro: when the filter pays; with the preset's gyro's noise fitted in the
   calibration (``gyro.calibration_gyro_noise`` null); and the 2D and low-passed gyro
   settings at a processing width of 1280 px instead of 576 (``tracker.proc_width``),
   the gyro low-passed at 30 and at 24 Hz: what the image side resolves, its price in
   frames/s, and each against the best 2D setting measured at either width (the target's
   yardstick).
6. EuRoC V1_01 (``<shared>/media``): KLT tracks on the clip, the IMU log, the calibration
   from the dataset's intrinsics and T_BS rounded to the nearest axis permutation (a
   nominal mounting), compared with T_BS.
"""

from __future__ import annotations

import argparse
import math
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from service.gyro.calibration import CalibrationConfig, OnlineCalibrator, TrackPair
from service.gyro.camera import CameraModel
from service.gyro.imu import ImuBatch, ImuBuffer, ImuBufferConfig
from service.gyro.measurement import Constraint
from service.gyro.motion import OrientationTracker
from service.gyro.rectify import Rectifier, RectifyConfig
from service.gyro.regression import RegressionConfig, Solver, solve
from service.gyro.smoothing import (
    BorderConstraint,
    SlerpConfig,
    SlerpSmoother,
    UkfConfig,
    UkfSmoother,
)
from service.gyro.synthetic import RigSpec, SyntheticRig
from service.runtime.threads import DEFAULT_BLAS_THREADS, limit_blas

REPO = Path(__file__).resolve().parent.parent
CONSTRAINT = Constraint(os.environ.get("GYRO_BENCH_CONSTRAINT", "auto"))
HOVER: dict[str, object] = {"velocity_m_s": (0.02, 0.01, 0.0), "depth_m": (40.0, 80.0)}
NOISY_GYRO = 4e-3  # rad/s/sqrt(Hz): the rolling-shutter preset's vibrating-mount gyro
WALK: dict[str, object] = {"velocity_m_s": (1.5, 0.3, 0.6), "depth_m": (2.0, 10.0)}


def _shared() -> Path | None:
    env = os.environ.get("STILLPOINT_SHARED")
    p = Path(env) if env else REPO.parent / "shared"
    return p if p.is_dir() else None


def calibration(quick: bool) -> None:
    print("\n== 1. calibration from a rough start (SYNTHETIC tracks, 1280x720, 30 fps) ==")
    dur = 10.0 if quick else 20.0
    noisy = {**HOVER, "gyro_noise_density": NOISY_GYRO}
    exact: dict[str, object] = {"gyro_noise": 0.0}
    measured: dict[str, object] = {"gyro_noise": None}
    cases: list[tuple[str, Constraint, dict[str, object], dict[str, object]]] = [
        ("auto (default), hovering rig", Constraint.AUTO, HOVER, {}),
        ("auto (default), walking rig", Constraint.AUTO, WALK, {}),
        ("coplanarity common-T, hovering rig", Constraint.COMMON, HOVER, {}),
        ("no parallax (rotation), hovering rig", Constraint.ROTATION, HOVER, {}),
        (
            f"auto, hovering rig, noisy gyro ({NOISY_GYRO:g}), taken as exact",
            Constraint.AUTO,
            noisy,
            exact,
        ),
        (
            f"auto, hovering rig, noisy gyro ({NOISY_GYRO:g}), noise measured",
            Constraint.AUTO,
            noisy,
            measured,
        ),
    ]
    if not quick:
        cases += [("coplanarity triplets (thesis), walking rig", Constraint.TRIPLETS, WALK, {})]
    marks = [1.0, 2.0, 5.0, 10.0, 20.0]
    for name, constraint, spec, extra in cases:
        rig = SyntheticRig(RigSpec(duration_s=dur, **spec))  # type: ignore[arg-type]
        truth = rig.spec.camera
        buf = ImuBuffer(ImuBufferConfig(retention_s=1e3))
        buf.push(rig.all_imu())
        cal = OnlineCalibrator(
            CameraModel.nominal(truth.width, truth.height, 70.0),
            CalibrationConfig(constraint=constraint, **extra),
        )
        print(
            f"-- {name}: truth f {truth.f:.0f} px, t_r {truth.readout_s * 1e3:.0f} ms, "
            f"t_d {truth.gyro_delay_s * 1e3:.0f} ms, |b| "
            f"{np.linalg.norm(truth.bias) * 1e3:.1f} mrad/s, q_c "
            f"{math.degrees(truth.r_cg.magnitude()):.2f} deg from the start"
        )
        print(
            f"{'t (s)':>6} {'t_d ms':>8} {'t_r ms':>8} {'f %':>8} {'b mrad/s':>9} "
            f"{'q_c deg':>8} {'std t_d':>8} {'std f %':>8} {'ms/upd':>7} {'forms':>12}"
        )
        spent = 0.0
        k = 0
        n_rot = 0
        for n, i in enumerate(range(rig.n_frames - 1), start=1):
            tr = rig.tracks(i)
            t0 = time.perf_counter()
            res = cal.update(tr, buf)
            spent += time.perf_counter() - t0
            n_rot += res.form == Constraint.ROTATION
            t_rel = tr.t1 - rig.frame_time(0)
            last = i == rig.n_frames - 2
            if (k < len(marks) and t_rel >= marks[k] - 1e-9) or last:
                k += 1
                e = cal.estimate()
                c = e.camera
                j = int(np.searchsorted(rig.gyro_t, c.mid_time(tr.t1)))
                b_err = np.linalg.norm(c.bias - rig.bias_t[min(j, len(rig.bias_t) - 1)])
                print(
                    f"{t_rel:6.1f} {(c.gyro_delay_s - truth.gyro_delay_s) * 1e3:+8.3f} "
                    f"{(c.readout_s - truth.readout_s) * 1e3:+8.3f} "
                    f"{(c.f / truth.f - 1) * 100:+8.3f} {b_err * 1e3:9.3f} "
                    f"{math.degrees((c.r_cg * truth.r_cg.inv()).magnitude()):8.3f} "
                    f"{e.std.delay_s * 1e3:8.3f} {e.std.f_px / truth.f * 100:8.3f} "
                    f"{spent / n * 1e3:7.2f} {n_rot:5d} rot/{n:<4d}"
                )


def _timeit(fn, n: int) -> float:  # type: ignore[no-untyped-def]
    fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def throughput(quick: bool) -> None:
    print("\n== 2. rectification + stabilization + full-res warp, 1920x1080 BGR ==")
    n = 60 if quick else 300
    cam = CameraModel(
        width=1920,
        height=1080,
        focal_px=1400.0,
        distortion=(-0.12, 0.02, 0.0, 0.0, 0.0),
        readout_s=0.03,
        gyro_delay_s=0.01,
    )
    rig = SyntheticRig(RigSpec(camera=cam, duration_s=n / 30.0 + 1.0))
    buf = ImuBuffer(ImuBufferConfig(retention_s=1e3))
    buf.push(rig.all_imu())
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 255, (1080, 1920, 3), dtype=np.uint8)
    frame = np.asarray(cv2.GaussianBlur(noise, (0, 0), 2), dtype=np.uint8)
    zoom = 1.08
    h = np.array([[1.001, 0.002, 3.0], [-0.001, 1.0, 2.0], [1e-7, 0.0, 1.0]])
    print(f"(machine load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; the bare")
    print(" warp and each variant alternate frame by frame, so the ratios share the load)")

    def pipeline(rect: Rectifier) -> Callable[[int], None]:
        smoother = SlerpSmoother(SlerpConfig(alpha=0.95), BorderConstraint(cam, zoom, 4.0))
        tracker = OrientationTracker()

        def step(i: int) -> None:
            t = rig.frame_time(i % (n - 1))
            fm = tracker.advance(buf, cam, t, rect.cfg.bands)  # rows + mid-row orientation
            assert fm.rows is not None
            rect.warp(frame, fm.rows, smoother.update(fm.orientation).stab)  # smooth + remap

        return step

    variants = {
        "BGRA remap (default)": pipeline(Rectifier(cam, RectifyConfig(zoom=zoom))),
        "BGR remap": pipeline(Rectifier(cam, RectifyConfig(zoom=zoom, four_channel=False))),
        "fixed-point map": pipeline(Rectifier(cam, RectifyConfig(zoom=zoom, fixed_point=True))),
    }

    def bare() -> None:
        cv2.warpPerspective(frame, h, (1920, 1080))

    def alternate(label: str, fn: Callable[[int], None]) -> tuple[float, float]:
        tb, tg = [], []
        fn(0)
        for i in range(n):
            t0 = time.perf_counter()
            bare()
            t1 = time.perf_counter()
            fn(i)
            tg.append(time.perf_counter() - t1)
            tb.append(t1 - t0)
        return float(np.mean(tb)), float(np.mean(tg))

    for label, fn in variants.items():
        tb, tg = alternate(label, fn)
        print(
            f"{label:22s}: {1 / tg:7.1f} frames/s ({tg * 1e3:.2f} ms); bare warpPerspective "
            f"{1 / tb:7.1f} frames/s ({tb * 1e3:.2f} ms); ratio {tb / tg:.2f}"
        )
    # per-stage cost, each stage timed right after a bare warp (medians, robust to load)
    rect = Rectifier(cam, RectifyConfig(zoom=zoom))
    rect_whole = Rectifier(cam, RectifyConfig(zoom=zoom, strip_rows=0, four_channel=False))
    tracker = OrientationTracker()
    smoother = SlerpSmoother(SlerpConfig(alpha=0.95), BorderConstraint(cam, zoom, 4.0))
    fm0 = tracker.advance(buf, cam, rig.frame_time(0))
    assert fm0.rows is not None
    rows0 = fm0.rows
    stab0 = smoother.update(fm0.orientation).stab
    stages: dict[str, Callable[[int], object]] = {
        "gyro: rows + orientation": lambda i: tracker.advance(buf, cam, rig.frame_time(i % n)),
        "SLERP smoother + border": lambda i: smoother.update(fm0.orientation),
        "coarse map": lambda i: rect.coarse_map(rows0, stab0),
        "warp (strips, BGRA)": lambda i: rect.warp(frame, rows0, stab0),
        "warp (whole, BGR)": lambda i: rect_whole.warp(frame, rows0, stab0),
    }
    med: dict[str, list[float]] = {k: [] for k in ["bare", *stages]}
    for i in range(n):
        t0 = time.perf_counter()
        bare()
        med["bare"].append(time.perf_counter() - t0)
        for k, stage in stages.items():
            t0 = time.perf_counter()
            stage(i)
            med[k].append(time.perf_counter() - t0)
    wp = float(np.median(med["bare"]))
    print(f"  per stage (median, x bare warpPerspective = {wp * 1e3:.2f} ms):")
    for k in stages:
        m = float(np.median(med[k]))
        print(f"    {k:26s} {m * 1e3:6.2f} ms  {m / wp:5.2f} x")
    total = sum(float(np.median(med[k])) for k in list(stages)[:2]) + float(
        np.median(med["warp (strips, BGRA)"])
    )
    print(
        f"    {'pipeline (first two + warp)':26s} {total * 1e3:6.2f} ms  {total / wp:5.2f} x"
        f" -> {1 / total:.0f} frames/s"
    )

    # with the calibration EKF on a second thread, fed synthetic 720p tracks
    crig = SyntheticRig(RigSpec(duration_s=10.0, **HOVER))  # type: ignore[arg-type]
    cbuf = ImuBuffer(ImuBufferConfig(retention_s=1e3))
    cbuf.push(crig.all_imu())
    tracks = [crig.tracks(i) for i in range(120)]
    cal = OnlineCalibrator(CameraModel.nominal(1280, 720), CalibrationConfig())
    stop = threading.Event()
    count = [0]

    def calibrate() -> None:
        # not on every frame pair: 10 updates/s (every third pair at 30 fps)
        nxt = time.perf_counter()
        while not stop.is_set():
            cal.update(tracks[count[0] % len(tracks)], cbuf)
            count[0] += 1
            nxt += 0.1
            stop.wait(max(0.0, nxt - time.perf_counter()))

    th = threading.Thread(target=calibrate, daemon=True)
    t_start = time.perf_counter()
    th.start()
    tb, tg = alternate("with EKF", variants["BGRA remap (default)"])
    stop.set()
    th.join()
    elapsed = time.perf_counter() - t_start
    print(
        f"{'... with the EKF alongside':22s}: {1 / tg:7.1f} frames/s ({tg * 1e3:.2f} ms); bare "
        f"warpPerspective {1 / tb:7.1f} frames/s; ratio {tb / tg:.2f}; EKF updates "
        f"{count[0] / elapsed:.1f}/s on a second thread"
    )


def smoothers(quick: bool) -> None:
    print("\n== 3. online smoothers, cost per frame (border projection on) ==")
    rig = SyntheticRig(RigSpec(duration_s=10.0))
    cam = rig.spec.camera
    meas = rig.orientation(np.array([cam.mid_time(rig.frame_time(i)) for i in range(300)]))
    border = BorderConstraint(cam, 1.06)
    for name, sm in (
        ("SLERP (IIR)", SlerpSmoother(SlerpConfig(alpha=0.97), border)),
        (
            "UKF (constant velocity)",
            UkfSmoother(UkfConfig(accel_std=0.05, meas_std_deg=2.0), border),
        ),
    ):
        betas = []
        t0 = time.perf_counter()
        for k in range(len(meas)):
            betas.append(sm.update(meas[k]).beta)
        dt = (time.perf_counter() - t0) / len(meas)
        print(
            f"{name:24s}: {dt * 1e3:.3f} ms/frame, projection active on "
            f"{np.mean(np.array(betas) < 1) * 100:.0f}% of frames (thesis, Matlab: 1.54 / "
            f"6.97 ms)"
        )


def regression(quick: bool) -> None:
    print("\n== 4. offline manifold regression, 20 s at 30 fps (600 frames) ==")
    rig = SyntheticRig(RigSpec(duration_s=20.0))
    cam = rig.spec.camera
    meas = rig.orientation(np.array([cam.mid_time(rig.frame_time(i)) for i in range(600)]))
    r0 = BorderConstraint(cam, 1.03).ball_radius()
    print(f"r0 from a 1.03 zoom crop: {math.degrees(r0):.3f} deg")
    for solver in Solver:
        cfg = RegressionConfig(alpha=50.0, r0=r0, solver=solver, max_iter=300 if quick else 5000)
        t0 = time.perf_counter()
        res = solve(meas, cfg)
        dt = time.perf_counter() - t0
        it = len(res.log) - 1
        obj = [lg.objective for lg in res.log]
        picks = sorted({0, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, it} & set(range(it + 1)))
        print(
            f"{solver.value:20s}: {it} iterations ({'converged' if res.converged else 'cap'}),"
            f" {dt / max(it, 1) * 1e3:.2f} ms/iteration = "
            f"{dt / max(it, 1) / 600 * 1e6:.1f} us/iteration/frame, max violation "
            f"{max(lg.max_violation for lg in res.log):.1e} rad, "
            f"{int(np.sum((meas.inv() * res.rotations).magnitude() > 0.999 * r0))} of 600 frames"
            f" on their ball's boundary"
        )
        print("   objective: " + ", ".join(f"[{p}] {obj[p]:.6f}" for p in picks))


def _euroc_tracks(video: Path, n_max: int) -> list[tuple[int, np.ndarray, np.ndarray]]:
    cap = cv2.VideoCapture(str(video))
    prev = None
    out = []
    i = 0
    while i < n_max:
        ok, img = cap.read()
        if not ok:
            break
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
        if prev is not None:
            p0 = cv2.goodFeaturesToTrack(prev, 300, 0.01, 12)
            if p0 is not None:
                p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, gray, p0, None, winSize=(21, 21))
                p1b, st2, _ = cv2.calcOpticalFlowPyrLK(gray, prev, p1, None, winSize=(21, 21))
                fb = np.linalg.norm((p1b - p0).reshape(-1, 2), axis=1)
                good = (st.ravel() == 1) & (st2.ravel() == 1) & (fb < 0.3)
                out.append((i - 1, p0.reshape(-1, 2)[good], p1.reshape(-1, 2)[good]))
        prev = gray
        i += 1
    return out


def euroc(quick: bool) -> None:
    print("\n== 5. EuRoC V1_01 cam0 + imu0 (real data) ==")
    shared = _shared()
    meta = shared / "media/mav_euroc_v101_meta" if shared else None
    video = shared / "media/mav_euroc_v101_cam0_752x480_lossless.mp4" if shared else None
    if meta is None or video is None or not meta.is_dir() or not video.exists():
        print("skipped: <shared>/media/mav_euroc_v101_* not found")
        return
    camy = yaml.safe_load((meta / "cam0_sensor.yaml").read_text().replace("%YAML:1.0", ""))
    t_bs = np.array(camy["T_BS"]["data"], dtype=np.float64).reshape(4, 4)
    fu, fv, cu, cv = camy["intrinsics"]
    k1, k2, p1, p2 = camy["distortion_coefficients"]
    # body = IMU frame (imu0 T_BS = I): R_BS maps camera -> IMU, so cam_from_gyro = R_BS^T
    r_cg_truth = Rotation.from_matrix(t_bs[:3, :3].T)
    imu = np.loadtxt(meta / "imu0_window.csv", delimiter=",", comments="#")
    cams = np.loadtxt(meta / "cam0_data.csv", delimiter=",", comments="#", usecols=0)
    t0 = cams[0] * 1e-9 - 1.0  # a small epoch keeps float64 precision (ns -> s)
    t_imu = imu[:, 0] * 1e-9 - t0
    t_cam = cams * 1e-9 - t0
    buf = ImuBuffer(ImuBufferConfig(retention_s=1e3))
    rep = buf.push(ImuBatch(t_imu, imu[:, 1:4], imu[:, 4:7]))
    print(
        f"IMU: {rep.accepted} of {rep.received} samples accepted, gaps {len(rep.gaps)}, "
        f"rate {1 / np.median(np.diff(t_imu)):.0f} Hz; mean gyro "
        f"{np.round(imu[:, 1:4].mean(0) * 1e3, 2)} mrad/s, std "
        f"{np.round(imu[:, 1:4].std(0) * 1e3, 2)} mrad/s"
    )
    tracks = _euroc_tracks(video, 40 if quick else 95)
    flow = np.median(np.concatenate([np.linalg.norm(b - a, axis=1) for _, a, b in tracks]))
    print(
        f"KLT: {len(tracks)} frame pairs, median {np.median([len(a) for _, a, _ in tracks]):.0f}"
        f" tracks, median image motion {flow:.3f} px/frame"
    )
    start = CameraModel(
        width=752,
        height=480,
        focal_px=0.5 * (fu + fv),
        cx=cu,
        cy=cv,
        distortion=(k1, k2, p1, p2, 0.0),
    )
    # the rough start of the rotation: T_BS rounded to the nearest axis permutation (the
    # nominal mounting an installer would enter), a few degrees from the truth
    nominal = np.round(r_cg_truth.as_matrix())
    start = start.model_copy(
        update={"cam_from_gyro": tuple(Rotation.from_matrix(nominal).as_quat())}
    )
    start = CameraModel.model_validate(start.model_dump())
    cfg = CalibrationConfig(
        init_f_rel=0.02, init_c_px=2.0, init_rot_deg=3.0, sigma_px=0.3, constraint=CONSTRAINT
    )
    cal = OnlineCalibrator(start, cfg)
    oks = 0
    for i, a, b in tracks:
        oks += cal.update(TrackPair(t_cam[i], t_cam[i + 1], a, b), buf).ok
    e = cal.estimate()
    c = e.camera
    rot_err = math.degrees((c.r_cg * r_cg_truth.inv()).magnitude())
    print(
        f"calibration ({oks} of {len(tracks)} updates accepted), start: dataset intrinsics, "
        f"T_BS rounded to axes ({math.degrees((start.r_cg * r_cg_truth.inv()).magnitude()):.2f}"
        f" deg from T_BS), "
        f"t_d = t_r = 0, zero bias"
    )
    print(
        f"  f {c.f:.2f} px (dataset {0.5 * (fu + fv):.2f}, std {e.std.f_px:.2f}); t_d "
        f"{c.gyro_delay_s * 1e3:+.2f} ms (std {e.std.delay_s * 1e3:.2f}); t_r "
        f"{c.readout_s * 1e3:.2f} ms (std {e.std.readout_s * 1e3:.2f}; the MT9M034 is "
        f"global shutter: 0)"
    )
    print(
        f"  bias {np.round(c.bias * 1e3, 2)} mrad/s (std {np.round(np.array(e.std.bias) * 1e3, 2)})"
    )
    print(
        f"  cam_from_gyro vs T_BS: {rot_err:.2f} deg apart (std per axis "
        f"{np.round(e.std.rot_deg, 2)} deg)"
    )
    # observability probes: start at the dataset's calibration (and the bias just found)
    # with one parameter off, and see whether the clip pulls it back
    base = start.model_copy(
        update={
            "cam_from_gyro": tuple(r_cg_truth.as_quat()),
            "gyro_bias": tuple(float(v) for v in c.bias),
        }
    )
    probes = {
        "f +3 %": {"focal_px": 1.03 * 0.5 * (fu + fv)},
        "q_c 3 deg about x": {
            "cam_from_gyro": tuple(
                (Rotation.from_rotvec([math.radians(3.0), 0.0, 0.0]) * r_cg_truth).as_quat()
            )
        },
        "t_d +10 ms": {"gyro_delay_s": 0.01},
    }
    for name, upd in probes.items():
        pc = CameraModel.model_validate({**base.model_dump(), **upd})
        cal_p = OnlineCalibrator(pc, cfg.model_copy(update={"warmup_updates": 0}))
        for i, a, b in tracks:
            cal_p.update(TrackPair(t_cam[i], t_cam[i + 1], a, b), buf)
        ep = cal_p.estimate()
        cp = ep.camera
        if name.startswith("f"):
            res = f"f {cp.f:.2f} px (start {pc.f:.2f}, dataset {0.5 * (fu + fv):.2f}, std "
            res += f"{ep.std.f_px:.2f})"
        elif name.startswith("q"):
            res = (
                f"{math.degrees((cp.r_cg * r_cg_truth.inv()).magnitude()):.2f} deg from T_BS"
                f" (start 3.00, std per axis {np.round(ep.std.rot_deg, 2)})"
            )
        else:
            res = f"t_d {cp.gyro_delay_s * 1e3:+.2f} ms (start +10.00, std "
            res += f"{ep.std.delay_s * 1e3:.2f})"
        print(f"  probe {name:18s} -> {res}")
    rate = np.linalg.norm(imu[:, 1:4] - c.bias, axis=1)
    print(
        f"  observability: |w - b| median {np.median(rate) * 1e3:.1f} mrad/s -> "
        f"{np.median(rate) / 20 * c.f:.2f} px/frame of rotation-induced motion"
    )


PER_ROW_2D = ("combi-per", "reglpos-per")
PER_ROW_GYRO = ("combi-per-gyro", "regkal-per-gyro", "gyro-slerp", "gyro-ukf")
PER_ROW_LOWPASS = ("combi-per-gyro", "regkal-per-gyro")
LOWPASS_HZ = 30.0
WIDE_PROC_WIDTH = 1280
"""A processing width for 1080p at which the tracks resolve more (the default is 576)."""
WIDE_LOWPASS_HZ = (30.0, 24.0)
"""The wide gyro settings' low-pass cutoffs (above the clip's 8-20 Hz vibration)."""
CONSUMER_GYRO = 2.4e-4
"""rad/s/sqrt(Hz): a consumer MEMS gyro's datasheet noise (0.014 deg/s/sqrt(Hz)); the
preset's 4e-3 (``sim.synthetic._REAL_IMU``) is 17 times that, a gyro on a vibrating mount."""


def per_row(quick: bool) -> None:
    from service.engine import EngineConfig, GyroConfig, Method
    from service.engine.config import TrackerConfig
    from service.evaluation.clips import SyntheticSpec, open_source
    from service.evaluation.stress import ClipScore, score_clip
    from service.media.shared import find_shared_dir

    frames = 60 if quick else 250

    def scored(
        methods: tuple[str, ...],
        scene: tuple[tuple[str, float], ...],
        engine: EngineConfig | None = None,
    ) -> tuple[dict[str, ClipScore], bool]:
        """The settings' scores on the clip, and whether it has the orthophoto texture."""
        spec = SyntheticSpec(
            "syn-rolling-shutter-1080p",
            "rolling_shutter",
            1920,
            1080,
            frames,
            "campus_roundabout_orthophoto_cropped_2612x3940.jpg",
            seed=6,
            scene=scene,
        )
        source = open_source(spec, find_shared_dir())
        real = source.clip is not None and source.clip.config.texture is not None
        scores = score_clip(source, [Method(m) for m in methods], engine=engine, rows=54)
        return {s.method: s for s in scores}, real

    t0 = time.perf_counter()
    scores, real = scored(PER_ROW_2D + PER_ROW_GYRO, ())
    consumer_noise = (("gyro_noise", CONSUMER_GYRO),)
    consumer, _ = scored(PER_ROW_GYRO, consumer_noise)  # same frames
    low = EngineConfig(gyro=GyroConfig(lowpass_hz=LOWPASS_HZ))
    lowpassed, _ = scored(PER_ROW_LOWPASS, (), low)
    consumer_low, _ = scored(PER_ROW_LOWPASS, consumer_noise, low)
    fitted = EngineConfig(gyro=GyroConfig(calibration_gyro_noise=None))
    noise_fitted, _ = scored(PER_ROW_LOWPASS, (), fitted)
    texture = "orthophoto" if real else "procedural"
    print(
        f"\n== per-row error: SYNTHETIC 1920x1080 rolling-shutter clip, {frames} frames "
        f"({texture} texture), 16 x 54 grid, full-res px, {time.perf_counter() - t0:.0f} s"
    )
    cols = f"{'row mean':>9}{'worst row':>10}{'frame p95':>10}{'lock %':>8}{'fps':>7}"
    print(f"   {'setting':<46}{cols}")
    rows = [(name, s) for name, s in scores.items()]
    rows += [(f"{name}, consumer gyro", s) for name, s in consumer.items()]
    rows += [(f"{name}, low-pass", s) for name, s in lowpassed.items()]
    rows += [(f"{name}, consumer, low-pass", s) for name, s in consumer_low.items()]
    rows += [(f"{name}, gyro noise fitted", s) for name, s in noise_fitted.items()]

    def show(name: str, s: ClipScore) -> None:
        print(
            f"   {name:<46}{s.per_row.mean():9.3f}{s.per_row.max():10.3f}{s.p95_px:10.3f}"
            f"{100 * s.lock_share:8.1f}{s.fps:7.1f}"
        )

    for name, s in rows:
        show(name, s)
    best_2d = min(scores[m].per_row.mean() for m in PER_ROW_2D)
    print(f"   best 2D {best_2d:.3f} px (target: a gyro setting <= 0.33 x that and <= 0.3 px)")
    for label, table in (
        ("the preset's gyro (4e-3)", scores),
        ("a consumer gyro", consumer),
        (f"the preset's gyro, low-pass {LOWPASS_HZ:.0f} Hz", lowpassed),
        (f"a consumer gyro, low-pass {LOWPASS_HZ:.0f} Hz", consumer_low),
    ):
        best = min(table, key=lambda m: table[m].per_row.mean())
        g = table[best].per_row.mean()
        print(f"   {label}: best {best} {g:.3f} px = {g / best_2d:.2f} x best 2D")
    best_gyro = min(PER_ROW_GYRO, key=lambda m: scores[m].per_row.mean())
    ys = scores[best_gyro].row_ys
    picks = np.linspace(0, len(ys) - 1, 7).round().astype(int)
    head = "".join(f"{ys[k]:>8.0f}" for k in picks)
    print(f"   per-row profile, sensor y: {head}")
    for name, s in ((PER_ROW_2D[0], scores[PER_ROW_2D[0]]), (best_gyro, scores[best_gyro])):
        row = "".join(f"{s.per_row[k]:8.3f}" for k in picks)
        print(f"   {name:<26}{row}")
    best_low = min(lowpassed, key=lambda m: lowpassed[m].per_row.mean())
    row = "".join(f"{lowpassed[best_low].per_row[k]:8.3f}" for k in picks)
    print(f"   {best_low + ', low-pass':<26}{row}")
    row = "".join(f"{consumer[best_gyro].per_row[k]:8.3f}" for k in picks)
    print(f"   {best_gyro + ', consumer':<26}{row}")

    # What the image side resolves: the KLT tracks (registration and row bands) live at
    # the processing width, and at the default one they set the gyro settings' floor.
    tracker = TrackerConfig(proc_width=WIDE_PROC_WIDTH)
    wide_2d, _ = scored(PER_ROW_2D, (), EngineConfig(tracker=tracker))
    wide_gyro = {
        hz: scored(
            PER_ROW_LOWPASS, (), EngineConfig(tracker=tracker, gyro=GyroConfig(lowpass_hz=hz))
        )[0]
        for hz in WIDE_LOWPASS_HZ
    }
    default_width = TrackerConfig().proc_width
    print(
        f"   tracker.proc_width {WIDE_PROC_WIDTH} (default {default_width}; the fps column "
        "is the price):"
    )
    wide_rows = list(wide_2d.items())
    for hz, table in wide_gyro.items():
        wide_rows += [(f"{name}, low-pass {hz:.0f} Hz", s) for name, s in table.items()]
    for name, s in wide_rows:
        show(f"{name}, width {WIDE_PROC_WIDTH}", s)
    wide_best_2d = min(s.per_row.mean() for s in wide_2d.values())
    # the target's yardstick: the best 2D setting measured on the clip, at either width
    best_any_2d = min(best_2d, wide_best_2d)
    for hz, table in wide_gyro.items():
        wide_best = min(table, key=lambda m: table[m].per_row.mean())
        g = table[wide_best].per_row.mean()
        print(
            f"   width {WIDE_PROC_WIDTH}: best {wide_best}, low-pass {hz:.0f} Hz {g:.3f} px = "
            f"{g / wide_best_2d:.2f} x the best 2D at the same width ({wide_best_2d:.3f}), "
            f"{g / best_2d:.2f} x the best 2D at the default width, "
            f"{g / best_any_2d:.2f} x the best 2D setting measured (target <= 0.33 and "
            f"<= 0.3 px: {'met' if g <= best_any_2d / 3 and g <= 0.3 else 'not met'})"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="short run")
    args = ap.parse_args()
    limit_blas(DEFAULT_BLAS_THREADS)  # as the service runs its feeds (service/runtime/threads.py)
    calibration(args.quick)
    throughput(args.quick)
    smoothers(args.quick)
    regression(args.quick)
    per_row(args.quick)
    euroc(args.quick)


if __name__ == "__main__":
    main()
