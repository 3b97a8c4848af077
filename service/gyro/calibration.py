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
the large, strongly nonlinear first steps from a rough start. A readout runs from the top
row down: a state that steps below ``t_r = 0`` (the mirrored solution a rough start can
fall into first) is projected back onto the bound.

The gyro's noise (``gyro_noise``, ROTATION rows). Taken as exact (0, the default), the
gyro's rotation is a noisy regressor: the rows' f column is the gyro's rotation, and its
noise pulls f low (regression dilution; docs/CONVENTIONS.md, "A noisy gyro biases f
low"). As errors in the variables (``GyroErrors``): the samples' white noise ``n_j``
(variance ``q2 / spacing``) integrates into each track's rotation error ``W(t'_k) -
W(t_k)``, so the rows' covariance is ``I + A Lam^-1 A^T`` over the samples the pair's
spans cover; the posterior mean of that noise given the image is the gyro's error the
image shows, and the next iteration linearises the rows there (``normals(correction=)``):
the f column becomes the image's motion, the precise side (a reverse regression). The
gate and the form selection judge each track against the error the others show, and the
rows' time derivatives read the rate low-passed at ``rate_lowpass_hz`` (the raw rate
carries the same noise the rows integrate). ``None`` measures ``q2`` from the samples
(``ImuBuffer.noise_variance``, a running mean over the pairs).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field
from scipy.linalg import LinAlgWarning, cho_solve
from scipy.spatial.transform import Rotation

