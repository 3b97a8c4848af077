"""Offline constrained 3D-rotation smoothing as manifold regression (Jia & Evans, IEEE TSP;
ICASSP 2013; thesis chapter 3), for a recorded clip with its IMU log.

Given the measured orientations ``R~_i`` (camera axes -> world, i = 1..N, e.g. from
motion.py's OrientationTracker), find

    min  F(R) = sum_i 1/2 d^2(R~_i, R_i) + alpha sum_i 1/2 d^2(R_i, R_i+1)
    s.t. d(R_i, R~_i) <= r_0 for every i            (geodesic balls: the crop stays inside)

with ``d(A, B) = |Log(A^-1 B)|``, the rotation angle (rad). The slides' ``d_g`` is the
Frobenius norm of the matrix logarithm, ``sqrt(2)`` times this angle: both terms scale
alike, so the minimiser for a given alpha is the same; only ``r_0`` is quoted in angle here.

Tangent vectors at ``R_i`` are body-frame rotation vectors (``R_i Exp(xi)``). The Riemannian
gradient is ``g_i = -Log(R_i^-1 R~_i) - alpha (Log(R_i^-1 R_i-1) + Log(R_i^-1 R_i+1))`` and the
projection onto a ball is exact: ``R~_i Exp(r_0 v / |v|)`` with ``v = Log(R~_i^-1 R_i)``.

- **gradient projection**: ``R <- Proj(R Exp(-s g))``, Armijo backtracking along the
  projection arc from ``s = 1 / (1 + 4 alpha)`` (the inverse of the largest curvature).
- **two-metric projection** (Bertsekas): the same arc with the scaled direction
  ``-D g``. On nodes whose constraint is active and whose gradient pushes outward, D is
  diagonal (``1 / H_ii``); on the others it is the inverse of the Gauss-Newton Hessian
  ``I + alpha L`` (L the chain's Laplacian: tridiagonal, one banded solve per iteration).

Both start from ``R = R~`` (feasible) and only take steps that lower F, so the objective
is monotone; every iterate satisfies the constraints to rounding.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.linalg import solve_banded
from scipy.spatial.transform import Rotation

from service.arrays import F64


class Solver(StrEnum):
    GRADIENT_PROJECTION = "gradient_projection"
    TWO_METRIC = "two_metric"


class RegressionConfig(BaseModel):
    """Weights, constraint and stopping rule of the manifold regression."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    alpha: float = Field(50.0, gt=0.0, le=1e7, description="weight of the first differences")
    r0: float = Field(
        0.05,
        gt=0.0,
        le=3.0,
        description="geodesic ball radius, rad (smoothing.BorderConstraint.ball_radius)",
    )
    solver: Solver = Field(Solver.TWO_METRIC, description="gradient projection or two-metric")
    max_iter: int = Field(500, ge=1, le=100000, description="iteration cap")
    tol: float = Field(
        1e-10, ge=0.0, le=1.0, description="stop when the relative decrease of F is below this"
    )
    armijo: float = Field(1e-4, gt=0.0, lt=0.5, description="Armijo sufficient-decrease factor")


@dataclass(frozen=True, slots=True)
class IterationLog:
    objective: float  # F after the iteration
    max_violation: float  # max_i d(R_i, R~_i) - r_0, rad (<= 0 when feasible)
    step: float  # accepted step length s
    grad_norm: float  # |g|, rms over the nodes, rad


@dataclass(frozen=True, slots=True)
class RegressionResult:
    rotations: Rotation  # (N) the smoothed orientations
    log: tuple[IterationLog, ...]  # iteration 0 = the start R = R~
    converged: bool
    solver: Solver


def objective(r: Rotation, measured: Rotation, alpha: float) -> float:
    """F(R) (rad^2)."""
    fit = (measured.inv() * r).magnitude()
    diff = (r[:-1].inv() * r[1:]).magnitude() if len(r) > 1 else np.zeros(0)
    return float(0.5 * np.sum(fit**2) + 0.5 * alpha * np.sum(diff**2))


