"""Online camera-gyro calibration and synchronization: an EKF on the rolling-shutter
coplanarity constraint (Jia & Evans, GlobalSIP 2013 / TIP; thesis chapter 2). Conventions:
docs/CONVENTIONS.md ("Gyro, rolling shutter and 3D rotation").

State (11): ``f, cx, cy`` (px), ``t_r``, ``t_d`` (s), ``b_g`` (rad/s, 3), and ``dtheta`` (rad,
3), the error of ``cam_from_gyro`` in the multiplicative form ``R_cg = Exp(dtheta) R_nom``;
after every update ``dtheta`` is folded into ``R_nom`` and reset to 0 (the covariance is
kept). Internally times are in ms and rates and angles in mrad(/s) so the covariance is well
scaled; the public API is SI.

Prediction copies the state; the gyro bias is a random walk (``P += Q dt``), the other
parameters get a tiny process noise so the filter can follow a slow change.

Measurement (implicit). For a track k from frame i (pixel ``u_k``, row ``y_k``) to frame j
(``u'_k``, ``y'_k``), the row times ``t_k = t_i + t_d + t_r y_k / h`` (and ``t'_k``) give the
camera's rotation to a common reference time ``t_ref``: ``C(t) = R_cg G(t) R_cg^T`` with
``G(t)`` the integrated gyro (imu.py). With ``m = K^-1 u`` (undistorted) the bearings in the
reference frame are ``a_k = C(t_k) m_k`` and ``b_k = C(t'_k) m'_k``. If the translation has
one direction ``T`` between the two exposures of every track (constant velocity over a frame
interval), ``T . (a_k x b_k) = 0`` for every k: the normals ``n_k = a_k x b_k`` are
coplanar. Neither the translation's size nor any depth appears. Three forms
(``Constraint``):

- ``TRIPLETS``, the thesis's: ``h = det[n_1 | n_2 | n_3] = 0`` per disjoint triplet, H from
  the cofactors, noise ``J sigma^2 J^T`` (J = dh/dpixels). It is algebraic: the same noisy
  bearings enter h and H, and on our synthetic rigs this correlation drags f (and with it
  b_g, q_c) away from the truth even when started there (bench section 1).
- ``COMMON``: the same coplanarity as a geometric error. The plane through the
  camera centre containing T and ``a_k`` is, in the camera at ``t'_k``,
  ``nu_k = C(t'_k)^T (T x a_k)``; its image is the epipolar line of the track and the
  residual is the signed distance of ``u'_k`` from it, in (undistorted) px:

      r_k = (nu_x (u'_x - cx) + nu_y (u'_y - cy) + f nu_z) / |nu_xy|,
      var r_k = sigma^2 (1 + |d r_k / d u_k|^2).

  It is affine in ``u'_k`` with a unit normal, so the second point's noise does not
  correlate with the Jacobian. T (the weighted smallest eigenvector of the ``n_k``) is a
  nuisance: the whitened residuals of the pair's K tracks are projected onto the
  orthogonal complement of ``d r / d T`` (T's two tangent directions), leaving K - 2
  unit-noise rows that no translation direction can explain (the first-order elimination
  of MSCKF). Under pure rotation (hovering) the plane is fitted to noise, but the
  projected rows still carry the rotation (tests, bench).
- ``ROTATION``: no parallax at all, ``project(C(t'_k)^-1 a_k) = u'_k`` (2 px rows per
  track): the limit of the coplanarity when the translation vanishes against the depth
  (then T, fitted to noise, makes ``COMMON`` overconfident: on the static EuRoC clip it
  reports f to 0.1 px while a 3 % error stays put); biased by parallax otherwise (a
  steady translation is absorbed into b_g, ~v / depth).
- ``AUTO`` (default): per pair, ``ROTATION`` when its no-parallax rows are consistent with
  the noise and the prior (median normalised innovation below ``parallax_ratio`` times
  that of chi-square(2)), else ``COMMON``.

The EKF linearises the rows at the current state (analytic Jacobians, checked against
finite differences in the tests), gates each row (or track) by its normalised innovation
against the prior, and updates with measurement 0 and prediction h (filterpy's
ExtendedKalmanFilter; ``iterations`` > 1 relinearises: iterated EKF). The first
``warmup_updates`` updates inflate the noise (from ``warmup_inflation`` down to 1) to damp
the large, strongly nonlinear first steps from a rough start.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial.transform import Rotation

from service.gyro.camera import CameraModel
from service.gyro.imu import ImuBuffer

F64 = NDArray[np.float64]

# state layout and internal units (internal = SI / scale)
I_F, I_CX, I_CY, I_TR, I_TD = 0, 1, 2, 3, 4
I_B = slice(5, 8)
I_TH = slice(8, 11)
DIM = 11
_SCALE = np.array([1.0, 1.0, 1.0, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3])


@dataclass(frozen=True, slots=True)
class TrackPair:
    """Point tracks between two frames (KLT survivors).

    t0, t1: timestamps of the two frames, s, camera clock (t1 > t0 usually, any order works).
    p0, p1: (N, 2) float64 distorted full-resolution px: track k is at p0[k] in frame t0 and
    at p1[k] in frame t1. The row coordinate ``p[:, 1]`` sets each point's exposure time.
    """

    t0: float
    t1: float
    p0: F64
    p1: F64


class Constraint(StrEnum):
    """How the coplanarity of the normals ``n_k`` is used as a measurement."""

    COMMON = "common"  # epipolar distances in px, the translation direction T eliminated
    TRIPLETS = "triplets"  # the thesis: det[n_i | n_j | n_k] = 0 per disjoint triplet
    ROTATION = "rotation"  # no parallax (distant scene, hovering): reprojection, 2 px rows
    AUTO = "auto"  # per pair: ROTATION when its rows show no parallax, else COMMON


class CalibrationConfig(BaseModel):
    """Noise model, start uncertainty and robustness of the calibration EKF."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    sigma_px: float = Field(0.5, gt=0.0, le=20.0, description="track noise per coordinate, px")
    init_f_rel: float = Field(
        0.1, gt=0.0, le=1.0, description="start std of f, share of the start focal"
    )
    init_c_px: float = Field(20.0, gt=0.0, le=1e3, description="start std of cx, cy, px")
    init_readout_s: float = Field(0.015, gt=0.0, le=0.2, description="start std of t_r, s")
    init_delay_s: float = Field(0.02, gt=0.0, le=1.0, description="start std of t_d, s")
    init_bias: float = Field(0.02, gt=0.0, le=1.0, description="start std of b_g, rad/s")
    init_rot_deg: float = Field(
        3.0, gt=0.0, le=90.0, description="start std of cam_from_gyro per axis, deg"
    )
    bias_walk: float = Field(
        2e-4, ge=0.0, le=1.0, description="gyro bias random walk, rad/s/sqrt(s)"
    )
    drift_rel: float = Field(
        1e-6,
        ge=0.0,
        le=1.0,
        description="process noise of the other parameters: std per sqrt(s), as a share of "
        "their start std",
    )
    estimate_principal_point: bool = Field(
        True, description="false = cx, cy held at the start value (std kept at ~0)"
    )
    constraint: Constraint = Field(
        Constraint.AUTO,
        description="auto (default): per pair, rotation when its tracks show no parallax, "
        "else common; common: rolling-shutter coplanarity, every track's distance to its "
        "epipolar line with the pair's translation direction eliminated; rotation: no "
        "parallax (reprojection; hovering over a distant scene); triplets: the thesis's "
        "per-triplet determinant (algebraic, biased: kept for comparison)",
    )
    max_tracks: int = Field(
        100, ge=3, le=10000, description="tracks used per update (random subset; cost ~ N^2)"
    )
    max_triplets: int = Field(40, ge=1, le=1000, description="triplets per update (triplets)")
    gate_chi2: float = Field(
        16.0, gt=0.0, le=1e6, description="per-row normalised innovation gate (chi-square, 1 dof)"
    )
    iterations: int = Field(
        2, ge=1, le=10, description="iterated EKF: relinearisations per update (1 = plain EKF)"
    )
    parallax_ratio: float = Field(
        2.0,
        gt=0.0,
        le=1e3,
        description="auto: a pair whose no-parallax rows have a median normalised innovation "
        "below this times chi-square(2)'s median is fused as rotation, else as common",
    )
    warmup_inflation: float = Field(
        10.0,
        ge=1.0,
        le=1e4,
        description="noise std multiplier of the first update, decaying linearly to 1 over "
        "warmup_updates: damps the first, strongly nonlinear steps from a rough start",
    )
    warmup_updates: int = Field(60, ge=0, le=100000, description="length of the warm-up")
    seed: int = Field(0, description="triplet sampling seed")