from service.arrays import F64
from service.gyro.camera import CameraModel
from service.gyro.imu import ImuBuffer
from service.gyro.measurement import (
    DIM,
    I_B,
    I_CX,
    I_CY,
    I_F,
    I_TD,
    I_TH,
    I_TR,
    SCALE,
    Constraint,
    Normals,
    common_projected,
    common_rows,
    normals,
    rotation_rows,
    triplet_rows,
)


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
    gyro_noise: float | None = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="the gyro's white noise, rad/s/sqrt(Hz), in the no-parallax rows as errors "
        "in the variables (module docstring); None: measured from the samples; 0 (default): "
        "the gyro taken as exact, whose noise then pulls f low (regression dilution)",
    )
    rate_lowpass_hz: float = Field(
        30.0,
        ge=0.0,
        le=1000.0,
        description="with gyro_noise not 0: the low-pass of the gyro rate the rows' "
        "derivatives by t_d and t_r read, Hz (0: the samples' own); above the camera's "
        "vibration",
    )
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
    gyro_noise: float | None = None  # the gyro's white noise measured, rad/s/sqrt(Hz)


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
        ekf.x = (x / SCALE).reshape(-1, 1)
        ekf.P = np.diag((std / SCALE) ** 2)
        ekf.F = np.eye(DIM)
        self._ekf = ekf
        self._frozen = False
        self._updates = 0
        self._last_t: float | None = None
        self._rng = np.random.default_rng(c.seed)
        self._noise_var = 0.0  # the gyro's measured white noise density^2, rad^2/s
        self._noise_n = 0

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
        return np.asarray(self._ekf.x.reshape(-1) * SCALE, dtype=np.float64)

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
        sd = np.sqrt(np.clip(np.diag(self._ekf.P), 0.0, None)) * SCALE
        std = CalibrationStd(
            f_px=float(sd[I_F]),
            cx_px=float(sd[I_CX]),
            cy_px=float(sd[I_CY]),
            readout_s=float(sd[I_TR]),
            delay_s=float(sd[I_TD]),
            bias=(float(sd[5]), float(sd[6]), float(sd[7])),
            rot_deg=tuple(float(math.degrees(v)) for v in sd[I_TH]),  # type: ignore[arg-type]
        )
        noise = math.sqrt(self._noise_var) if self._noise_n else None
        return CalibrationEstimate(self.camera, std, self._updates, self._frozen, noise)

    @property
    def covariance(self) -> F64:
        """(11, 11) covariance in SI units (layout in the module docstring)."""
        return np.asarray(self._ekf.P * np.outer(SCALE, SCALE), dtype=np.float64)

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
        self._ekf.Q = np.diag(q / SCALE**2)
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
        w, h_img = self._template.width, self._template.height
        for p in (p0, p1):  # a tracked point far outside the frame is garbage
            with np.errstate(invalid="ignore"):
                good &= (np.abs(p[:, 0] - 0.5 * w) < w) & (np.abs(p[:, 1] - 0.5 * h_img) < h_img)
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
        q2 = self._gyro_noise(tracks, imu)
        corr: F64 | None = None  # the gyro's error the no-parallax rows are linearised at

        def linearise(correction: F64 | None) -> Normals | None:
            return normals(
                self._x_si(),
                self._rotation,
                tracks.t0,
                tracks.t1,
                p0,
                p1,
                imu,
                self._template,
                self.cfg.constraint,
                self.cfg.sigma_px,
                not self.cfg.estimate_principal_point,
                correction,
                self.cfg.rate_lowpass_hz if self.cfg.gyro_noise != 0.0 else 0.0,
            )

        for it in range(self.cfg.iterations):
            nm = linearise(corr)
            if nm is None:
                self._ekf.x, self._ekf.P = x_prior, p_prior
                return UpdateResult(False, "no_imu" if it == 0 else "degenerate")
            noise: GyroErrors | None = None
            if keep is None:
                # what the gyro's noise explains of the no-parallax rows, once for both
                unexplained = self._unexplained(nm, q2, imu) if q2 > 0.0 else None
                form = self._select(nm, p_prior, unexplained)
                keep = self._gate(nm, groups, p_prior, form, q2, imu, unexplained)
                if keep is None:
                    return UpdateResult(False, "gated", len(groups), len(groups), form=form)
                if form == Constraint.ROTATION and q2 > 0.0 and self.cfg.iterations == 1:
                    # relinearise at the gyro's error the image shows (errors in variables)
                    noise = gyro_errors(nm, keep, q2, None, imu)
                    corr = None if noise is None else noise.delta
                    nm = linearise(corr)
                    if nm is None:
                        self._ekf.x, self._ekf.P = x_prior, p_prior
                        return UpdateResult(False, "degenerate", form=form)
            if form == Constraint.ROTATION and q2 > 0.0:
                noise = gyro_errors(nm, keep, q2, corr, imu)
                corr = None if noise is None else noise.delta
            meas = self._measure(nm, groups, keep, form, noise)
            if meas is None:
                self._ekf.x, self._ekf.P = x_prior, p_prior
                return UpdateResult(False, "degenerate")
            h, H = meas
            infl = self._inflation()
            h, H = h / infl, H / infl
            if it > 0:  # iterated EKF: linearised residual at x_i, update taken from the prior
                h = h + H @ (x_prior - self._ekf.x).reshape(-1)
            if it == 0 and noise is not None:  # h, H: the DIM rows equivalent to 2K
                nis, n_meas = noise.nis(), int(noise.residual.shape[0])
            elif it == 0:
                s = np.einsum("ij,jk,ik->i", H, p_prior, H) + 1.0
                nis = float(np.mean(h * h / s))
                n_meas = int(h.shape[0])
            if h.shape[0] > DIM:
                # lossless compression (R = I): any (H', h') with H'^T H' = H^T H and
                # H'^T h' = H^T h gives the same update, with DIM rows instead of K
                H, h = _compress(H, h)
            self._ekf.x, self._ekf.P = x_prior.copy(), p_prior.copy()
            try:  # z = 0 (the constraint), prediction h, whitened noise R = I
                with warnings.catch_warnings():
                    warnings.simplefilter("error", LinAlgWarning)  # ill-conditioned S
                    self._ekf.update(
                        np.zeros((h.shape[0], 1)),
                        HJacobian=lambda _x, H=H: H,
                        Hx=lambda _x, h=h: h.reshape(-1, 1),
                        R=np.eye(h.shape[0]),
                    )
            except (np.linalg.LinAlgError, ValueError, LinAlgWarning):
                self._ekf.x, self._ekf.P = x_prior, p_prior
                return UpdateResult(False, "degenerate", form=form)
            if not (np.isfinite(self._ekf.x).all() and np.isfinite(self._ekf.P).all()):
                self._ekf.x, self._ekf.P = x_prior, p_prior
                return UpdateResult(False, "degenerate", form=form)
        # a readout runs from the top row down (the camera model's t_r >= 0): the mirrored
        # solution a rough start can step into first is projected back onto the bound
        if self._ekf.x[I_TR, 0] < 0.0:
            self._ekf.x[I_TR, 0] = 0.0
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

    def _gyro_noise(self, tracks: TrackPair, imu: ImuBuffer) -> float:
        """The gyro's white noise density squared (rad^2/s) the rows use: the configured
        one, or the running median-based estimate from the samples of the pairs seen
        (ImuBuffer.noise_variance, over the last ~20000 differences; measured either way
        for the estimate's report)."""
        x = self._x_si()
        lo = min(tracks.t0, tracks.t1) + x[I_TD] - 0.02
        hi = max(tracks.t0, tracks.t1) + x[I_TD] + max(x[I_TR], 0.0) + 0.02
        got = imu.noise_variance(lo, hi)
        if got is not None:
            var, n = got
            self._noise_n = min(self._noise_n + n, NOISE_MEMORY)
            self._noise_var += (var - self._noise_var) * n / self._noise_n
        if self.cfg.gyro_noise is not None:
            return self.cfg.gyro_noise**2
        return self._noise_var

    def _unexplained(
        self,
        nm: Normals,
        q2: float,
        imu: ImuBuffer,
        keep: NDArray[np.bool_] | None = None,
    ) -> F64:
        """The no-parallax rows (N, 2) less what the gyro's noise explains: each track
        against the rotation error the ``keep`` tracks (default: every finite one) show."""
        r, _ = rotation_rows(nm)
        if keep is None:
            keep = np.asarray(np.isfinite(r).all(axis=1), dtype=bool)
        errors = gyro_errors(nm, keep, q2, None, imu) if keep.any() else None
        if errors is None:
            return r
        assert nm.reproj_dg is not None
        return np.asarray(r + np.einsum("nij,nj->ni", nm.reproj_dg, errors.delta), np.float64)

    def _select(self, nm: Normals, p_prior: F64, unexplained: F64 | None = None) -> Constraint:
        """The form for this pair: AUTO picks ROTATION when the no-parallax rows (less what
        the gyro's noise explains, ``unexplained``, when it is counted: that is no
        parallax) are consistent with the track noise and the prior (median normalised
        innovation below ``parallax_ratio`` times chi-square(2)'s median), else COMMON."""
        if self.cfg.constraint != Constraint.AUTO:
            return self.cfg.constraint
        r, hr = rotation_rows(nm)
        if unexplained is not None:
            r = unexplained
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
        self,
        nm: Normals,
        groups: NDArray[np.int64],
        p_prior: F64,
        form: Constraint,
        q2: float = 0.0,
        imu: ImuBuffer | None = None,
        unexplained: F64 | None = None,
    ) -> NDArray[np.bool_] | None:
        """Per-group (TRIPLETS) or per-track chi-square gate at the prior; with the gyro's
        noise counted, the no-parallax rows less what it explains (``unexplained``, over
        every finite track), then refitted over the tracks kept."""
        gate = self.cfg.gate_chi2
        if form == Constraint.TRIPLETS:
            h, H = triplet_rows(nm, groups)
            s = np.einsum("ij,jk,ik->i", H, p_prior, H) + 1.0
            with np.errstate(invalid="ignore"):
                keep = np.isfinite(h) & (h * h / s < gate)
        elif form == Constraint.ROTATION:
            r, hr = rotation_rows(nm)  # (N, 2), (N, 2, DIM)
            s2 = np.einsum("nij,jk,nlk->nil", hr, p_prior, hr) + np.eye(2)
            # with the gyro's noise: each track against the rotation error the others show
            # (a moving car does not hide in the noise's share), refitted without outliers
            if q2 > 0.0 and imu is not None:
                r = unexplained if unexplained is not None else self._unexplained(nm, q2, imu)
            for k in range(2 if q2 > 0.0 and imu is not None else 1):
                if k > 0 and imu is not None:
                    r = self._unexplained(nm, q2, imu, keep)
                with np.errstate(invalid="ignore"):
                    d2 = np.einsum("ni,ni->n", r, np.linalg.solve(s2, r[:, :, None])[:, :, 0])
                    keep = np.isfinite(d2) & (d2 < 2.0 * gate)
                if not keep.any():
                    return None
        else:
            keep = np.ones(nm.n.shape[0], dtype=bool)
            for _ in range(2):  # refit the plane without the worst tracks once
                rows = common_rows(nm, keep)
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
        nm: Normals,
        groups: NDArray[np.int64],
        keep: NDArray[np.bool_],
        form: Constraint,
        noise: GyroErrors | None = None,
    ) -> tuple[F64, F64] | None:
        """Whitened implicit measurement (h, H) with unit noise, internal units."""
        if form == Constraint.TRIPLETS:
            h, H = triplet_rows(nm, groups)
            return h[keep], H[keep]
        if form == Constraint.ROTATION:
            r, hr = rotation_rows(nm)
            if noise is None:
                return r[keep].reshape(-1), hr[keep].reshape(-1, DIM)
            return noise.rows(hr[keep].reshape(-1, DIM))
        return common_projected(nm, keep)


