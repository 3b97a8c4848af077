"""The gyro in the engine (service/engine/inertial.py, rotation_modes.py): the gyro's rows
straighten a rolling-shutter frame, the gyro-only settings keep their crop inside the
frame, combi-per-gyro registers, the online calibration converges from a rough start,
and the camera model is one validated config."""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from service.arrays import F64
from service.camera_model import CalibrationPrior
from service.engine import EngineConfig, Method, Stabilizer
from service.engine.config import (
    CameraConfig,
    GyroConfig,
    Mode,
    Motion,
    RollingShutterConfig,
    RollingShutterSource,
)
from service.engine.inertial import calibration_config
from service.evaluation.stress import camera_config
from service.gyro.calibration import CalibrationConfig
from service.gyro.camera import CameraModel
from service.gyro.imu import ImuBatch, ImuBuffer, ImuBufferConfig
from service.gyro.measurement import Constraint
from service.quality.registration import grid_points
from service.sim.synthetic import SceneConfig, SyntheticClip

QUIET: dict[str, Any] = {"gyro_noise": 0.0, "gyro_bias_std": 0.0, "gyro_bias_walk": 0.0}
STILL: dict[str, Any] = {
    "drift_m": 0.0,
    "altitude_std_m": 0.0,
}  # rotation only: the gyro sees everything


def rs_clip(n: int, *, width: int = 640, height: int = 360, **extra: Any) -> SyntheticClip:
    return SyntheticClip(
        SceneConfig.rolling_shutter(n_frames=n, width=width, height=height, **extra)
    )


def engine(
    clip: SyntheticClip,
    method: Method,
    calibrate: bool = False,
    rows: RollingShutterSource = RollingShutterSource.AUTO,
    camera: CameraConfig | None = None,
) -> Stabilizer:
    cam = camera if camera is not None else camera_config(clip.calibration, gyro=True)
    cfg = EngineConfig(
        method=method,
        camera=cam,
        gyro=GyroConfig(calibrate=calibrate),
        rolling_shutter=RollingShutterConfig(source=rows),
    )
    stab = Stabilizer(cfg)
    log = clip.imu()
    buf = ImuBuffer(ImuBufferConfig(retention_s=3600.0))
    buf.push(ImuBatch(log.t, log.gyro))
    stab.attach_imu(buf)
    return stab


def sensor_points_of_ground_line(clip: SyntheticClip, i: int, x_ref: float) -> F64:
    """Sensor px of frame i that show the reference view's column ``x_ref`` (a straight
    ground line across the rows): the fixed point of ``true_points(i, s) = target``."""
    h = clip.config.height
    target = np.column_stack([np.full(40, x_ref), np.linspace(0.05 * h, 0.95 * h, 40)])
    s = target.copy()
    for _ in range(30):
        s = s + (target - clip.true_points(i, s))
    return s