@dataclass(frozen=True, slots=True)
class CalibrationStd:
    """One standard deviation of every estimate (SI; rotation in degrees per axis)."""

    f_px: float
    cx_px: float
    cy_px: float
    readout_s: float
    delay_s: float
    bias: tuple[float, float, float]
    rot_deg: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class CalibrationEstimate:
    """The current estimate: a camera model (all parameters) and its uncertainties."""

    camera: CameraModel
    std: CalibrationStd
    updates: int
    frozen: bool


@dataclass(frozen=True, slots=True)
class UpdateResult:
    """What one :meth:`OnlineCalibrator.update` did. ``ok=False`` leaves the state as predicted
    (reason: ``frozen``, ``few_tracks``, ``no_imu``, ``gated``, ``degenerate``)."""

    ok: bool
    reason: str = ""
    rows: int = 0  # measurement rows (triplets, tracks x 2, or tracks - 2)
    rejected: int = 0
    nis: float = 0.0  # mean normalised innovation squared of the accepted rows
    form: Constraint | None = None  # the measurement form used (AUTO decides per pair)


class OnlineCalibrator:
    """The calibration EKF. Feed it track pairs and the IMU buffer; read ``estimate()``."""

    def __init__(self, start: CameraModel, cfg: CalibrationConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else CalibrationConfig()
        c = self.cfg
        self._template = start
        self._r_nom = start.r_cg
        f0 = start.f
        cx, cy = start.principal_point
        x = np.array([f0, cx, cy, start.readout_s, start.gyro_delay_s, *start.bias, 0.0, 0.0, 0.0])
        std = np.array(
            [
                c.init_f_rel * f0,
                c.init_c_px,
                c.init_c_px,
                c.init_readout_s,
                c.init_delay_s,
                c.init_bias,
                c.init_bias,
                c.init_bias,
                *([math.radians(c.init_rot_deg)] * 3),
            ]
        )
        if not c.estimate_principal_point:
            std[I_CX] = std[I_CY] = 1e-6
        self._std0 = std
        ekf = ExtendedKalmanFilter(dim_x=DIM, dim_z=1)
        ekf.x = (x / _SCALE).reshape(-1, 1)
        ekf.P = np.diag((std / _SCALE) ** 2)
        ekf.F = np.eye(DIM)
        self._ekf = ekf
        self._frozen = False
        self._updates = 0
        self._last_t: float | None = None
        self._rng = np.random.default_rng(c.seed)

    # -- control ---------------------------------------------------------------------

    def freeze(self) -> None:
        """Stop updating (the estimate is kept); ``update`` returns ``ok=False, 'frozen'``."""
        self._frozen = True

    def unfreeze(self) -> None:
        self._frozen = False

    @property
    def frozen(self) -> bool:
        return self._frozen

    # -- state -----------------------------------------------------------------------

    def _x_si(self) -> F64:
        return np.asarray(self._ekf.x.reshape(-1) * _SCALE, dtype=np.float64)

    def _rotation(self, x_si: F64) -> Rotation:
        return Rotation.from_rotvec(x_si[I_TH]) * self._r_nom

    @property
    def camera(self) -> CameraModel:
        """The current estimate as a camera model."""
        x = self._x_si()
        return self._template.with_calibration(
            f=x[I_F],
            cx=x[I_CX],
            cy=x[I_CY],
            readout_s=x[I_TR],
            gyro_delay_s=x[I_TD],
            gyro_bias=x[I_B],
            cam_from_gyro=self._rotation(x),
        )

    def estimate(self) -> CalibrationEstimate:
        sd = np.sqrt(np.clip(np.diag(self._ekf.P), 0.0, None)) * _SCALE
        std = CalibrationStd(
            f_px=float(sd[I_F]),
            cx_px=float(sd[I_CX]),
            cy_px=float(sd[I_CY]),
            readout_s=float(sd[I_TR]),
            delay_s=float(sd[I_TD]),
            bias=(float(sd[5]), float(sd[6]), float(sd[7])),
            rot_deg=tuple(float(math.degrees(v)) for v in sd[I_TH]),  # type: ignore[arg-type]
        )
        return CalibrationEstimate(self.camera, std, self._updates, self._frozen)

    @property
    def covariance(self) -> F64:
        """(11, 11) covariance in SI units (layout in the module docstring)."""
        return np.asarray(self._ekf.P * np.outer(_SCALE, _SCALE), dtype=np.float64)

    # -- filter ----------------------------------------------------------------------

    def predict(self, t: float) -> None:
        """Advance the covariance to camera time ``t`` (random walks); the state is copied."""
        if self._last_t is None:
            self._last_t = t
            return
        dt = max(0.0, min(t - self._last_t, 60.0))
        self._last_t = max(self._last_t, t)
        q = (self.cfg.drift_rel * self._std0) ** 2 * dt
        q[I_B] = self.cfg.bias_walk**2 * dt
        if not self.cfg.estimate_principal_point:
            q[I_CX] = q[I_CY] = 0.0
        self._ekf.Q = np.diag(q / _SCALE**2)
        self._ekf.predict()

    def update(self, tracks: TrackPair, imu: ImuBuffer) -> UpdateResult:
        """Predict to the later frame's time and fuse the coplanarity constraint of one
        track pair. Never raises; ``ok=False`` leaves the state as predicted."""
        if self._frozen:
            return UpdateResult(False, "frozen")
        try:
            p0 = np.asarray(tracks.p0, dtype=np.float64).reshape(-1, 2)
            p1 = np.asarray(tracks.p1, dtype=np.float64).reshape(-1, 2)
        except (TypeError, ValueError):
            return UpdateResult(False, "few_tracks")
        if p0.shape != p1.shape:
            return UpdateResult(False, "few_tracks")
        good = np.isfinite(p0).all(axis=1) & np.isfinite(p1).all(axis=1)
        p0, p1 = p0[good], p1[good]
        if p0.shape[0] < self._min_tracks():
            return UpdateResult(False, "few_tracks")
        if p0.shape[0] > self.cfg.max_tracks:
            pick = np.sort(self._rng.choice(p0.shape[0], self.cfg.max_tracks, replace=False))
            p0, p1 = p0[pick], p1[pick]
        self.predict(max(tracks.t0, tracks.t1))
        groups = self._groups(p0.shape[0])
        x_prior = self._ekf.x.copy()
        p_prior = self._ekf.P.copy()
        keep: NDArray[np.bool_] | None = None
        form = self.cfg.constraint
        nis = 0.0
        n_meas = 0
        for it in range(self.cfg.iterations):
            normals = _normals(
                self._x_si(),
                self._rotation,
                tracks.t0,
                tracks.t1,
                p0,
                p1,
                imu,
                self._template,
                self.cfg,
            )
            if normals is None:
                self._ekf.x, self._ekf.P = x_prior, p_prior
                return UpdateResult(False, "no_imu" if it == 0 else "degenerate")
            if keep is None:
                form = self._select(normals, p_prior)
                keep = self._gate(normals, groups, p_prior, form)
                if keep is None:
                    return UpdateResult(False, "gated", len(groups), len(groups), form=form)
            meas = self._measure(normals, groups, keep, form)
            if meas is None:
                self._ekf.x, self._ekf.P = x_prior, p_prior
                return UpdateResult(False, "degenerate")
            h, H = meas
            infl = self._inflation()
            h, H = h / infl, H / infl
            if it > 0:  # iterated EKF: linearised residual at x_i, update taken from the prior
                h = h + H @ (x_prior - self._ekf.x).reshape(-1)
            if it == 0:
                s = np.einsum("ij,jk,ik->i", H, p_prior, H) + 1.0
                nis = float(np.mean(h * h / s))
                n_meas = int(h.shape[0])
            if h.shape[0] > DIM:
                # lossless compression (R = I): [H | h] = Q [R_H | Q^T h] keeps H^T H and
                # H^T h, hence the update, with at most DIM rows instead of K
                q, H = np.linalg.qr(H)
                h = q.T @ h
            self._ekf.x, self._ekf.P = x_prior.copy(), p_prior.copy()
            try:  # z = 0 (the constraint), prediction h, whitened noise R = I
                self._ekf.update(
                    np.zeros((h.shape[0], 1)),
                    HJacobian=lambda _x, H=H: H,
                    Hx=lambda _x, h=h: h.reshape(-1, 1),
                    R=np.eye(h.shape[0]),
                )
            except (np.linalg.LinAlgError, ValueError):
                self._ekf.x, self._ekf.P = x_prior, p_prior
                return UpdateResult(False, "degenerate", form=form)
            if not (np.isfinite(self._ekf.x).all() and np.isfinite(self._ekf.P).all()):
                self._ekf.x, self._ekf.P = x_prior, p_prior
                return UpdateResult(False, "degenerate", form=form)
        # fold the rotation error into the nominal rotation
        x = self._x_si()
        self._r_nom = self._rotation(x)
        self._ekf.x[I_TH] = 0.0
        self._updates += 1
        assert keep is not None
        return UpdateResult(True, "", n_meas, int((~keep).sum()), nis, form)

    def _inflation(self) -> float:
        c = self.cfg
        if c.warmup_updates == 0:
            return 1.0
        share = max(0.0, 1.0 - self._updates / c.warmup_updates)
        return 1.0 + (c.warmup_inflation - 1.0) * share

    def _min_tracks(self) -> int:
        return {
            Constraint.TRIPLETS: 3,
            Constraint.COMMON: 6,
            Constraint.ROTATION: 3,
            Constraint.AUTO: 6,
        }[self.cfg.constraint]

    def _select(self, nm: _Normals, p_prior: F64) -> Constraint:
        """The form for this pair: AUTO picks ROTATION when the no-parallax rows are
        consistent with the track noise and the prior (median normalised innovation below
        ``parallax_ratio`` times chi-square(2)'s median), else COMMON."""
        if self.cfg.constraint != Constraint.AUTO:
            return self.cfg.constraint
        r, hr = _rotation_rows(nm)
        s2 = np.einsum("nij,jk,nlk->nil", hr, p_prior, hr) + np.eye(2)
        with np.errstate(invalid="ignore"):
            d2 = np.einsum("ni,ni->n", r, np.linalg.solve(s2, r[:, :, None])[:, :, 0])
        d2 = d2[np.isfinite(d2)]
        median_chi2_2 = 2.0 * math.log(2.0)
        if d2.size and float(np.median(d2)) < self.cfg.parallax_ratio * median_chi2_2:
            return Constraint.ROTATION
        return Constraint.COMMON

    def _groups(self, n: int) -> NDArray[np.int64]:
        """Triplets (M, 3) of disjoint random tracks, or all tracks (1, N) for COMMON."""
        if self.cfg.constraint == Constraint.TRIPLETS:
            m = min(self.cfg.max_triplets, n // 3)
            return np.asarray(self._rng.permutation(n)[: 3 * m].reshape(m, 3), dtype=np.int64)
        return np.arange(n, dtype=np.int64).reshape(1, n)

    def _gate(
        self, nm: _Normals, groups: NDArray[np.int64], p_prior: F64, form: Constraint
    ) -> NDArray[np.bool_] | None:
        """Per-group (TRIPLETS) or per-track chi-square gate at the prior."""
        gate = self.cfg.gate_chi2
        if form == Constraint.TRIPLETS:
            h, H = _triplet_rows(nm, groups)
            s = np.einsum("ij,jk,ik->i", H, p_prior, H) + 1.0
            with np.errstate(invalid="ignore"):
                keep = np.isfinite(h) & (h * h / s < gate)
        elif form == Constraint.ROTATION:
            r, hr = _rotation_rows(nm)  # (N, 2), (N, 2, DIM)
            s2 = np.einsum("nij,jk,nlk->nil", hr, p_prior, hr) + np.eye(2)
            with np.errstate(invalid="ignore"):
                d2 = np.einsum("ni,ni->n", r, np.linalg.solve(s2, r[:, :, None])[:, :, 0])
                keep = np.isfinite(d2) & (d2 < 2.0 * gate)
        else:
            keep = np.ones(nm.n.shape[0], dtype=bool)
            for _ in range(2):  # refit the plane without the worst tracks once
                rows = _common_rows(nm, keep)
                if rows is None:
                    return None
                r, hr = rows.r, rows.H
                s = np.einsum("ij,jk,ik->i", hr, p_prior, hr) + 1.0
                with np.errstate(invalid="ignore"):
                    keep = np.isfinite(r) & (r * r / s < gate)
                if keep.sum() < self._min_tracks():
                    return None
        return keep if keep.any() else None

    def _measure(
        self,
        nm: _Normals,
        groups: NDArray[np.int64],
        keep: NDArray[np.bool_],
        form: Constraint,
    ) -> tuple[F64, F64] | None:
        """Whitened implicit measurement (h, H) with unit noise, internal units."""
        if form == Constraint.TRIPLETS:
            h, H = _triplet_rows(nm, groups)
            return h[keep], H[keep]
        if form == Constraint.ROTATION:
            r, hr = _rotation_rows(nm)
            return r[keep].reshape(-1), hr[keep].reshape(-1, DIM)
        return _common_projected(nm, keep)


@dataclass(frozen=True, slots=True)
class _Normals:
    """Coplanarity normals of N tracks and their derivatives, at one state.

    n: (N, 3) ``a_k x b_k``; dn_dx: (N, 3, DIM) w.r.t. the state, internal units;
    dn_dz: (N, 3, 4) w.r.t. the track's pixels (u0, v0, u1, v1); sigma: px.
    """

    n: F64
    dn_dx: F64
    dn_dz: F64
    sigma: float
    a0: F64  # (N, 3) bearings of the first frame's points, reference camera frame
    reproj: F64 | None = None  # (N, 2) whitened reprojection residual (ROTATION only)
    reproj_dx: F64 | None = None  # (N, 2, DIM) its Jacobian, internal units
    epi: _Epipolar | None = None  # what the epipolar distance needs (COMMON only)


@dataclass(frozen=True, slots=True)
class _Epipolar:
    """Pieces of the point-to-epipolar-line distance in the second frame (COMMON).

    c1: (N, 3, 3) camera at t'_k -> reference; da0: (N, 3, DIM) d a0 / d x (SI);
    da0_duv: (N, 3, 2); dcv: v (N, 3) -> (N, 3, DIM) d (C1 v) / d x (rotation parameters);
    u1: (N, 2) undistorted px of the second points; f, cx, cy: the intrinsics used.
    """

    c1: F64
    da0: F64
    da0_duv: F64
    dcv: Callable[[F64], F64]
    u1: F64
    f: float
    cx: float
    cy: float


def _normals(
    x: F64,
    rotation: Callable[[F64], Rotation],
    t0: float,
    t1: float,
    p0: F64,
    p1: F64,
    imu: ImuBuffer,
    cam: CameraModel,
    cfg: CalibrationConfig,
) -> _Normals | None:
    """The normals ``n_k = a_k x b_k`` at state x (SI) with analytic Jacobians."""
    h_img = float(cam.height)
    f, cx, cy, tr, td = x[I_F], x[I_CX], x[I_CY], x[I_TR], x[I_TD]
    bias = x[I_B]
    r_cg = rotation(x).as_matrix()
    n = p0.shape[0]
    pts = np.concatenate([p0, p1])
    rows = pts[:, 1]
    t_frame = np.concatenate([np.full(n, t0), np.full(n, t1)])
    times = t_frame + td + tr * rows / h_img
    t_ref = t0 + td + 0.5 * tr
    g = imu.orientations(times, bias, t_ref)
    w = imu.gyro_at(times)
    if g is None or w is None:
        return None
    gm = g.as_matrix()  # (2N, 3, 3) gyro at t -> gyro at t_ref
    c = np.einsum("ij,njk,lk->nil", r_cg, gm, r_cg)  # camera at t -> camera at t_ref
    w_cam = (w - bias) @ r_cg.T  # (2N, 3) camera-frame rate
    m, dm_dk, dm_duv = _bearings(pts, f, cx, cy, cam)
    a = np.einsum("nij,nj->ni", c, m)

    # d a / d x, (2N, 3, DIM), SI units
    da = np.zeros((2 * n, 3, DIM))
    da[:, :, I_F : I_CY + 1] = np.einsum("nij,njk->nik", c, dm_dk)
    wxm = np.einsum("nij,nj->ni", c, np.cross(w_cam, m))  # d a / d t = C (w x m)
    da[:, :, I_TD] = wxm
    da[:, :, I_TR] = wxm * (rows / h_img)[:, None]
    m_g = m @ r_cg  # R_cg^T m
    dt_ref = (times - t_ref)[:, None, None]
    rg = np.einsum("ij,njk->nik", r_cg, gm)
    da[:, :, I_B] = dt_ref * np.einsum("nij,njk->nik", rg, _skew(m_g))
    da[:, :, I_TH] = -_skew(a) + np.einsum("nij,njk->nik", c, _skew(m))
    if not cfg.estimate_principal_point:
        da[:, :, I_CX] = da[:, :, I_CY] = 0.0
    da_duv = np.einsum("nij,njk->nik", c, dm_duv)  # (2N, 3, 2)

    a0, a1 = a[:n], a[n:]
    nk = np.cross(a0, a1)  # (N, 3)
    # d n / d x = da0 x a1 - da1 x a0, column-wise
    dn = np.cross(da[:n], a1[:, :, None], axis=1) - np.cross(da[n:], a0[:, :, None], axis=1)
    dn_z0 = np.cross(da_duv[:n], a1[:, :, None], axis=1)  # (N, 3, 2)
    dn_z1 = -np.cross(da_duv[n:], a0[:, :, None], axis=1)
    dn_z = np.concatenate([dn_z0, dn_z1], axis=2)  # (N, 3, 4): u0, v0, u1, v1
    if not np.isfinite(nk).all() or not np.isfinite(dn).all():
        return None
    c1 = c[n:]

    def dcv_fn(v: F64) -> F64:
        """d (C1 v) / d x for fixed v (N, 3): the rotation parameters' columns (SI)."""
        out = np.zeros((n, 3, DIM))
        wxv = np.einsum("nij,nj->ni", c1, np.cross(w_cam[n:], v))
        out[:, :, I_TD] = wxv
        out[:, :, I_TR] = wxv * (rows[n:] / h_img)[:, None]
        out[:, :, I_B] = dt_ref[n:] * np.einsum("nij,njk->nik", rg[n:], _skew(v @ r_cg))
        out[:, :, I_TH] = -_skew(np.einsum("nij,nj->ni", c1, v)) + np.einsum(
            "nij,njk->nik", c1, _skew(v)
        )
        return out

    epi = None
    if cfg.constraint in (Constraint.COMMON, Constraint.AUTO):
        u1 = m[n:, :2] * f + np.array([cx, cy])
        epi = _Epipolar(c1, da[:n], da_duv[:n], dcv_fn, u1, f, cx, cy)
    if cfg.constraint not in (Constraint.ROTATION, Constraint.AUTO):
        return _Normals(nk, dn * _SCALE, dn_z, cfg.sigma_px, a0, epi=epi)

    # no parallax: the first frame's point, rotated into the second frame's camera at the
    # row time of its track, reprojects onto the tracked pixel: r = project(C1^T a0) - u1
    d = np.einsum("nji,nj->ni", c1, a0)  # C1^T a0, camera at t'_k
    dd = np.einsum("nji,njk->nik", c1, da[:n] - dcv_fn(d))  # d d / d x (SI)
    proj, dp_dd, dp_dk = _projection(d, f, cx, cy, cam)
    dp = np.einsum("nij,njk->nik", dp_dd, dd)
    dp[:, :, I_F : I_CY + 1] += dp_dk
    if not cfg.estimate_principal_point:
        dp[:, :, I_CX] = dp[:, :, I_CY] = 0.0
    j0 = np.einsum("nij,nkj,nkl->nil", dp_dd, c1, da_duv[:n])  # d p / d u0, (N, 2, 2)
    cov = cfg.sigma_px**2 * (np.eye(2) + np.einsum("nik,njk->nij", j0, j0))
    chol = np.linalg.cholesky(cov)
    res = np.asarray(np.linalg.solve(chol, (proj - p1)[:, :, None])[:, :, 0], np.float64)
    jac = np.asarray(np.linalg.solve(chol, dp * _SCALE), np.float64)
    if not (np.isfinite(res).all() and np.isfinite(jac).all()):
        return None
    return _Normals(nk, dn * _SCALE, dn_z, cfg.sigma_px, a0, res, jac, epi)


def _projection(
    d: F64, f: float, cx: float, cy: float, template: CameraModel
) -> tuple[F64, F64, F64]:
    """Pixels (N, 2) of directions d (N, 3), d p / d d (N, 2, 3), d p / d (f, cx, cy)
    (N, 2, 3). Analytic without distortion, central differences through OpenCV with it."""
    n = d.shape[0]
    if not template.has_distortion:
        xy = d[:, :2] / d[:, 2:3]
        p = xy * f + np.array([cx, cy])
        dpd = np.zeros((n, 2, 3))
        dpd[:, 0, 0] = dpd[:, 1, 1] = f / d[:, 2]
        dpd[:, :, 2] = -f * xy / d[:, 2:3]
        dk = np.zeros((n, 2, 3))
        dk[:, :, 0] = xy
        dk[:, 0, 1] = dk[:, 1, 2] = 1.0
        return p, dpd, dk

    def proj(ff: float, ccx: float, ccy: float, v: F64) -> F64:
        return template.model_copy(update={"focal_px": ff, "cx": ccx, "cy": ccy}).project(v)

    p = proj(f, cx, cy, d)
    eps_d = 1e-6 * np.abs(d[:, 2:3])
    cols = []
    for k in range(3):
        e = np.zeros((1, 3))
        e[0, k] = 1.0
        cols.append((proj(f, cx, cy, d + eps_d * e) - proj(f, cx, cy, d - eps_d * e)) / (2 * eps_d))
    dpd = np.stack(cols, axis=2)
    eps = 1e-2
    dk = np.stack(
        [
            (proj(f + eps, cx, cy, d) - proj(f - eps, cx, cy, d)) / (2 * eps),
            (proj(f, cx + eps, cy, d) - proj(f, cx - eps, cy, d)) / (2 * eps),
            (proj(f, cx, cy + eps, d) - proj(f, cx, cy - eps, d)) / (2 * eps),
        ],
        axis=2,
    )
    return p, dpd, dk


def _triplet_rows(nm: _Normals, triplets: NDArray[np.int64]) -> tuple[F64, F64]:
    """The thesis's measurement: ``det[n_i | n_j | n_k]`` per triplet, whitened by its
    effective noise ``J sigma^2 J^T`` (J = d det / d pixels): (h (M,), H (M, DIM))."""
    i, j, k = triplets[:, 0], triplets[:, 1], triplets[:, 2]
    n, dn, dz = nm.n, nm.dn_dx, nm.dn_dz
    ni, nj, nk = n[i], n[j], n[k]
    cof_i, cof_j, cof_k = np.cross(nj, nk), np.cross(nk, ni), np.cross(ni, nj)
    h = np.einsum("mi,mi->m", ni, cof_i)
    H = (
        np.einsum("mi,mij->mj", cof_i, dn[i])
        + np.einsum("mi,mij->mj", cof_j, dn[j])
        + np.einsum("mi,mij->mj", cof_k, dn[k])
    )
    jz = np.concatenate(
        [
            np.einsum("mi,mij->mj", cof_i, dz[i]),
            np.einsum("mi,mij->mj", cof_j, dz[j]),
            np.einsum("mi,mij->mj", cof_k, dz[k]),
        ],
        axis=1,
    )
    sd = nm.sigma * np.linalg.norm(jz, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return h / sd, H / sd[:, None]


def _rotation_rows(nm: _Normals) -> tuple[F64, F64]:
    """No-parallax measurement: the first frame's bearing, rotated by the gyro into the
    camera at the second point's row time, reprojects onto the tracked pixel. Two rows per
    track in px, whitened by ``sigma^2 (I + J0 J0^T)`` (J0 = d p / d u0): (r (N, 2),
    H (N, 2, DIM)). Valid when the translation between the two exposures is negligible
    against the depth (parallax below the track noise)."""
    assert nm.reproj is not None and nm.reproj_dx is not None
    return nm.reproj, nm.reproj_dx


def _plane_normal(n: F64, wts: F64) -> F64:
    """Unit vector T minimising sum w_k (T . n_k)^2: the translation direction (3,)."""
    _, vecs = np.linalg.eigh((n * wts[:, None]).T @ n)
    return np.asarray(vecs[:, 0], dtype=np.float64)


def _common_rows(nm: _Normals, keep: NDArray[np.bool_]) -> _EpiRows | None:
    """Whitened point-to-epipolar-line distances of every track (N,), their Jacobians
    (N, DIM) and T-derivatives (N, 3), with T the best plane normal of the kept normals.

    The plane through the camera centre containing T and ``a_k`` has the normal
    ``nu = C1^T (T x a_k)`` in the camera at t'_k; its image is the epipolar line, and the
    residual is the signed distance (undistorted px) of the tracked point ``u'_k`` from it:

        r_k = (nu_x (u'_x - cx) + nu_y (u'_y - cy) + f nu_z) / |nu_xy|

    Affine in ``u'_k`` with a unit normal, so the second point's noise does not correlate
    with the Jacobian; the first point's enters through the smooth ``a_k``. Noise variance
    ``sigma^2 (1 + |d r / d u_k|^2)``."""
    if keep.sum() < 3 or nm.epi is None:
        return None
    e = nm.epi
    t = _plane_normal(nm.n[keep], np.ones(int(keep.sum())))
    w = np.cross(t, nm.a0)  # T x a0
    nu = np.einsum("nji,nj->ni", e.c1, w)
    norm = np.linalg.norm(nu[:, :2], axis=1)
    if not np.all(norm > 0):
        return None
    du = e.u1 - np.array([e.cx, e.cy])
    r = (nu[:, 0] * du[:, 0] + nu[:, 1] * du[:, 1] + e.f * nu[:, 2]) / norm
    dr_dnu = np.stack(
        [
            du[:, 0] / norm - r * nu[:, 0] / norm**2,
            du[:, 1] / norm - r * nu[:, 1] / norm**2,
            e.f / norm,
        ],
        axis=1,
    )
    # d nu / d x = C1^T (T x d a0) + d (C1^T) w = C1^T (T x d a0) - C1^T dcv(nu)
    t_da0 = np.cross(t[None, :, None], e.da0, axis=1)
    dnu = np.einsum("nji,njk->nik", e.c1, t_da0 - e.dcv(nu))
    H = np.einsum("ni,nij->nj", dr_dnu, dnu)
    H[:, I_F] += nu[:, 2] / norm
    H[:, I_CX] -= nu[:, 0] / norm
    H[:, I_CY] -= nu[:, 1] / norm
    if np.all(e.da0[:, :, I_CX] == 0.0):  # principal point held
        H[:, I_CX] = H[:, I_CY] = 0.0
    dr_du0 = np.einsum(
        "ni,nji,njk->nk", dr_dnu, e.c1, np.cross(t[None, :, None], e.da0_duv, axis=1)
    )
    sd = nm.sigma * np.sqrt(1.0 + np.sum(dr_du0**2, axis=1))
    # d r / d T = dr_dnu C1^T (-[a0]x)
    dr_dt = -np.einsum("ni,nji,njk->nk", dr_dnu, e.c1, _skew(nm.a0))
    return _EpiRows(r / sd, H * _SCALE / sd[:, None], t, dr_dt / sd[:, None])


@dataclass(frozen=True, slots=True)
class _EpiRows:
    r: F64  # (N,) whitened residuals
    H: F64  # (N, DIM) whitened Jacobian, internal units
    t: F64  # (3,) the plane normal (translation direction)
    dt: F64  # (N, 3) whitened d r / d T


def _common_projected(nm: _Normals, keep: NDArray[np.bool_]) -> tuple[F64, F64] | None:
    """All kept tracks' epipolar distances with the translation direction T eliminated:
    projected onto the orthogonal complement of their derivative with respect to T's two
    degrees of freedom (first-order elimination of the nuisance, as in MSCKF). K tracks
    give K - 2 independent unit-noise rows."""
    rows = _common_rows(nm, keep)
    if rows is None:
        return None
    basis = np.linalg.svd(rows.t.reshape(1, 3))[2][1:].T  # (3, 2), orthonormal, _|_ T
    a = rows.dt[keep] @ basis  # (K, 2)
    q, _ = np.linalg.qr(a, mode="complete")
    q_perp = q[:, 2:]
    return q_perp.T @ rows.r[keep], q_perp.T @ rows.H[keep]


def _skew(v: F64) -> F64:
    """(N, 3) -> (N, 3, 3) cross-product matrices: skew(v) @ u = v x u."""
    z = np.zeros(v.shape[0])
    return np.stack(
        [
            np.stack([z, -v[:, 2], v[:, 1]], axis=1),
            np.stack([v[:, 2], z, -v[:, 0]], axis=1),
            np.stack([-v[:, 1], v[:, 0], z], axis=1),
        ],
        axis=1,
    )


def _bearings(
    pts: F64, f: float, cx: float, cy: float, template: CameraModel
) -> tuple[F64, F64, F64]:
    """Undistorted bearings m = K^-1 u (N, 3, z = 1), dm/d(f, cx, cy) (N, 3, 3), dm/d(u, v)
    (N, 3, 2). Analytic without distortion, central differences through OpenCV's
    undistortion with it."""
    n = pts.shape[0]
    if not template.has_distortion:
        xy = (pts - np.array([cx, cy])) / f
        m = np.concatenate([xy, np.ones((n, 1))], axis=1)
        dk = np.zeros((n, 3, 3))
        dk[:, 0, 0] = -xy[:, 0] / f
        dk[:, 1, 0] = -xy[:, 1] / f
        dk[:, 0, 1] = -1.0 / f
        dk[:, 1, 2] = -1.0 / f
        duv = np.zeros((n, 3, 2))
        duv[:, 0, 0] = duv[:, 1, 1] = 1.0 / f
        return m, dk, duv

    def norm(ff: float, ccx: float, ccy: float, p: F64) -> F64:
        cam = template.model_copy(update={"focal_px": ff, "cx": ccx, "cy": ccy})
        return cam.normalize(p)

    m = norm(f, cx, cy, pts)
    eps = 1e-2
    dk = np.stack(
        [
            (norm(f + eps, cx, cy, pts) - norm(f - eps, cx, cy, pts)) / (2 * eps),
            (norm(f, cx + eps, cy, pts) - norm(f, cx - eps, cy, pts)) / (2 * eps),
            (norm(f, cx, cy + eps, pts) - norm(f, cx, cy - eps, pts)) / (2 * eps),
        ],
        axis=2,
    )
    ex, ey = np.array([eps, 0.0]), np.array([0.0, eps])
    duv = np.stack(
        [
            (norm(f, cx, cy, pts + ex) - norm(f, cx, cy, pts - ex)) / (2 * eps),
            (norm(f, cx, cy, pts + ey) - norm(f, cx, cy, pts - ey)) / (2 * eps),
        ],
        axis=2,
    )
    return m, dk, duv
