"""Calibration EKF: the measurement and its Jacobians, and convergence from a rough start
on synthetic data with known parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.gyro.calibration import CalibrationConfig, OnlineCalibrator, TrackPair, gyro_errors
from service.gyro.camera import CameraModel
from service.gyro.imu import ImuBuffer, ImuBufferConfig
from service.gyro.measurement import (
    SCALE,
    Constraint,
    Normals,
    common_rows,
    normals,
    rotation_rows,
    triplet_rows,
)
from service.gyro.synthetic import RigSpec, SyntheticRig

HOVER = {"velocity_m_s": (0.02, 0.01, 0.0), "depth_m": (40.0, 80.0)}
WALK = {"velocity_m_s": (1.5, 0.3, 0.6), "depth_m": (2.0, 10.0)}


def _setup(**spec: object) -> tuple[SyntheticRig, ImuBuffer]:
    rig = SyntheticRig(RigSpec(**spec))  # type: ignore[arg-type]
    buf = ImuBuffer(ImuBufferConfig(retention_s=1e3))
    buf.push(rig.all_imu())
    return rig, buf


@pytest.mark.parametrize("constraint", list(Constraint))
def test_jacobians_match_finite_differences(constraint: Constraint) -> None:
    rig, buf = _setup(**WALK)
    cam = rig.spec.camera.model_copy(update={"distortion": (-0.2, 0.05, 0.001, 0.0, 0.0)})
    cal = OnlineCalibrator(cam, CalibrationConfig(constraint=constraint))
    tr = rig.tracks(10)
    x = cal._x_si()
    x[0] *= 1.03
    x[4] += 0.004
    x[5:8] += 0.01
    x[8:11] += 0.01

    def rows(xx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        nm = normals(xx, cal._rotation, tr.t0, tr.t1, tr.p0, tr.p1, buf, cam, constraint, 0.5)
        assert nm is not None
        if constraint == Constraint.ROTATION:
            r, h = rotation_rows(nm)
            return r.reshape(-1), h.reshape(-1, 11)
        return nm.n.reshape(-1), nm.dn_dx.reshape(-1, 11)

    _, jac = rows(x)
    steps = np.array([1e-2, 1e-2, 1e-2, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6])
    for j in range(11):
        xp, xm = x.copy(), x.copy()
        xp[j] += steps[j]
        xm[j] -= steps[j]
        fd = (rows(xp)[0] - rows(xm)[0]) / (2 * steps[j]) * SCALE[j]
        # analytic = exact for f, c; first order in the rotation over a frame interval for
        # the bias, and neglecting the bias change of the rate for t_d, t_r: within 3 %
        rel = np.abs(fd - jac[:, j]).max() / np.abs(fd).max()
        assert rel < 0.03, (j, rel)


def test_constraints_vanish_at_the_truth_without_noise() -> None:
    rig, buf = _setup(pixel_noise_px=0.0, gyro_noise_density=0.0, bias_walk=0.0, **WALK)
    cam = rig.spec.camera
    for constraint in (Constraint.TRIPLETS, Constraint.COMMON):
        cal = OnlineCalibrator(cam, CalibrationConfig(constraint=constraint))
        tr = rig.tracks(20)
        x = cal._x_si()
        nm = normals(x, cal._rotation, tr.t0, tr.t1, tr.p0, tr.p1, buf, cam, constraint, 0.5)
        assert nm is not None
        keep = np.ones(nm.n.shape[0], bool)
        trip = np.arange(nm.n.shape[0] // 3 * 3).reshape(-1, 3)
        h_trip, _ = triplet_rows(nm, trip)
        common = common_rows(nm, keep) if constraint == Constraint.COMMON else None
        # whitened residuals (units of the track noise sigma = 0.5 px): only the gyro
        # integration error (~1e-5 rad -> ~0.01 px) remains
        assert np.abs(h_trip).max() < 0.2
        if common is not None:
            assert np.abs(common.r).max() < 0.2
    rig, buf = _setup(pixel_noise_px=0.0, gyro_noise_density=0.0, velocity_m_s=(0.0, 0.0, 0.0))
    cal = OnlineCalibrator(rig.spec.camera, CalibrationConfig(constraint=Constraint.ROTATION))
    tr = rig.tracks(20)
    x = cal._x_si()
    nm = normals(
        x, cal._rotation, tr.t0, tr.t1, tr.p0, tr.p1, buf, rig.spec.camera, Constraint.ROTATION, 0.5
    )
    assert nm is not None
    assert np.abs(rotation_rows(nm)[0]).max() < 0.2


@pytest.mark.parametrize(
    ("constraint", "rig_kind"),
    [(Constraint.AUTO, "hover"), (Constraint.COMMON, "walk")],
)
def test_converges_from_a_rough_start(constraint: Constraint, rig_kind: str) -> None:
    """20 s of video at 30 fps, calibrating on every frame pair (599 updates), from
    t_d = 0, t_r = 0, f from a nominal 70 deg field of view, centred principal point, zero
    bias and identity cam_from_gyro (truth: f 960 px = 67 deg, t_r 24 ms, t_d 12 ms,
    |b_g| 15 mrad/s, q_c 2.7 deg)."""
    rig, buf = _setup(**(HOVER if rig_kind == "hover" else WALK))
    truth = rig.spec.camera
    start = CameraModel.nominal(truth.width, truth.height, hfov_deg=70.0)
    cal = OnlineCalibrator(start, CalibrationConfig(constraint=constraint))
    pairs = range(rig.n_frames - 1)
    ok = sum(cal.update(rig.tracks(i), buf).ok for i in pairs)
    assert ok >= 0.95 * len(pairs)
    est = cal.estimate()
    cam, std = est.camera, est.std
    err_td = abs(cam.gyro_delay_s - truth.gyro_delay_s)
    err_tr = abs(cam.readout_s - truth.readout_s)
    err_f = abs(cam.f / truth.f - 1.0)
    err_q = math.degrees((cam.r_cg * truth.r_cg.inv()).magnitude())
    sd_q = max(std.rot_deg)
    print(
        f"{constraint.value}/{rig_kind}: td {err_td * 1e3:.3f} ms, tr {err_tr * 1e3:.3f} ms, "
        f"f {err_f * 100:.3f} %, q {err_q:.3f} deg; std td {std.delay_s * 1e3:.3f} ms, tr "
        f"{std.readout_s * 1e3:.3f} ms, f {std.f_px / truth.f * 100:.3f} %, q {sd_q:.3f} deg"
    )
    # Tolerances: the targets (t_d 0.5 ms, t_r 1 ms, f 0.5 %, q_c 0.3 deg) are what
    # must hold. They are also consistent with the filter: each error must lie within 4 of
    # its own reported sigmas (for q_c the per-axis sigmas bound the angle by sqrt(3) x).
    assert err_td < min(0.5e-3, 4 * std.delay_s + 1e-5)
    assert err_tr < min(1e-3, 4 * std.readout_s + 1e-5)
    assert err_f < min(0.005, 4 * std.f_px / truth.f)
    assert err_q < min(0.3, 4 * math.sqrt(3) * sd_q)


def test_auto_selects_the_form_by_parallax() -> None:
    for spec, expected in ((HOVER, Constraint.ROTATION), (WALK, Constraint.COMMON)):
        rig, buf = _setup(duration_s=2.0, **spec)
        cal = OnlineCalibrator(rig.spec.camera, CalibrationConfig(constraint=Constraint.AUTO))
        forms = [cal.update(rig.tracks(i), buf).form for i in range(20)]
        assert forms.count(expected) >= 19, (spec, forms)


@pytest.mark.parametrize("gyro_noise", [0.0, None])
def test_freeze_and_bad_input_never_raise(gyro_noise: float | None) -> None:
    rig, buf = _setup(duration_s=2.0)
    cfg = CalibrationConfig(gyro_noise=gyro_noise)
    cal = OnlineCalibrator(CameraModel.nominal(1280, 720), cfg)
    before = cal.estimate()
    bad = [
        TrackPair(1.0, 1.03, np.full((10, 2), np.nan), np.zeros((10, 2))),
        TrackPair(1.0, 1.03, np.zeros((10, 2)), np.zeros((9, 2))),
        TrackPair(1.0, 1.03, np.zeros((2, 2)), np.zeros((2, 2))),
        TrackPair(900.0, 900.03, rig.tracks(0).p0, rig.tracks(0).p1),  # no IMU there
        TrackPair(1.0, 1.03, np.full((30, 2), 1e12), np.full((30, 2), -1e12)),
        TrackPair(1.0, 1.03, np.zeros((30, 2)), np.zeros((30, 2))),  # all at one pixel
    ]
    for tr in bad:
        cal.update(tr, buf)  # must not raise; whatever it did, the model stays valid
    after = cal.estimate().camera
    assert CameraModel.model_validate_json(after.model_dump_json()) == after
    for tr in bad[:4]:
        assert not OnlineCalibrator(CameraModel.nominal(1280, 720), cfg).update(tr, buf).ok
    assert before.updates == 0
    cal.freeze()
    res = cal.update(rig.tracks(0), buf)
    assert not res.ok and res.reason == "frozen"
    assert cal.estimate().frozen
    cal.unfreeze()
    assert cal.update(rig.tracks(0), buf).ok


NOISY_GYRO = 4e-3  # rad/s/sqrt(Hz): the rolling-shutter preset's vibrating-mount gyro


def _rotation_rows_at(
    rig: SyntheticRig, buf: ImuBuffer, i: int, correction: np.ndarray | None = None
) -> Normals:
    """The no-parallax rows of pair (i, i + 1) at the true camera."""
    cam = rig.spec.camera
    cal = OnlineCalibrator(cam)
    tr = rig.tracks(i)
    nm = normals(
        cal._x_si(), cal._rotation, tr.t0, tr.t1, tr.p0, tr.p1, buf, cam,
        Constraint.ROTATION, 0.5, correction=correction,
    )  # fmt: skip
    assert nm is not None and nm.reproj is not None and nm.reproj_dg is not None
    assert nm.spans is not None
    return nm


def test_the_gyro_error_derivative_matches_finite_differences() -> None:
    """``reproj_dg``: the no-parallax rows' derivative by a per-track rotation error of the
    integrated gyro (camera at t'_k), against central differences of ``correction``."""
    rig, buf = _setup(**HOVER)

    def rows(corr: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        nm = _rotation_rows_at(rig, buf, 10, corr)
        assert nm.reproj is not None and nm.reproj_dg is not None
        return nm.reproj, nm.reproj_dg

    n = rig.tracks(10).p0.shape[0]
    base = np.random.default_rng(3).normal(size=(n, 3)) * 1e-3
    _, jac = rows(base)
    for axis in range(3):
        step = np.zeros((n, 3))
        step[:, axis] = 1e-6
        fd = (rows(base + step)[0] - rows(base - step)[0]) / 2e-6
        rel = np.abs(fd - jac[:, :, axis]).max() / np.abs(fd).max()
        # d - [d]x delta is first order in the error (1 mrad here): within 1 %
        assert rel < 0.01, (axis, rel)


def test_the_gyro_errors_covariance_is_applied_exactly() -> None:
    """``GyroErrors.solve`` (Woodbury) against the dense ``(I + A Lam^-1 A^T)^-1``."""
    rig, buf = _setup(gyro_noise_density=NOISY_GYRO, **HOVER)
    nm = _rotation_rows_at(rig, buf, 20)
    assert nm.spans is not None and nm.reproj_dg is not None
    keep = np.ones(nm.spans.shape[0], dtype=bool)
    q2 = NOISY_GYRO**2
    errors = gyro_errors(nm, keep, q2, None, buf)
    assert errors is not None
    step = float(np.median(np.diff(buf.times)))
    dense = np.eye(errors.a.shape[0]) + errors.a @ errors.a.T * (q2 / step)
    x = np.random.default_rng(1).normal(size=(errors.a.shape[0], 4))
    np.testing.assert_allclose(errors.solve(x), np.linalg.solve(dense, x), rtol=1e-8, atol=1e-10)
    # the noise each track's span integrates: the dense model's per-track blocks
    spans = np.abs(nm.spans[:, 1] - nm.spans[:, 0])
    k = spans.shape[0]
    blocks = (dense - np.eye(2 * k)).reshape(k, 2, k, 2)[np.arange(k), :, np.arange(k), :]
    trace_jj = np.einsum("kij,kij->k", nm.reproj_dg, nm.reproj_dg)
    np.testing.assert_allclose(np.einsum("kii->k", blocks), q2 * spans * trace_jj, rtol=0.05)


def _rough_run(
    seed: int, noise: float, gyro_noise: float | None
) -> tuple[CameraModel, CameraModel]:
    """8 s of a hovering rig with a strong vibration (0.25 deg at 9 Hz), calibrated on every
    pair from the rough start: (estimate, truth)."""
    rig, buf = _setup(duration_s=8.0, gyro_noise_density=noise, seed=seed, **HOVER)
    truth = rig.spec.camera
    start = CameraModel.nominal(truth.width, truth.height, hfov_deg=70.0)
    cal = OnlineCalibrator(start, CalibrationConfig(gyro_noise=gyro_noise))
    for i in range(rig.n_frames - 1):
        cal.update(rig.tracks(i), buf)
    assert cal._x_si()[3] >= 0.0  # the state's readout, not only the model's
    return cal.estimate().camera, truth


def test_a_rough_start_never_settles_on_a_mirrored_readout() -> None:
    """Seed 2 from the rough start (t_r = 0) stepped into the bottom-up readout (t_r -16 ms
    in the state, 0 in the model; f 12.8 % and q_c 10.6 deg off) before the state was held
    to t_r >= 0; now it converges."""
    cam, truth = _rough_run(2, 2.4e-4, 0.0)
    assert abs(cam.readout_s - truth.readout_s) < 0.5e-3
    assert abs(cam.gyro_delay_s - truth.gyro_delay_s) < 0.5e-3
    assert abs(cam.f / truth.f - 1.0) < 0.005


def test_a_noisy_gyro_as_errors_in_the_variables_keeps_f() -> None:
    """With a noisy gyro the rows' rotation is a noisy regressor: taken as exact, f comes
    out low (seed 4: -8.0 %, q_c 1.4 deg); with the gyro's noise measured from its samples
    and modelled (``gyro_noise=None``), -1.0 % and 0.9 deg."""
    exact, truth = _rough_run(4, NOISY_GYRO, 0.0)
    measured, _ = _rough_run(4, NOISY_GYRO, None)
    err_q = math.degrees((measured.r_cg * truth.r_cg.inv()).magnitude())
    f_exact, f_measured = exact.f / truth.f - 1.0, measured.f / truth.f - 1.0
    print(f"f exact {f_exact:+.3%}, measured {f_measured:+.3%}; q_c {err_q:.2f} deg")
    assert f_exact < -0.04
    assert abs(f_measured) < 0.02
    assert err_q < 1.5
    assert abs(measured.gyro_delay_s - truth.gyro_delay_s) < 0.5e-3
    assert abs(measured.readout_s - truth.readout_s) < 1e-3
