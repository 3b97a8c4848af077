"""Motion filters on warp-space elements (paper Sections 4.1, 5.2).

A :class:`MotionFilter` smooths a sequence of group elements online. The Kalman filter
runs on the element's linear coordinates (``Warp.to_vector``): (tx, ty, alpha, log s)
for rigid warps, the 8 corner displacements (full-res px) for homographies. The model is
a random walk per coordinate (constant position, F = H = I), with isotropic process noise
``q`` and measurement noise ``r``; the steady-state gain is about ``sqrt(q / r)`` per frame
(time constant ~1/gain frames), identical for every coordinate whatever its unit.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np
from filterpy.kalman import KalmanFilter

from service.arrays import F64
from service.engine.config import FilterConfig
from service.engine.warps import RigidWarp, Warp


class MotionFilter(Protocol):
    """Online filter ``F`` over a trajectory of warps (one call pair per frame)."""

    def reset(self, x: Warp) -> None:
        """Restart at ``x`` with the steady-state uncertainty."""
        ...

    def predict(self) -> Warp:
        """Advance one frame; the prior estimate for the current frame."""
        ...

    def update(self, z: Warp) -> Warp:
        """Fuse the current frame's measurement ``z``; the posterior estimate."""
        ...

    def shift(self, x: Warp) -> None:
        """Replace the current estimate by ``x`` (covariance kept), e.g. after feedback."""
        ...

    @property
    def state(self) -> Warp: ...


def steady_state_prior(q: float, r: float) -> float:
    """Steady-state prior variance ``P-`` of a scalar random walk: P- = q + P- r/(P- + r)."""
    return 0.5 * (q + math.sqrt(q * q + 4.0 * q * r))


class KalmanWarpFilter:
    """filterpy KalmanFilter on a warp's vector form, random-walk model.

    # x_k = x_{k-1} + w,  w ~ N(0, q I)      (predict: P = P + Q)
    # z_k = x_k + v,      v ~ N(0, r I)      (update:  K = P (P + R)^-1)
    """

    def __init__(self, template: Warp, cfg: FilterConfig) -> None:
        self._template = template
        n = template.to_vector().shape[0]
        self._q = cfg.process_noise
        self._r = cfg.measurement_noise
        kf = KalmanFilter(dim_x=n, dim_z=n)
        kf.F = np.eye(n)
        kf.H = np.eye(n)
        kf.Q = np.eye(n) * self._q
        kf.R = np.eye(n) * self._r
        self._kf = kf
        # The rigid angle is unwrapped against the estimate before fusing.
        self._angle_index = 2 if isinstance(template, RigidWarp) else None
        self.reset(template.identity())

    def reset(self, x: Warp) -> None:
        self._kf.x = x.to_vector().reshape(-1, 1).copy()
        prior = steady_state_prior(self._q, self._r)
        post = prior * self._r / (prior + self._r)
        self._kf.P = np.eye(self._kf.dim_x) * post

    def predict(self) -> Warp:
        self._kf.predict()
        return self.state

    def update(self, z: Warp) -> Warp:
        v = z.to_vector()
        if self._angle_index is not None:
            k = self._angle_index
            x_a = float(self._kf.x[k, 0])
            v[k] = x_a + math.remainder(v[k] - x_a, 2.0 * math.pi)
        self._kf.update(v.reshape(-1, 1))
        return self.state

    def shift(self, x: Warp) -> None:
        self._kf.x = x.to_vector().reshape(-1, 1).copy()

    @property
    def state(self) -> Warp:
        v: F64 = np.asarray(self._kf.x, dtype=np.float64).reshape(-1)
        return self._template.with_vector(v)
