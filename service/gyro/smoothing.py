"""Online 3D-rotation smoothing with the black-border constraint (Jia, Sinno & Evans 2014;
thesis chapter 4): an IIR-like SLERP smoother and a constant-velocity UKF on SO(3).

Input: the camera's measured orientation ``R_k`` at each frame's middle row (camera axes ->
world, motion.py's :class:`~service.gyro.motion.OrientationTracker`). Output: the virtual
camera's orientation ``R^_k`` and the stabilising rotation ``stab = R_k^-1 R^_k`` (virtual
camera -> measured camera) that :class:`~service.gyro.rectify.Rectifier` takes.

Black-border projection: when the unconstrained estimate ``R*`` would show pixels outside
the input frame, it is pulled back along the geodesic towards the measurement,

    P(R*) = R exp(beta log(R^-1 R*)),   beta in [0, 1] the largest that keeps the crop inside

(bisection on beta against the output boundary points mapped into the input frame).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial.transform import Rotation, Slerp

from service.arrays import F64
from service.gyro.camera import CameraModel
from service.gyro.rectify import output_matrix


class BorderConstraint:
    """Whether the output crop of a virtual camera stays inside the input frame.

    The output is the virtual pinhole of :func:`~service.gyro.rectify.output_matrix`
    (``zoom``); its boundary (``per_edge`` points per edge, corners included) is mapped by
    ``stab = R^-1 R*`` into the input camera at the middle-row pose, through the lens model,
    and must land at least ``margin_px`` inside the frame. Rolling shutter moves rows by a
    few px around that pose: keep ``margin_px`` at least that large.
    """

    def __init__(
        self, camera: CameraModel, zoom: float, margin_px: float = 0.0, per_edge: int = 3
    ) -> None:
        self.camera = camera
        self.zoom = zoom
        self.margin_px = margin_px
        w, h = camera.width - 1.0, camera.height - 1.0
        s = np.linspace(0.0, 1.0, max(per_edge, 2))
        edge = np.concatenate(
            [
                np.stack([s * w, 0 * s], 1),
                np.stack([w + 0 * s, s * h], 1),
                np.stack([s * w, h + 0 * s], 1),
                np.stack([0 * s, s * h], 1),
            ]
        )
        self.points = np.unique(edge, axis=0)  # (P, 2) output px
        hom = np.concatenate([self.points, np.ones((self.points.shape[0], 1))], axis=1)
        self._rays = hom @ np.linalg.inv(output_matrix(camera, zoom)).T

    def inside_stab(self, stab: Rotation) -> bool:
        """Whether the crop is inside for the stabilising rotation ``stab`` (virtual ->
        measured camera)."""
        d = self._rays @ stab.as_matrix().T
        if not np.all(d[:, 2] > 1e-6):
            return False
        p = self.camera.project(d)
        m = self.margin_px
        return bool(
            np.all(p[:, 0] >= -0.5 + m)
            and np.all(p[:, 0] <= self.camera.width - 0.5 - m)
            and np.all(p[:, 1] >= -0.5 + m)
            and np.all(p[:, 1] <= self.camera.height - 0.5 - m)
        )

    def inside(self, r_meas: Rotation, r_virtual: Rotation) -> bool:
        return self.inside_stab(r_meas.inv() * r_virtual)

    def project(
        self, r_meas: Rotation, r_star: Rotation, steps: int = 20
    ) -> tuple[Rotation, float]:
        """``P(R*)`` and its beta: the largest beta in [0, 1] (bisection, ``steps`` halvings)
        for which ``R exp(beta log(R^-1 R*))`` keeps the crop inside. beta = 0 (the
        measurement itself) is returned when even that is outside (zoom too small)."""
        if self.inside(r_meas, r_star):
            return r_star, 1.0
        v = (r_meas.inv() * r_star).as_rotvec()
        lo, hi = 0.0, 1.0
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            if self.inside_stab(Rotation.from_rotvec(mid * v)):
                lo = mid
            else:
                hi = mid
        return r_meas * Rotation.from_rotvec(lo * v), lo

    def ball_radius(self, n_axes: int = 64, steps: int = 24) -> float:
        """Largest angle r_0 (rad) such that every rotation ``stab`` of angle <= r_0 keeps
        the crop inside (min over ``n_axes`` axes on a Fibonacci sphere, bisection on the
        angle): the geodesic-ball constraint of the offline regression (regression.py)."""
        k = np.arange(n_axes) + 0.5
        z = 1.0 - 2.0 * k / n_axes
        phi = math.pi * (1.0 + math.sqrt(5.0)) * k
        rr = np.sqrt(1.0 - z * z)
        axes = np.stack([rr * np.cos(phi), rr * np.sin(phi), z], axis=1)
        best = math.pi
        for a in axes:
            lo, hi = 0.0, min(best, math.pi / 2)
            if self.inside_stab(Rotation.from_rotvec(hi * a)):
                continue
            for _ in range(steps):
                mid = 0.5 * (lo + hi)
                if self.inside_stab(Rotation.from_rotvec(mid * a)):
                    lo = mid
                else:
                    hi = mid
            best = min(best, lo)
        return best


@dataclass(frozen=True, slots=True)
class SmoothResult:
    """One smoothed frame.

    smoothed: virtual camera orientation (camera axes -> world), after the projection.
    stab: ``R_meas^-1 smoothed``, virtual camera -> measured (middle-row) camera.
    beta: the projection's step (1 = unconstrained estimate kept, 0 = no stabilisation).
    """

    smoothed: Rotation
    stab: Rotation
    beta: float

    @property
    def constrained(self) -> bool:
        return self.beta < 1.0


class SlerpConfig(BaseModel):
    """IIR-like smoother: ``R^_k = slerp(R_k, R^_k-1, alpha)``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    alpha: float = Field(
        0.95,
        ge=0.0,
        lt=1.0,
        description="weight of the previous estimate per frame (time constant ~1/(1-alpha) "
        "frames); 0 = no smoothing",
    )