NOISE_MEMORY = 20_000
"""Gyro samples' fourth differences the running noise estimate averages over."""


@dataclass(frozen=True, slots=True)
class GyroErrors:
    """The no-parallax rows of one pair with the gyro's noise as errors in the variables.

    The gyro's samples carry white noise ``n_j`` (variance ``q2 / spacing``, q2 the
    density squared); integrated as the rotations are (linear between samples), it makes
    track k's rotation from ``t_k`` to ``t'_k`` err by ``W(t'_k) - W(t_k)`` with ``W = int
    n``: tracks share the noise of the samples their spans share. With A the rows'
    derivative by the samples' noise (2K, 3M), the rows' covariance is ``S = I + A Lam^-1
    A^T`` (Lam the noise's precision), applied through Woodbury's identity.

    residual: (2K,) the kept tracks' rows at the uncorrected gyro; delta: (N, 3) each
    track's ``W(t'_k) - W(t_k)`` the image shows (the posterior mean, camera at t'_k; 0 for
    the tracks not kept): the rows' next linearisation point (``normals(correction=)``)."""

    residual: F64
    delta: F64
    a: F64  # (2K, 3M)
    core: F64  # (3M, 3M) lower Cholesky factor of Lam + A^T A
    weighted: F64  # (2K,) S^-1 residual

    def solve(self, x: F64) -> F64:
        """``S^-1 x`` for x (2K,) or (2K, c)."""
        z = cho_solve((self.core, True), self.a.T @ x)
        out: F64 = x - self.a @ z
        return out

    def nis(self) -> float:
        """The rows' normalised innovation squared per row under S (without the prior's
        share)."""
        rows = int(self.residual.shape[0])
        return float(self.residual @ self.weighted) / rows

    def rows(self, jac: F64) -> tuple[F64, F64]:
        """DIM rows with unit noise equivalent to the kept tracks' rows (h, H) under S."""
        gram = jac.T @ self.solve(jac)
        # H'^T H' = H^T S^-1 H and H'^T h' = H^T S^-1 h from the Gram's eigenvectors (it
        # may be singular: a parameter these rows do not see)
        vals, vecs = np.linalg.eigh(0.5 * (gram + gram.T))
        good = vals > 1e-12 * max(float(vals.max()), 1e-300)
        root = np.sqrt(vals[good])
        h = (vecs[:, good].T @ (jac.T @ self.weighted)) / root
        return (
            np.asarray(h, dtype=np.float64),
            np.asarray(root[:, None] * vecs[:, good].T, dtype=np.float64),
        )


