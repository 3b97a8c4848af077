"""The camera's continuous-time path: pose, angular velocity and acceleration at any time.

The per-frame processes of :mod:`service.sim.synthetic` (wind, sway, jitter, yaw, altitude,
gusts, drifts) are sampled at the frame times ``t_i = i / fps``; here each component
(X, Y, altitude, pitch, roll, yaw) is a ``scipy.interpolate.CubicSpline`` through those
samples (not-a-knot ends, extrapolated by the end polynomials a frame or so past either
end), so at ``t_i`` the path takes exactly the per-frame value. Vibration, which is too fast
for frame-rate knots, is added analytically (:class:`Vibration`): a sum of sinusoids per
rotation axis with random frequencies in a band and a slowly varying amplitude.

World and camera axes are those of ``synthetic.py``: the ground is ``Z = 0``, ``Z`` points
into the ground, the camera centre is ``C = (X, Y, -altitude)``; a world point ``P`` has
camera coordinates ``R (P - C)`` (camera x right, y down, z forward), with
``R = Rz(yaw) Ry(roll) Rx(pitch)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.interpolate import CubicSpline

from service.arrays import F64


def rotations(pitch: F64, roll: F64, yaw: F64) -> F64:
    """(N, 3, 3) world -> camera rotations ``Rz(yaw) Ry(roll) Rx(pitch)`` (radians)."""
    cx, sx = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(roll), np.sin(roll)
    cz, sz = np.cos(yaw), np.sin(yaw)
    out = np.empty((*np.shape(pitch), 3, 3))
    out[..., 0, 0] = cz * cy
    out[..., 0, 1] = cz * sy * sx - sz * cx
    out[..., 0, 2] = cz * sy * cx + sz * sx
    out[..., 1, 0] = sz * cy
    out[..., 1, 1] = sz * sy * sx + cz * cx
    out[..., 1, 2] = sz * sy * cx - cz * sx
    out[..., 2, 0] = -sy
    out[..., 2, 1] = cy * sx
    out[..., 2, 2] = cy * cx
    return out


def _rotation_rates(ang: F64, rate: F64) -> tuple[F64, F64]:
    """R (N, 3, 3) and dR/dt (N, 3, 3) from angles (N, 3) = (pitch, roll, yaw) and rates."""
    p, r, y = ang[:, 0], ang[:, 1], ang[:, 2]
    z, o = np.zeros_like(p), np.ones_like(p)
    cx, sx, cy, sy, cz, sz = np.cos(p), np.sin(p), np.cos(r), np.sin(r), np.cos(y), np.sin(y)

    def m(*rows: tuple[F64, F64, F64]) -> F64:
        return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)

    rx = m((o, z, z), (z, cx, -sx), (z, sx, cx))
    ry = m((cy, z, sy), (z, o, z), (-sy, z, cy))
    rz = m((cz, -sz, z), (sz, cz, z), (z, z, o))
    drx = m((z, z, z), (z, -sx, -cx), (z, cx, -sx))
    dry = m((-sy, z, cy), (z, z, z), (-cy, z, -sy))
    drz = m((-sz, -cz, z), (cz, -sz, z), (z, z, z))
    big = rz @ ry @ rx
    d = (
        (drz @ ry @ rx) * rate[:, 2, None, None]
        + (rz @ dry @ rx) * rate[:, 1, None, None]
        + (rz @ ry @ drx) * rate[:, 0, None, None]
    )
    return big, d


@dataclass(frozen=True)
class Vibration:
    """Analytic high-frequency rotation: per axis a (pitch, roll, yaw), a sum of tones
    ``sum_j w_aj env_a(t) sin(2 pi f_aj t + phi_aj)``; the envelope (radians) moves slowly
    between ``lo`` and ``hi``: ``env_a(t) = lo + (hi - lo) (1 + sin(2 pi nu_a t + psi_a)) / 2``.
    ``weights`` sum to 1 per axis, so the peak of an axis never exceeds its envelope.

    freqs, phases, weights: (3, k). lo, hi: (3,) rad. env_hz, env_phase: (3,).
    """

    freqs: F64
    phases: F64
    weights: F64
    lo: F64
    hi: F64
    env_hz: F64
    env_phase: F64

    @classmethod
    def draw(
        cls,
        rng: np.random.Generator,
        amplitude_px: tuple[float, float],
        band_hz: tuple[float, float],
        tones: int,
        focal_px: float,
        half_diag_px: float,
    ) -> Vibration:
        """Tones in ``band_hz``; pitch/roll envelopes give ``amplitude_px`` of image motion
        at the centre (``atan(px / f)``), yaw moves the frame corners by half as much."""
        freqs = rng.uniform(band_hz[0], band_hz[1], (3, tones))
        phases = rng.uniform(0.0, 2.0 * math.pi, (3, tones))
        w = rng.uniform(0.5, 1.0, (3, tones))
        weights = w / w.sum(axis=1, keepdims=True)
        tilt = np.array([math.atan(a / focal_px) for a in amplitude_px])
        spin = np.array([0.5 * a / half_diag_px for a in amplitude_px])
        lo = np.array([tilt[0], tilt[0], spin[0]])
        hi = np.array([tilt[1], tilt[1], spin[1]])
        env_hz = rng.uniform(0.05, 0.25, 3)
        env_phase = rng.uniform(0.0, 2.0 * math.pi, 3)
        return cls(freqs, phases, weights, lo, hi, env_hz, env_phase)

    def angles(self, t: F64) -> tuple[F64, F64]:
        """Angles (N, 3) rad and their time derivatives (N, 3) rad/s at times t (N,)."""
        tt = t[:, None]
        env_arg = 2.0 * math.pi * self.env_hz * tt + self.env_phase
        env = self.lo + (self.hi - self.lo) * (1.0 + np.sin(env_arg)) / 2.0
        denv = (self.hi - self.lo) * math.pi * self.env_hz * np.cos(env_arg)
        arg = 2.0 * math.pi * self.freqs[None] * t[:, None, None] + self.phases[None]
        s = (self.weights[None] * np.sin(arg)).sum(axis=2)
        ds = (self.weights[None] * 2.0 * math.pi * self.freqs[None] * np.cos(arg)).sum(axis=2)
        return env * s, denv * s + env * ds


class CameraPath:
    """Continuous camera pose. ``times``: (n,) frame times s; ``angles``: (n, 3) pitch, roll,
    yaw rad; ``position``: (n, 2) ground X, Y m; ``altitude``: (n,) m; at the frame times
    the path equals these samples (plus ``vibration``, when given)."""

    def __init__(
        self,
        times: F64,
        angles: F64,
        position: F64,
        altitude: F64,
        vibration: Vibration | None = None,
    ) -> None:
        values = np.column_stack([angles, position, altitude])  # (n, 6)
        if len(times) == 1:  # a single frame: a constant path
            times = np.array([times[0], times[0] + 1.0])
            values = np.vstack([values, values])
        self._spline = CubicSpline(times, values, axis=0, bc_type="not-a-knot")
        self.vibration = vibration

    def _values(self, t: F64, nu: int) -> F64:
        return np.asarray(self._spline(t, nu), dtype=np.float64)

    def angles(self, t: ArrayLike) -> tuple[F64, F64]:
        """(pitch, roll, yaw) (N, 3) rad and rates (N, 3) rad/s at times t (N,) s."""
        tt = np.atleast_1d(np.asarray(t, dtype=np.float64))
        ang = self._values(tt, 0)[:, :3]
        rate = self._values(tt, 1)[:, :3]
        if self.vibration is not None:
            va, vr = self.vibration.angles(tt)
            ang, rate = ang + va, rate + vr
        return ang, rate

    def rotation(self, t: ArrayLike) -> F64:
        """(N, 3, 3) world -> camera rotation at times t (N,)."""
        ang, _ = self.angles(t)
        return rotations(ang[:, 0], ang[:, 1], ang[:, 2])

    def centre(self, t: ArrayLike, nu: int = 0) -> F64:
        """(N, 3) camera centre (m) in world axes, or its ``nu``-th time derivative."""
        tt = np.atleast_1d(np.asarray(t, dtype=np.float64))
        v = self._values(tt, nu)
        return np.column_stack([v[:, 3], v[:, 4], -v[:, 5]])

    def altitude(self, t: ArrayLike) -> F64:
        """(N,) altitude above the ground plane, m."""
        tt = np.atleast_1d(np.asarray(t, dtype=np.float64))
        return self._values(tt, 0)[:, 5]

    def angular_velocity(self, t: ArrayLike) -> F64:
        """(N, 3) rad/s: the camera's angular velocity in camera axes,
        ``[w]x = R dR^T/dt`` (so a static world point moves as ``dp/dt = -w x p``)."""
        ang, rate = self.angles(t)
        r, dr = _rotation_rates(ang, rate)
        om = r @ np.transpose(dr, (0, 2, 1))
        return np.column_stack([om[:, 2, 1], om[:, 0, 2], om[:, 1, 0]])

    def ground_to_image(self, t: ArrayLike, k: F64, plane_z: float = 0.0) -> F64:
        """(N, 3, 3): points (X, Y) of the plane ``Z = plane_z`` (m) -> ideal pinhole px of
        the pose at times t; normalised so ``M[2, 2] = 1`` (``plane_z < 0`` is above the
        ground)."""
        r = self.rotation(t)
        c = self.centre(t)
        m = np.zeros((len(c), 3, 3))
        m[:, 0, 0] = 1.0
        m[:, 1, 1] = 1.0
        m[:, 0, 2] = -c[:, 0]
        m[:, 1, 2] = -c[:, 1]
        m[:, 2, 2] = plane_z - c[:, 2]
        g = k[None] @ r @ m
        return np.asarray(g / g[:, 2:3, 2:3], dtype=np.float64)