class SlerpSmoother:
    """``R^_k = argmin_R alpha d^2(R, R^_k-1) + (1 - alpha) d^2(R, R_k)`` = the SLERP from
    R_k towards R^_k-1 at alpha, then the border projection."""

    def __init__(self, cfg: SlerpConfig | None = None, border: BorderConstraint | None = None):
        self.cfg = cfg if cfg is not None else SlerpConfig()
        self.border = border
        self._prev: Rotation | None = None

    def reset(self) -> None:
        self._prev = None

    def update(self, r_meas: Rotation) -> SmoothResult:
        if self._prev is None:
            r_star = r_meas
        else:
            key = Rotation.concatenate([r_meas, self._prev])
            r_star = Slerp([0.0, 1.0], key)([self.cfg.alpha])[0]
        r_hat, beta = (r_star, 1.0) if self.border is None else self.border.project(r_meas, r_star)
        self._prev = r_hat
        return SmoothResult(r_hat, r_meas.inv() * r_hat, beta)


class UkfConfig(BaseModel):
    """Constant-velocity UKF on the rotation: state (phi, omega), phi the rotation vector
    about the last estimate, omega the body rate (rad/s)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    accel_std: float = Field(
        0.5,
        gt=0.0,
        le=1e3,
        description="white angular acceleration driving the rate, rad/s^2 (process noise)",
    )
    meas_std_deg: float = Field(
        1.0, gt=0.0, le=90.0, description="measurement noise: how far to trust R_k, deg"
    )
    fps: float = Field(30.0, gt=0.0, le=1e4, description="frame rate: the prediction step")


class UkfSmoother:
    """filterpy's UnscentedKalmanFilter on ``x = (phi, omega)``:

        R(x) = R_ref Exp(phi)
        f(x): phi <- Log(Exp(phi) Exp(omega dt)), omega <- omega     (constant velocity)
        h(x) = phi, measured z = Log(R_ref^-1 R_k)

    After each update the estimate ``R* = R(x)`` is projected (border constraint) to ``R^``
    and the state re-centred there: ``R_ref <- R^``, ``phi <- 0``, omega and P kept (the
    thesis passes the projected mean to the next step)."""

    def __init__(self, cfg: UkfConfig | None = None, border: BorderConstraint | None = None):
        self.cfg = cfg if cfg is not None else UkfConfig()
        self.border = border
        dt = 1.0 / self.cfg.fps
        pts = MerweScaledSigmaPoints(6, alpha=0.1, beta=2.0, kappa=0.0)
        ukf = UnscentedKalmanFilter(6, 3, dt, hx=_hx, fx=_fx, points=pts)
        ukf.Q = Q_discrete_white_noise(
            dim=2, dt=dt, var=self.cfg.accel_std**2, block_size=3, order_by_dim=False
        )
        ukf.R = np.eye(3) * math.radians(self.cfg.meas_std_deg) ** 2
        self._ukf = ukf
        self._ref: Rotation | None = None

    def reset(self) -> None:
        self._ref = None

    def update(self, r_meas: Rotation) -> SmoothResult:
        ukf = self._ukf
        if self._ref is None:
            self._ref = r_meas
            ukf.x = np.zeros(6)
            ukf.P = np.diag([math.radians(self.cfg.meas_std_deg) ** 2] * 3 + [1.0] * 3)
            return SmoothResult(r_meas, Rotation.identity(), 1.0)
        ukf.predict()
        z = (self._ref.inv() * r_meas).as_rotvec()
        ukf.update(z)
        r_star = self._ref * Rotation.from_rotvec(ukf.x[:3])
        r_hat, beta = (r_star, 1.0) if self.border is None else self.border.project(r_meas, r_star)
        self._ref = r_hat
        x = ukf.x.copy()
        x[:3] = 0.0
        ukf.x = x
        return SmoothResult(r_hat, r_meas.inv() * r_hat, beta)

    @property
    def rate(self) -> F64:
        """(3,) estimated body rate of the smoothed camera, rad/s."""
        return np.asarray(self._ukf.x[3:], dtype=np.float64)


def _fx(x: F64, dt: float) -> F64:
    phi = (Rotation.from_rotvec(x[:3]) * Rotation.from_rotvec(x[3:] * dt)).as_rotvec()
    return np.concatenate([phi, x[3:]])


def _hx(x: F64) -> F64:
    return np.asarray(x[:3], dtype=np.float64)