def straightness(p: F64) -> float:
    """Largest distance (px) of points (N, 2) from their least-squares line."""
    c = p - p.mean(axis=0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    return float(np.abs(c @ vt[1]).max())


def test_gyro_rows_straighten_ground_lines() -> None:
    """A straight ground line is a wobbling curve in a rolling-shutter frame; through the
    gyro's rows (the frame's middle-row pose, a homography of the ground) it is straight."""
    clip = rs_clip(8, **QUIET, **STILL)
    stab = engine(clip, Method.COMBI_PER, rows=RollingShutterSource.GYRO)  # the gyro's alone
    worst_raw, worst_fixed = 0.0, 0.0
    for i in range(8):
        res = stab.process(clip.frame(i), render=False, ts=clip.frame_time(i))
        assert res.geometry is not None and res.geometry.rows is not None
        for x_ref in (100.0, 320.0, 540.0):
            s = sensor_points_of_ground_line(clip, i, x_ref)
            worst_raw = max(worst_raw, straightness(s))
            worst_fixed = max(worst_fixed, straightness(res.geometry.ideal(s)))
    assert worst_raw > 0.3  # 30 ms readout, 2-4 px vibration: visibly bent
    assert worst_fixed < 0.05 < 0.1 * worst_raw
    assert stab.counters.imu_frames == 8


@pytest.mark.parametrize("method", [Method.GYRO_SLERP, Method.GYRO_UKF])
def test_gyro_smoothers_keep_the_crop_inside(method: Method) -> None:
    """The output's boundary, mapped back through the applied map (crop, stabilising
    rotation, rows), stays inside the input frame on every frame (the black-border
    projection), while the output does move against the input (it smooths)."""
    clip = rs_clip(50, sway_deg=1.0, jitter_deg=0.1)
    stab = engine(clip, method)
    w, h = clip.config.width, clip.config.height
    edge = np.linspace(0.0, 1.0, 9)
    boundary = np.concatenate(
        [
            np.column_stack([edge * (w - 1), 0 * edge]),
            np.column_stack([edge * (w - 1), 0 * edge + h - 1]),
            np.column_stack([0 * edge, edge * (h - 1)]),
            np.column_stack([0 * edge + w - 1, edge * (h - 1)]),
        ]
    )
    moved = 0.0
    slack = 2.0  # px: the rows move the boundary around the middle-row pose (margin 4 px)
    for i in range(50):
        res = stab.process(clip.frame(i), render=False, ts=clip.frame_time(i))
        assert res.geometry is not None
        src = res.geometry.source_points(res.warp, boundary)
        assert np.isfinite(src).all()
        assert src[:, 0].min() >= -0.5 - slack and src[:, 0].max() <= w - 0.5 + slack
        assert src[:, 1].min() >= -0.5 - slack and src[:, 1].max() <= h - 0.5 + slack
        moved = max(moved, float(np.abs(res.corners).max()))
    assert moved > 1.0


def test_combi_gyro_registers_a_rolling_shutter_clip() -> None:
    """combi-per-gyro (the gyro's S_i, rows from the gyro) against the clip's exact truth:
    every frame locked, well under the plain 2D engine's error (the reference's own
    rolling shutter, which the plain engine cannot see)."""
    clip = rs_clip(40, **STILL)
    pts = grid_points(clip.config.width, clip.config.height)
    stabs = {"gyro": engine(clip, Method.COMBI_PER_GYRO), "plain": Stabilizer(EngineConfig())}
    err: dict[str, list[float]] = {k: [] for k in stabs}
    for i in range(40):
        frame, truth = clip.frame(i), clip.true_points(i, pts)
        for k, stab in stabs.items():
            res = stab.process(frame, render=False, ts=clip.frame_time(i))
            err[k].append(float(np.linalg.norm(res.map_points(pts) - truth, axis=1).mean()))
    assert stabs["gyro"].counters.locked == 40
    assert np.mean(err["gyro"]) < 0.5 * np.mean(err["plain"])


@pytest.mark.slow
def test_online_calibration_converges_from_a_rough_start() -> None:
    """The issue's calibration targets on the image path, on the 1080p clip of
    ``bench.gyro_engine_bench`` (30 ms readout, 4 ms delay, 5 deg mounting, a consumer MEMS
    gyro: 2.4e-4 rad/s/sqrt(Hz), bias 0.01 rad/s walking, cars, the drone drifting in the
    wind), 20 s, from t_r = t_d = 0, a nominal 70 deg field of view (true 60 deg: f 19 %
    off), no bias, q_c = identity: t_d within 0.5 ms, t_r within 1 ms, f within 0.5 %, q_c
    within 0.3 deg. What earns it: every one of the first 250 frame pairs is calibrated
    (``gyro.calibration_burst``, while the EKF's own uncertainty says it has not converged;
    every third pair from the start ends at q_c 0.83 deg), and ``b_g`` walks fast enough
    to carry the image motion of the drift (``gyro.bias_walk``; with the gyro's own walk,
    2e-4, q_c ends at 0.56 deg: docs/CONVENTIONS.md, "Gyro in the engine")."""
    clip = SyntheticClip(SceneConfig.rolling_shutter(width=1920, height=1080, gyro_noise=2.4e-4))
    cal = clip.calibration
    rough = CameraConfig(fov_deg=70.0)
    stab = Stabilizer(EngineConfig(method=Method.COMBI_PER_GYRO, camera=rough))
    log = clip.imu()
    buf = ImuBuffer(ImuBufferConfig(retention_s=3600.0))
    buf.push(ImuBatch(log.t, log.gyro))
    stab.attach_imu(buf)
    res = None
    for i in range(500):
        res = stab.process(clip.frame(i), render=False, ts=clip.frame_time(i))
    assert res is not None and res.calibration is not None
    est = res.calibration.camera
    assert abs(est.gyro_delay_s - cal.gyro_delay_s) < 0.5e-3
    assert abs(est.readout_s - cal.readout_s) < 1e-3
    assert abs(est.f / cal.k[0, 0] - 1.0) < 0.005
    w, x, y, z = cal.cam_from_gyro_wxyz
    q_err = (est.r_cg * Rotation.from_quat([x, y, z, w]).inv()).magnitude()
    assert math.degrees(q_err) < 0.3
    assert res.calibration.updates > 300  # the burst: every pair of the first 250
    assert stab.counters.calibration_updates == res.calibration.updates


def test_calibration_freezes_live() -> None:
    clip = rs_clip(12)
    stab = engine(clip, Method.COMBI_PER_GYRO, calibrate=True)
    for i in range(6):
        stab.process(clip.frame(i), render=False, ts=clip.frame_time(i))
    frozen = stab.config.model_copy(
        update={"gyro": stab.config.gyro.model_copy(update={"freeze": True})}
    )
    stab.reconfigure(frozen)
    before = stab.counters.calibration_updates
    for i in range(6, 12):
        res = stab.process(clip.frame(i), render=False, ts=clip.frame_time(i))
        assert not res.reference_reset  # a live switch: no restart
    assert stab.counters.calibration_updates == before
    assert res.calibration is not None and res.calibration.frozen


def test_a_feed_that_is_behind_leaves_the_calibration_burst_to_later_frames() -> None:
    """A live feed tells the engine when a newer frame already waits (``behind``): the
    calibration's burst then leaves that pair out (counted in ``calibration_deferred``)
    and keeps its regular cadence, every ``calibrate_every``-th pair; the pairs the burst
    has left are taken when frames come in time again, so a feed that falls behind
    delays the burst's updates and loses none."""
    clip = rs_clip(31)
    stab = engine(clip, Method.COMBI_PER_GYRO, calibrate=True)
    assert stab.config.gyro.calibrate_every == 3
    for i in range(16):  # 15 pairs behind: only pairs 3, 6, 9, 12 and 15 are calibrated
        stab.estimate(clip.frame(i), ts=clip.frame_time(i), behind=True)
    c = stab.counters
    assert c.calibration_deferred == 10
    assert 3 <= c.calibration_updates <= 5
    was = c.calibration_updates
    for i in range(16, 31):  # 15 pairs in time: the burst takes every one
        res = stab.estimate(clip.frame(i), ts=clip.frame_time(i))
    assert c.calibration_deferred == 10
    assert c.calibration_updates - was >= 12
    assert res.calibration is not None and res.calibration.updates == c.calibration_updates


def test_camera_model_is_one_validated_config() -> None:
    cam = CameraConfig(
        focal_px=900.0, readout_s=0.03, gyro_delay_s=-0.01, cam_from_gyro=(0.0, 0.0, -0.5, -0.5)
    )
    q = cam.cam_from_gyro
    assert q[3] > 0 and math.isclose(float(np.linalg.norm(q)), 1.0)  # unit, w >= 0
    again = CameraConfig.model_validate_json(cam.model_dump_json())  # persisted, PATCHed
    view = CameraModel.of(cam, 1280, 720)
    for other in (again, view.config):  # equal up to the quaternion's renormalisation
        assert np.allclose(other.cam_from_gyro, q, rtol=0.0, atol=1e-15)
        assert other.model_dump(exclude={"cam_from_gyro"}) == cam.model_dump(
            exclude={"cam_from_gyro"}
        )
    assert view.f == 900.0 and view.readout_s == 0.03
    assert np.allclose(view.K, cam.matrix(1280, 720))
    with pytest.raises(ValueError):
        CameraConfig(gyro_bias=(math.nan, 0.0, 0.0))
    cfg = EngineConfig.model_validate({"camera": {"readout_s": 0.02, "gyro_delay_s": 0.004}})
    assert cfg.camera.rolling and not CameraConfig().rolling


def test_methods_name_their_parts() -> None:
    assert Method.COMBI_PER_GYRO.mode is Mode.COMBI
    assert Method.COMBI_PER_GYRO.motion is Motion.GYRO
    assert Method.GYRO_SLERP.mode is Mode.SLERP and Method.GYRO_UKF.mode is Mode.UKF
    assert Method.GYRO_REGRESSION.mode is Mode.REGRESSION
    assert all(m.needs_imu for m in Method if m.value.startswith("gyro-") or "gyro" in m.value)
    assert not any(m.needs_imu for m in Method if "gyro" not in m.value)


def test_gyro_methods_without_imu_never_raise() -> None:
    """A gyro setting on a feed without IMU samples coasts (identity rows, no S_i)."""
    clip = rs_clip(5)
    for method in (Method.COMBI_PER_GYRO, Method.GYRO_SLERP):
        stab = Stabilizer(EngineConfig(method=method))
        for i in range(5):
            res = stab.process(clip.frame(i))
            assert np.isfinite(res.warp).all() and res.output is not None


def test_an_adopted_calibration_starts_from_its_uncertainties() -> None:
    """A camera model with ``calibration_std`` (what adopting the online calibration
    stores) starts the EKF from those uncertainties and without the rough start's warm-up;
    without it, from the rough start's."""
    clip = rs_clip(4)
    cam = camera_config(clip.calibration, gyro=True)
    prior = CalibrationPrior(
        f_px=3.0, c_px=5.0, readout_s=3e-4, delay_s=4e-5, bias=2e-3, rot_deg=0.25
    )
    rough = calibration_config(EngineConfig(), Constraint.AUTO, CameraModel.of(cam, 640, 360))
    assert rough == CalibrationConfig(bias_walk=GyroConfig().bias_walk)
    measured = EngineConfig(gyro=GyroConfig(calibration_gyro_noise=None))
    eiv = calibration_config(measured, Constraint.AUTO, CameraModel.of(cam, 640, 360))
    assert eiv.gyro_noise is None and rough.gyro_noise == 0.0
    model = CameraModel.of(cam.model_copy(update={"calibration_std": prior}), 640, 360)
    adopted = calibration_config(EngineConfig(), Constraint.AUTO, model)
    assert adopted.warmup_updates == 0
    assert math.isclose(adopted.init_f_rel * model.f, 3.0)
    assert (adopted.init_readout_s, adopted.init_delay_s) == (3e-4, 1e-4)  # t_d: a floor
    assert (adopted.init_rot_deg, adopted.init_bias) == (0.25, 2e-3)
    stab = engine(clip, Method.COMBI_PER_GYRO, calibrate=True, camera=model.config)
    res = stab.process(clip.frame(0), render=False, ts=clip.frame_time(0))
    assert res.calibration is not None
    assert math.isclose(res.calibration.std.f_px, 3.0, rel_tol=1e-6)
    assert math.isclose(max(res.calibration.std.rot_deg), 0.25, rel_tol=1e-6)


def test_the_calibration_carries_on_through_a_size_change_and_a_rebuild() -> None:
    """The online calibration is kept when the engine rebuilds: at another frame size
    (the same scene, streamed at twice the size) the new EKF starts from the estimate so
    far scaled to that size, with its uncertainties instead of a rough start's; a PATCH
    that rebuilds (the filter) keeps it as it is; a new camera model starts from that."""
    clip = rs_clip(16)
    stab = engine(clip, Method.COMBI_PER_GYRO, calibrate=True)
    for i in range(8):
        res = stab.process(clip.frame(i), render=False, ts=clip.frame_time(i))
    assert res.calibration is not None and res.calibration.updates > 0
    small = res.calibration

    def big(i: int) -> np.ndarray:
        return cv2.resize(clip.frame(i), (1280, 720), interpolation=cv2.INTER_LINEAR)

    res = stab.process(big(8), render=False, ts=clip.frame_time(8))
    assert res.calibration is not None and stab.counters.size_changes == 1
    cam, was = res.calibration.camera, small.camera
    assert (cam.width, cam.height) == (1280, 720)
    assert math.isclose(cam.f, 2.0 * was.f, rel_tol=1e-9)
    cx, cy = was.principal_point
    assert np.allclose(cam.principal_point, ((cx + 0.5) * 2 - 0.5, (cy + 0.5) * 2 - 0.5))
    assert (cam.readout_s, cam.gyro_delay_s) == (was.readout_s, was.gyro_delay_s)
    assert np.allclose(cam.cam_from_gyro, was.cam_from_gyro) and cam.gyro_bias == was.gyro_bias
    sd, was_sd = res.calibration.std, small.std  # started from what it knew, not afresh:
    assert math.isclose(sd.f_px, 2.0 * was_sd.f_px, rel_tol=1e-3)  # (a rough start: 108)
    assert math.isclose(sd.delay_s, was_sd.delay_s, rel_tol=1e-3)
    assert sd.f_px < CalibrationConfig().init_f_rel * cam.f

    for i in range(9, 12):
        res = stab.process(big(i), render=False, ts=clip.frame_time(i))
    assert res.calibration is not None
    before = res.calibration.camera
    tuned = stab.config.model_copy(
        update={"filter": stab.config.filter.model_copy(update={"process_noise": 0.5})}
    )
    for i, noise in ((12, 0.5), (13, 0.4)):  # the second before the EKF's next update
        tuned = stab.config.model_copy(
            update={"filter": stab.config.filter.model_copy(update={"process_noise": noise})}
        )
        stab.reconfigure(tuned)
        res = stab.process(big(i), render=False, ts=clip.frame_time(i))
        # a rebuild that keeps the reference (tests/engine/test_reconfigure.py)
        assert not res.reference_reset and res.calibration is not None
        assert res.calibration.updates == 0
        assert math.isclose(res.calibration.camera.f, before.f, rel_tol=1e-9)
        assert res.calibration.camera.gyro_delay_s == before.gyro_delay_s

    given = stab.config.camera.model_copy(update={"focal_px": 1000.0, "size": None})
    stab.reconfigure(stab.config.model_copy(update={"camera": given}))
    res = stab.process(big(14), render=False, ts=clip.frame_time(14))
    assert res.calibration is not None and res.calibration.camera.f == 1000.0


def test_gyro_lowpass_lowers_the_row_error_of_a_noisy_gyro_and_switches_live() -> None:
    """The rolling-shutter preset's vibrating-mount gyro (4e-3 rad/s/sqrt(Hz), 8-20 Hz
    vibration): low-passed at 30 Hz, the error of every grid point (each row against its
    own true pose) is lower than unfiltered on the same frames; the cutoff switches on a
    running feed without a new reference, and its frames then wait for the samples the
    filter reads after their last row (1.5 / 30 s), which a live feed's hold for lagging
    samples adds to its ``input.imu_hold_ms``."""
    n = 40
    clip = rs_clip(n + 1, width=960, height=540)  # at 640x360 the noise is 0.09 px per sample
    pts = grid_points(clip.config.width, clip.config.height, 16, 12)
    errors = {}
    for cutoff in (0.0, 30.0):
        stab = engine(clip, Method.REGKAL_PER_GYRO)
        stab.reconfigure(
            stab.config.model_copy(
                update={"gyro": stab.config.gyro.model_copy(update={"lowpass_hz": cutoff})}
            )
        )
        errs = []
        for i in range(n):
            res = stab.process(clip.frame(i), render=False, ts=clip.frame_time(i))
            assert i == 0 or not res.reference_reset
            if i >= 10:
                errs.append(np.linalg.norm(res.map_points(pts) - clip.true_points(i, pts), axis=1))
        errors[cutoff] = float(np.mean(errs))
    assert errors[30.0] < 0.9 * errors[0.0], errors  # 0.087 against 0.109 px

    t = clip.frame_time(n)
    off = stab.config.model_copy(
        update={"gyro": stab.config.gyro.model_copy(update={"lowpass_hz": 0.0})}
    )
    on_until = stab.imu_needed_until(t)
    assert stab.imu_lead_s() == pytest.approx(0.05)  # a live feed's hold adds it
    stab.reconfigure(off)
    res = stab.process(clip.frame(n), render=False, ts=t)
    assert not res.reference_reset  # live: the reference stays
    off_until = stab.imu_needed_until(t)
    assert on_until is not None and off_until is not None
    assert on_until - off_until == pytest.approx(0.05)
    assert stab.imu_lead_s() == 0.0