def _sample_weights(samples: F64, t: F64) -> F64:
    """(N, M): how the integrated gyro noise ``W(t) = int n`` at times t (N,) depends on
    the noise of the samples (M,) (linear between samples, as the integration reads them;
    W from samples[0])."""
    m = samples.shape[0]
    h = np.diff(samples)
    j = np.clip(np.searchsorted(samples, t, side="right") - 1, 0, m - 2)
    u = np.clip((t - samples[j]) / h[j], 0.0, 1.0)
    # full steps before j: each adds h/2 to both its ends
    full = np.zeros((m - 1, m))
    full[np.arange(m - 1), np.arange(m - 1)] = 0.5 * h
    full[np.arange(m - 1), np.arange(1, m)] = 0.5 * h
    cum = np.vstack([np.zeros((1, m)), np.cumsum(full, axis=0)])  # (m, m): W(samples[i])
    rows = np.arange(t.shape[0])
    w = cum[j].copy()
    w[rows, j] += h[j] * (u - 0.5 * u * u)
    w[rows, j + 1] += h[j] * 0.5 * u * u
    return np.asarray(w, dtype=np.float64)


def gyro_errors(
    nm: Normals,
    keep: NDArray[np.bool_],
    q2: float,
    corr: F64 | None,
    imu: ImuBuffer,
) -> GyroErrors | None:
    """The kept tracks' no-parallax rows with the gyro's noise in the variables
    (``GyroErrors``); None when the samples do not cover the tracks (or the system is not
    finite). The rows were
    linearised at the gyro error ``corr`` (N, 3) or none, so the uncorrected residual is
    ``r - J corr`` to first order; the error the image shows is the posterior mean of the
    samples' noise given those residuals."""
    assert nm.reproj is not None and nm.reproj_dg is not None and nm.spans is not None
    n = nm.spans.shape[0]
    idx = np.nonzero(keep)[0]
    jg = nm.reproj_dg[idx]  # (K, 2, 3)
    r = nm.reproj[idx]
    if corr is not None:
        r = r - np.einsum("kij,kj->ki", jg, corr[idx])
    times = np.concatenate([nm.spans[:, 0], nm.spans[:, 1]])
    held = imu.times
    lo = int(np.searchsorted(held, times.min(), side="right")) - 1
    hi = int(np.searchsorted(held, times.max(), side="left"))
    if lo < 0 or hi >= held.shape[0] or hi - lo < 1:
        return None
    samples = np.asarray(held[lo : hi + 1], dtype=np.float64)
    m = samples.shape[0]
    w = _sample_weights(samples, times)
    dphi = w[n:] - w[:n]  # (N, M): W(t'_k) - W(t_k) in the samples' noise
    k = idx.shape[0]
    # A: (K, 2, 3, M) -> (2K, 3M), each axis's samples
    a = np.asarray(
        (jg[:, :, :, None] * dphi[idx][:, None, None, :]).reshape(2 * k, 3 * m), np.float64
    )
    step = float(np.median(np.diff(samples)))
    try:
        core = np.linalg.cholesky(np.eye(3 * m) * (step / q2) + a.T @ a)
    except np.linalg.LinAlgError:  # not finite: the rows go without the gyro's noise
        return None
    rf = np.asarray(r.reshape(-1), dtype=np.float64)
    z = cho_solve((core, True), a.T @ rf)
    noise = -z.reshape(3, m)  # (axis, sample): the posterior mean of the samples' noise
    delta = dphi @ noise.T  # (N, 3)
    delta[~keep] = 0.0
    weighted = np.asarray(rf - a @ z, np.float64)  # S^-1 r (GyroErrors.solve)
    return GyroErrors(rf, np.asarray(delta, np.float64), a, np.asarray(core, np.float64), weighted)


def _compress(H: F64, h: F64, chunk: int = 48) -> tuple[F64, F64]:
    """DIM rows equivalent to (H, h) for a unit-noise update: ``L^T`` and ``L^-1 H^T h``
    with ``L L^T = H^T H`` (Cholesky; the Gram matrix summed over row chunks keeps every
    product on one BLAS thread: a threaded QR of 200 x 11 took 3-50 ms on a loaded 2-core
    machine). Falls back to QR when H^T H is singular."""
    g = np.zeros((H.shape[1], H.shape[1]))
    b = np.zeros(H.shape[1])
    for j in range(0, H.shape[0], chunk):
        part = H[j : j + chunk]
        g += part.T @ part
        b += part.T @ h[j : j + chunk]
    try:
        low = np.linalg.cholesky(g)
    except np.linalg.LinAlgError:
        q, r = np.linalg.qr(H)
        return np.asarray(r, dtype=np.float64), np.asarray(q.T @ h, dtype=np.float64)
    return np.asarray(low.T, dtype=np.float64), np.asarray(np.linalg.solve(low, b), np.float64)