def gradient(r: Rotation, measured: Rotation, alpha: float) -> F64:
    """(N, 3) Riemannian gradient of F, body-frame tangent at each R_i."""
    g = -(r.inv() * measured).as_rotvec()
    if len(r) > 1:
        fwd = (r[:-1].inv() * r[1:]).as_rotvec()  # Log(R_i^-1 R_i+1), i < N
        bwd = (r[1:].inv() * r[:-1]).as_rotvec()  # Log(R_i^-1 R_i-1), i > 0
        g[:-1] -= alpha * fwd
        g[1:] -= alpha * bwd
    return np.asarray(g, dtype=np.float64)


def project_balls(r: Rotation, measured: Rotation, r0: float) -> Rotation:
    """Each R_i moved onto the ball of radius r0 about R~_i if outside (exact)."""
    v = (measured.inv() * r).as_rotvec()
    n = np.linalg.norm(v, axis=1)
    out = n > r0
    if not out.any():
        return r
    v[out] *= (r0 / n[out])[:, None]
    return measured * Rotation.from_rotvec(v)


def _violation(r: Rotation, measured: Rotation, r0: float) -> float:
    return float((measured.inv() * r).magnitude().max() - r0)


def _scaled_direction(g: F64, r: Rotation, measured: Rotation, cfg: RegressionConfig) -> F64:
    """Two-metric direction: -D g (module docstring)."""
    n = g.shape[0]
    a = cfg.alpha
    diag = np.full(n, 1.0 + 2.0 * a)
    diag[0] -= a
    diag[-1] -= a
    if n == 1:
        diag[:] = 1.0
    v = (measured.inv() * r).as_rotvec()
    rad = np.linalg.norm(v, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        outward = np.einsum("ij,ij->i", -g, v) > 0.0  # descent pushes out of the ball
    active = (rad >= cfg.r0 * (1.0 - 1e-9)) & outward
    d = np.zeros_like(g)
    d[active] = -g[active] / diag[active, None]
    free = np.nonzero(~active)[0]
    if free.size:
        # banded (tridiagonal) I + alpha L restricted to the free nodes, in chain order
        ab = np.zeros((3, free.size))
        ab[1] = diag[free]
        adjacent = np.diff(free) == 1
        ab[0, 1:] = np.where(adjacent, -a, 0.0)
        ab[2, :-1] = np.where(adjacent, -a, 0.0)
        d[free] = solve_banded((1, 1), ab, -g[free])
    return d


def solve(measured: Rotation, cfg: RegressionConfig | None = None) -> RegressionResult:
    """Run the chosen solver from ``R = R~``; every iteration logged."""
    cfg = cfg if cfg is not None else RegressionConfig()
    r = measured
    f = objective(r, measured, cfg.alpha)
    g = gradient(r, measured, cfg.alpha)
    log = [IterationLog(f, _violation(r, measured, cfg.r0), 0.0, _rms(g))]
    converged = False
    s0 = 1.0 / (1.0 + 4.0 * cfg.alpha) if cfg.solver == Solver.GRADIENT_PROJECTION else 1.0
    for _ in range(cfg.max_iter):
        if cfg.solver == Solver.GRADIENT_PROJECTION:
            d = -g
        else:
            d = _scaled_direction(g, r, measured, cfg)
        s = s0
        accepted = False
        for _ in range(40):  # Armijo along the projection arc
            cand = project_balls(r * Rotation.from_rotvec(s * d), measured, cfg.r0)
            fc = objective(cand, measured, cfg.alpha)
            moved = (r.inv() * cand).as_rotvec()
            if fc < f and fc <= f + cfg.armijo * float(np.sum(g * moved)):
                accepted = True
                break
            s *= 0.5
        if not accepted:
            converged = True
            break
        decrease = (f - fc) / max(f, 1e-300)
        r, f = cand, fc
        g = gradient(r, measured, cfg.alpha)
        log.append(IterationLog(f, _violation(r, measured, cfg.r0), s, _rms(g)))
        if decrease < cfg.tol:
            converged = True
            break
    return RegressionResult(r, tuple(log), converged, cfg.solver)


def _rms(g: F64) -> float:
    return float(np.sqrt(np.mean(np.sum(g * g, axis=1))))
