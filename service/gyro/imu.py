"""IMU sample batches, a robust time-ordered buffer, and gyro integration on SO(3).

Everything here is on the **gyro clock** and in **gyro axes** (docs/CONVENTIONS.md, "Gyro,
rolling shutter and 3D rotation"); the camera model maps frame times and camera axes to
them. :class:`ImuBuffer` never raises on bad input: every sample it refuses is counted by
:class:`DropReason`, and a query it cannot answer returns ``None``.

Integration rule (``ImuBuffer.orientations``): the bias-corrected rate ``w(t) = g(t) - b``
is interpolated between samples by the cubic Hermite through the samples with the
derivatives ``w'_k`` of ``np.gradient`` (second-order central differences); over a step of
length ``h`` from sample k to k + 1 the body-frame increment is ``Exp(phi)`` with

    phi = h (w_k + w_k+1) / 2 + h^2 / 12 (w'_k - w'_k+1)       (integral of the cubic)
        + h^2 / 12 (w_k x w_k+1)                                (coning: 2nd Magnus term)

and the orientation is the ordered product ``R(t_k+1) = R(t_k) Exp(phi)``; a query between
samples integrates the same cubic over the partial step. Error: the coning term is exact
for a linear rate (the next Magnus term is O(h^5 |w|^2 |w'|)); the rate's quadrature errs
by about ``h^4 / 72 (w^(3)(b) - w^(3)(a))`` (the central differences' error inside the end
correction), bounded, not accumulating: 4e-7 rad at 400 Hz for the synthetic rig's
9-17.5 Hz vibration, where the plain trapezoid (``cubic=False``, a linear rate) errs by
``h^2 / 12 (w'(b) - w'(a))`` = 3e-5 rad and biases the focal estimate by ~0.3 % (it
shrinks the vibration's amplitude). ``tests/gyro/test_imu.py`` measures both against an
analytic trajectory.

Low-pass (``orientations(..., lowpass_hz=f)``, the feed's ``gyro.lowpass_hz``): before the
integration the rates are filtered by a zero-phase windowed-sinc FIR (``scipy.signal.
firwin``, Hamming) whose window spans :data:`LOWPASS_CYCLES` periods of the cutoff, so the
transition band is about as wide as the cutoff. A gyro's white noise integrates into a
random walk of the rows' rotations (0.27 px per 2.5 ms sample at 1080p for the
simulator's vibrating-mount gyro, 4e-3 rad/s/sqrt(Hz)); the camera's own vibration sits
below some tens of Hz, so a cutoff above it keeps the motion and removes most of the
noise. Each sample's filtered rate reads the samples up to :func:`lowpass_reach_s` on
either side, never across a gap; where the block ends (the newest samples, before later
ones arrive) the taps that fall outside are dropped and the rest renormalised.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from enum import StrEnum
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike
from pydantic import BaseModel, ConfigDict, Field
from scipy.signal import firwin
from scipy.spatial.transform import Rotation

from service.arrays import F64

LOWPASS_CYCLES = 3.0
"""The gyro low-pass's window, in periods of its cutoff (41 taps for 30 Hz at 400 Hz)."""
CHI2_1_MEDIAN = 0.454936423119572
"""The median of chi-square with one degree of freedom (of a unit normal's square)."""


class DropReason(StrEnum):
    """Why the buffer refused a sample."""

    BAD_SHAPE = "bad_shape"  # the batch's arrays do not describe N samples of 3 axes
    NON_FINITE = "non_finite"  # NaN or inf in the timestamp or the gyro reading
    OUT_OF_RANGE = "out_of_range"  # |gyro| above max_rate_rad_s (saturated or garbage)
    ABSURD_TIME = "absurd_time"  # negative, beyond max_time_s, or a jump ahead not confirmed
    LATE = "late"  # at or before the committed watermark, or older than the retention
    DUPLICATE = "duplicate"  # within duplicate_tol_s of a sample already held


@dataclass(frozen=True, slots=True)
class ImuBatch:
    """A batch of IMU samples as received (no validation: the buffer validates).

    t: (N,) float64 s, gyro clock. gyro: (N, 3) float64 rad/s, gyro axes.
    accel: (N, 3) float64 m/s^2, gyro axes, or None when the IMU has no accelerometer.
    """

    t: ArrayLike
    gyro: ArrayLike
    accel: ArrayLike | None = None


class ImuBufferConfig(BaseModel):
    """Validation and retention limits of :class:`ImuBuffer`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_rate_rad_s: float = Field(
        60.0, gt=0.0, le=1e4, description="gyro readings above this norm are dropped, rad/s"
    )
    max_time_s: float = Field(
        1e11, gt=0.0, description="timestamps above this (s) are absurd (3000 years)"
    )
    duplicate_tol_s: float = Field(
        1e-6, ge=0.0, le=1e-2, description="samples closer than this to a held one, s"
    )
    max_gap_s: float = Field(
        0.05,
        gt=0.0,
        le=10.0,
        description="no integration across a gap longer than this between samples, s",
    )
    retention_s: float = Field(
        10.0, gt=0.0, le=3600.0, description="samples older than newest - retention are pruned"
    )
    max_jump_s: float = Field(
        5.0,
        gt=0.0,
        le=3600.0,
        description="a sample further ahead of the newest than this is a clock jump candidate",
    )
    cubic: bool = Field(
        True,
        description="integrate the cubic Hermite of the rate (true) or the linear one "
        "(false, the plain trapezoid)",
    )
    rebase_after: int = Field(
        50,
        ge=1,
        le=100000,
        description="consecutive, mutually consistent jump candidates that restart the buffer "
        "on the new clock (IMU reboot)",
    )


@dataclass(frozen=True, slots=True)
class PushReport:
    """What one :meth:`ImuBuffer.push` did with its batch."""

    received: int
    accepted: int
    reordered: int  # accepted although older than the newest sample held (merged in place)
    dropped: dict[DropReason, int]
    gaps: tuple[tuple[float, float], ...]  # (t_before, t_after) of new gaps > max_gap_s
    clock_reset: bool


@dataclass(slots=True)
class ImuCounters:
    """Running counters of one buffer."""

    received: int = 0
    accepted: int = 0
    reordered: int = 0
    dropped: dict[DropReason, int] = field(default_factory=lambda: dict.fromkeys(DropReason, 0))
    gaps: int = 0
    clock_resets: int = 0
    pruned: int = 0


def _empty(cols: int) -> F64:
    return np.zeros((0, cols), dtype=np.float64) if cols else np.zeros(0, dtype=np.float64)


class ImuBuffer:
    """Time-ordered gyro (+ accelerometer) samples of one feed; answers rotation queries."""

    def __init__(self, cfg: ImuBufferConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else ImuBufferConfig()
        self.counters = ImuCounters()
        self._t = _empty(0)
        self._g = _empty(3)
        self._a = _empty(3)
        self._watermark = -np.inf
        self._pending_t = _empty(0)
        self._pending_g = _empty(3)
        self._pending_a = _empty(3)
        self._gaps: list[tuple[float, float]] = []

    # -- state -----------------------------------------------------------------------

    def __len__(self) -> int:
        return int(self._t.shape[0])

    @property
    def span(self) -> tuple[float, float] | None:
        """(oldest, newest) sample time held, s, or None when empty."""
        if len(self) == 0:
            return None
        return float(self._t[0]), float(self._t[-1])

    @property
    def gaps(self) -> tuple[tuple[float, float], ...]:
        """Gaps longer than ``max_gap_s`` seen since the start, (t_before, t_after)."""
        return tuple(self._gaps)

    @property
    def times(self) -> F64:
        """(N,) float64 sample times held, s (read-only view)."""
        v = self._t.view()
        v.flags.writeable = False
        return v

    def commit(self, t: float) -> None:
        """Declare every time up to ``t`` consumed: samples at or before it are late from now on."""
        if np.isfinite(t):
            self._watermark = max(self._watermark, float(t))

    def prune(self, before: float) -> int:
        """Drop samples older than ``before`` (the last one at or before it is kept for
        interpolation); returns how many were dropped."""
        k = int(np.searchsorted(self._t, before, side="right")) - 1
        if k <= 0:
            return 0
        self._t, self._g, self._a = self._t[k:], self._g[k:], self._a[k:]
        self.counters.pruned += k
        return k

    def since(self, before: float) -> ImuBuffer:
        """A copy holding the samples from ``before`` on (and the last one at or before it,
        for interpolation), with the same configuration, counters, watermark, pending
        samples and gaps; this buffer is unchanged."""
        k = max(0, int(np.searchsorted(self._t, before, side="right")) - 1)
        out = copy.copy(self)
        out.counters = copy.deepcopy(self.counters)
        out._gaps = list(self._gaps)
        out._t, out._g, out._a = self._t[k:].copy(), self._g[k:].copy(), self._a[k:].copy()
        return out

    def clear(self) -> None:
        """Forget every sample (counters kept)."""
        self._t, self._g, self._a = _empty(0), _empty(3), _empty(3)
        self._watermark = -np.inf

    def reset_clock(self) -> None:
        """The samples' clock restarted (an IMU reboot, a publisher restarted on another
        clock): forget every sample and jump candidate, and count a clock reset."""
        self.clear()
        self._pending_t, self._pending_g, self._pending_a = _empty(0), _empty(3), _empty(3)
        self.counters.clock_resets += 1

    # -- input -----------------------------------------------------------------------

    def push(self, batch: ImuBatch) -> PushReport:
        """Validate and merge one batch. Never raises; refused samples are counted."""
        dropped = dict.fromkeys(DropReason, 0)
        arrays = _coerce(batch)
        if arrays is None:
            n = _guess_len(batch)
            dropped[DropReason.BAD_SHAPE] = n
            return self._report(n, 0, 0, dropped, (), False)
        t, g, a = arrays
        n = int(t.shape[0])
        cfg = self.cfg

        finite = np.isfinite(t) & np.isfinite(g).all(axis=1)
        dropped[DropReason.NON_FINITE] = int((~finite).sum())
        with np.errstate(over="ignore", invalid="ignore"):  # 1e308 readings: inf norm
            norm = np.linalg.norm(np.where(finite[:, None], g, 0.0), axis=1)
        in_range = finite & (norm <= cfg.max_rate_rad_s)
        dropped[DropReason.OUT_OF_RANGE] = int((finite & ~in_range).sum())
        t_ok = in_range & (t >= 0.0) & (t <= cfg.max_time_s)
        dropped[DropReason.ABSURD_TIME] = int((in_range & ~t_ok).sum())
        t, g, a = t[t_ok], g[t_ok], a[t_ok]

        newest = float(self._t[-1]) if len(self) else None
        clock_reset = False
        if newest is not None and t.shape[0]:
            ahead = t > newest + cfg.max_jump_s
            if ahead.any():
                self._pending_t = np.concatenate([self._pending_t, t[ahead]])
                self._pending_g = np.concatenate([self._pending_g, g[ahead]])
                self._pending_a = np.concatenate([self._pending_a, a[ahead]])
                t, g, a = t[~ahead], g[~ahead], a[~ahead]
                if self._pending_consistent() and (self._pending_t.shape[0] >= cfg.rebase_after):
                    t, g, a = self._pending_t, self._pending_g, self._pending_a
                    self.reset_clock()
                    clock_reset = True
                    newest = None
            if t.shape[0] and not clock_reset:
                # a sample on the old clock breaks a run of jump candidates: they were garbage
                dropped[DropReason.ABSURD_TIME] += int(self._pending_t.shape[0])
                self._pending_t, self._pending_g, self._pending_a = _empty(0), _empty(3), _empty(3)

        # arrival order: older than everything seen before it -> reordered (if not late)
        prev = newest if newest is not None else -np.inf
        running = np.maximum.accumulate(np.concatenate([[prev], t]))[:-1]
        out_of_order = t < running
        late = t <= self._watermark
        if newest is not None:
            late |= t < newest - cfg.retention_s
        dropped[DropReason.LATE] = int(late.sum())
        keep = ~late
        t, g, a, out_of_order = t[keep], g[keep], a[keep], out_of_order[keep]

        order = np.argsort(t, kind="stable")
        t, g, a, out_of_order = t[order], g[order], a[order], out_of_order[order]
        dup = np.zeros(t.shape[0], dtype=bool)
        if t.shape[0] > 1:
            dup[1:] = np.diff(t) <= cfg.duplicate_tol_s
        if len(self) and t.shape[0]:
            j = np.clip(np.searchsorted(self._t, t), 1, len(self) - 1) if len(self) > 1 else None
            if j is None:
                near = np.abs(t - self._t[0])
            else:
                near = np.minimum(np.abs(t - self._t[j - 1]), np.abs(t - self._t[j]))
            dup |= near <= cfg.duplicate_tol_s
        dropped[DropReason.DUPLICATE] = int(dup.sum())
        t, g, a, out_of_order = t[~dup], g[~dup], a[~dup], out_of_order[~dup]

        gaps = self._merge(t, g, a)
        accepted = int(t.shape[0])
        if len(self):
            self._prune_retention()
        return self._report(n, accepted, int(out_of_order.sum()), dropped, gaps, clock_reset)

    def _pending_consistent(self) -> bool:
        p = np.sort(self._pending_t)
        return bool(p.shape[0] < 2 or np.diff(p).max() <= self.cfg.max_gap_s)

    def _merge(self, t: F64, g: F64, a: F64) -> tuple[tuple[float, float], ...]:
        if t.shape[0] == 0:
            return ()
        all_t = np.concatenate([self._t, t])
        order = np.argsort(all_t, kind="stable")
        is_new = np.concatenate([np.zeros(len(self), bool), np.ones(t.shape[0], bool)])[order]
        self._t = all_t[order]
        self._g = np.concatenate([self._g, g])[order]
        self._a = np.concatenate([self._a, a])[order]
        gaps: list[tuple[float, float]] = []
        if self._t.shape[0] > 1:
            d = np.diff(self._t)
            idx = np.nonzero((d > self.cfg.max_gap_s) & (is_new[1:] | is_new[:-1]))[0]
            gaps = [(float(self._t[i]), float(self._t[i + 1])) for i in idx]
        self._gaps.extend(gaps)
        return tuple(gaps)

    def _prune_retention(self) -> None:
        self.prune(float(self._t[-1]) - self.cfg.retention_s)

    def _report(
        self,
        n: int,
        accepted: int,
        reordered: int,
        dropped: dict[DropReason, int],
        gaps: tuple[tuple[float, float], ...],
        clock_reset: bool,
    ) -> PushReport:
        c = self.counters
        c.received += n
        c.accepted += accepted
        c.reordered += reordered
        for k, v in dropped.items():
            c.dropped[k] += v
        c.gaps += len(gaps)
        return PushReport(n, accepted, reordered, dropped, gaps, clock_reset)

    # -- queries ---------------------------------------------------------------------

    def covers(self, lo: float, hi: float) -> bool:
        """Whether [lo, hi] lies within the samples held, without a gap > max_gap_s."""
        return self._segment(lo, hi) is not None

    def gyro_at(self, times: F64, lowpass_hz: float = 0.0) -> F64 | None:
        """(M, 3) gyro rate (rad/s, no bias removed) linearly interpolated at ``times``
        (M,) s, low-passed at ``lowpass_hz`` when it is > 0 (module docstring); None when
        the times are not covered."""
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        seg = None if times.shape[0] == 0 else self._segment(times.min(), times.max())
        if seg is None:
            return None
        if lowpass_hz <= 0.0:
            return np.stack([np.interp(times, self._t, self._g[:, k]) for k in range(3)], axis=1)
        i0, i1 = seg
        t, g = self._t[i0 : i1 + 1], self._lowpassed(i0, i1, lowpass_hz)
        return np.stack([np.interp(times, t, g[:, k]) for k in range(3)], axis=1)

    def accel_at(self, times: F64) -> F64 | None:
        """(M, 3) accelerometer (m/s^2, NaN where absent) at ``times``; None if not covered."""
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        if times.shape[0] == 0 or self._segment(float(times.min()), float(times.max())) is None:
            return None
        return np.stack([np.interp(times, self._t, self._a[:, k]) for k in range(3)], axis=1)

    def _segment(self, lo: float, hi: float) -> tuple[int, int] | None:
        """Indices (i0, i1) with t[i0] <= lo <= hi <= t[i1] and no gap in between."""
        if not (np.isfinite(lo) and np.isfinite(hi)) or len(self) < 2 or lo > hi:
            return None
        i0 = int(np.searchsorted(self._t, lo, side="right")) - 1
        i1 = int(np.searchsorted(self._t, hi, side="left"))
        if i0 < 0 or i1 >= len(self):
            return None
        if i1 <= i0:  # lo == hi on a sample: the interval that ends (or starts) there
            i0, i1 = (i0, i0 + 1) if i0 + 1 < len(self) else (i0 - 1, i0)
        if np.diff(self._t[i0 : i1 + 1]).max() > self.cfg.max_gap_s:
            return None
        return i0, i1

    def noise_variance(self, lo: float, hi: float) -> tuple[float, int] | None:
        """The gyro's white-noise density squared (rad^2/s, per axis) from the samples in
        [lo, hi], and how many differences it rests on; None with fewer than 8 in a run.

        The fourth difference of consecutive samples ``d4 = w_k - 4 w_k+1 + 6 w_k+2 - 4 w_k+3
        + w_k+4`` keeps a white noise of per-sample variance ``s^2`` at ``70 s^2`` and
        scales a sinusoid by ``(2 sin(pi f / f_s))^4`` (0.006 at 17.5 Hz and 400 Hz): the
        camera's motion drops out. The variance is the median of ``d4^2`` over
        chi-square(1)'s median (robust to spikes) over 70, and the density squared is
        ``s^2 / f_s`` with ``f_s`` from the median sample spacing; a difference never
        spans a gap."""
        seg = self._segment(lo, hi)
        if seg is None or seg[1] - seg[0] < 5:
            return None
        i0, i1 = seg
        t, g = self._t[i0 : i1 + 1], self._g[i0 : i1 + 1]
        dt = np.diff(t)
        step = float(np.median(dt))
        if not step > 0.0:
            return None
        d4 = g[:-4] - 4 * g[1:-3] + 6 * g[2:-2] - 4 * g[3:-1] + g[4:]
        # a difference over an uneven spacing mixes the motion in: only even runs count
        span = t[4:] - t[:-4]
        d4 = d4[np.abs(span - 4 * step) < 0.5 * step]
        if d4.shape[0] < 8:
            return None
        var = float(np.median(d4 * d4)) / CHI2_1_MEDIAN / 70.0
        return var * step, int(d4.size)

    def orientations(
        self, times: F64, bias: F64, t_ref: float, lowpass_hz: float = 0.0
    ) -> Rotation | None:
        """Gyro-frame rotations ``G[k] = R(t_ref)^-1 R(times[k])`` (M of them).

        ``R(t)`` is the gyro's orientation (gyro axes -> a fixed world frame); so ``G[k]``
        maps a gyro-frame vector at ``times[k]`` to the gyro frame at ``t_ref``.
        times: (M,) float64 s, gyro clock; bias: (3,) rad/s subtracted from every reading;
        t_ref: s, gyro clock; lowpass_hz: the rates' low-pass cutoff (0: none; module
        docstring). None when the span is not covered or crosses a gap.
        """
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        if times.shape[0] == 0:
            return None
        seg = self._segment(min(float(times.min()), t_ref), max(float(times.max()), t_ref))
        if seg is None:
            return None
        i0, i1 = seg
        # one neighbour on each side (when not across a gap) for the rate's derivative
        j0 = i0 - 1 if i0 > 0 and self._t[i0] - self._t[i0 - 1] <= self.cfg.max_gap_s else i0
        j1 = i1 + 1
        if j1 >= len(self) or self._t[j1] - self._t[i1] > self.cfg.max_gap_s:
            j1 = i1
        ts_ext = self._t[j0 : j1 + 1]
        g_ext = self._g[j0 : j1 + 1] if lowpass_hz <= 0.0 else self._lowpassed(j0, j1, lowpass_hz)
        w_ext = g_ext - np.asarray(bias, dtype=np.float64).reshape(1, 3)
        if self.cfg.cubic:
            dw_ext = np.asarray(np.gradient(w_ext, ts_ext, axis=0), dtype=np.float64)
        else:
            dw_ext = np.zeros_like(w_ext)
        a, b = i0 - j0, i1 - j0 + 1
        ts, w, dw = ts_ext[a:b], w_ext[a:b], dw_ext[a:b]
        prefix = _prefix_orientations(ts, w, dw)
        q = np.concatenate([times, [t_ref]])
        r = _interpolate(ts, w, dw, prefix, q)
        ref_inv = r[-1] * np.array([-1.0, -1.0, -1.0, 1.0])  # a unit quaternion's conjugate
        return Rotation.from_quat(_quat_mul(ref_inv, r[:-1]))

    def _lowpassed(self, j0: int, j1: int, cutoff_hz: float) -> F64:
        """(j1 - j0 + 1, 3) the rates of samples j0..j1 low-passed (module docstring); as
        read when the cutoff is not below 0.45 x the samples' rate (nothing to remove)."""
        t = self._t
        rate = 1.0 / float(np.median(np.diff(t[j0 : j1 + 1])))
        taps = _lowpass_taps(float(cutoff_hz), round(rate))
        if taps is None:
            return self._g[j0 : j1 + 1]
        half = taps.shape[0] // 2
        lo, hi = max(0, j0 - half), min(len(self) - 1, j1 + half)
        gaps = np.flatnonzero(np.diff(t[lo : hi + 1]) > self.cfg.max_gap_s) + lo  # k: k -> k+1
        before, after = gaps[gaps < j0], gaps[gaps >= j1]
        lo = int(before[-1]) + 1 if before.shape[0] else lo
        hi = int(after[0]) if after.shape[0] else hi
        block = self._g[lo : hi + 1]
        n = block.shape[0]
        weight = np.convolve(np.ones(n), taps)[half : half + n]
        out = np.stack(
            [np.convolve(block[:, k], taps)[half : half + n] / weight for k in range(3)], axis=1
        )
        return np.asarray(out[j0 - lo : j1 - lo + 1], dtype=np.float64)

    def rotation_between(self, t0: float, t1: float, bias: F64) -> Rotation | None:
        """``R(t0)^-1 R(t1)``: gyro frame at t1 -> gyro frame at t0 (None if not covered)."""
        g = self.orientations(np.array([t1]), bias, t0)
        return None if g is None else g[0]


def lowpass_reach_s(cutoff_hz: float) -> float:
    """How far (s) on either side of a sample its low-passed rate reads (0: no filter)."""
    return 0.5 * LOWPASS_CYCLES / cutoff_hz if cutoff_hz > 0.0 else 0.0


@lru_cache(maxsize=16)
def _lowpass_taps(cutoff_hz: float, rate_hz: float) -> F64 | None:
    """The low-pass's taps (odd, symmetric, unit DC gain) at a sample rate; None when the
    cutoff is not below 0.45 x the rate."""
    if rate_hz <= 0.0 or cutoff_hz >= 0.45 * rate_hz:
        return None
    half = max(1, round(lowpass_reach_s(cutoff_hz) * rate_hz))
    taps = np.asarray(firwin(2 * half + 1, cutoff_hz, fs=rate_hz), dtype=np.float64)
    taps.setflags(write=False)
    return taps


def _hermite(w0: F64, w1: F64, d0: F64, d1: F64, h: F64, u: F64) -> tuple[F64, F64]:
    """Integral over [0, u h] (K, 3) and value at u h (K, 3) of the cubic Hermite with values
    w0, w1 and derivatives d0, d1 at 0 and h (K,); u (K,) in [0, 1]."""
    hh, uu = h[:, None], u[:, None]
    u2, u3, u4 = uu**2, uu**3, uu**4
    integral = hh * (
        (u4 / 2 - u3 + uu) * w0
        + (u4 / 4 - 2 * u3 / 3 + u2 / 2) * hh * d0
        + (-u4 / 2 + u3) * w1
        + (u4 / 4 - u3 / 3) * hh * d1
    )
    value = (
        (2 * u3 - 3 * u2 + 1) * w0
        + (u3 - 2 * u2 + uu) * hh * d0
        + (-2 * u3 + 3 * u2) * w1
        + (u3 - u2) * hh * d1
    )
    return np.asarray(integral, np.float64), np.asarray(value, np.float64)


def _step_rotvec(w0: F64, w_end: F64, integral: F64, s: F64) -> F64:
    """Rotation vector of a step of length s (K,): the rate's integral plus the coning term
    ``s^2 / 12 (w0 x w_end)`` of the two-term Magnus series."""
    ss = s[:, None]
    return np.asarray(integral + (ss * ss / 12.0) * np.cross(w0, w_end), np.float64)


def _prefix_orientations(ts: F64, w: F64, dw: F64) -> F64:
    """R(t_k) relative to R(t_0) for every sample k, (n, 4) quaternions (scalar last), by a
    log-depth scan of the increments."""
    h = np.diff(ts)
    integral, _ = _hermite(w[:-1], w[1:], dw[:-1], dw[1:], h, np.ones_like(h))
    inc = Rotation.from_rotvec(_step_rotvec(w[:-1], w[1:], integral, h)).as_quat()
    p = np.concatenate([[[0.0, 0.0, 0.0, 1.0]], inc])
    s = 1
    n = p.shape[0]
    while s < n:  # Hillis-Steele scan: p[j] <- p[j - s] p[j]
        p = np.concatenate([p[:s], _quat_mul(p[: n - s], p[s:])])
        s *= 2
    return p


def _interpolate(ts: F64, w: F64, dw: F64, prefix: F64, q: F64) -> F64:
    """Orientation at query times q (relative to R(t_0)), (len(q), 4) quaternions: the
    prefix times a partial step."""
    k = np.clip(np.searchsorted(ts, q, side="right") - 1, 0, ts.shape[0] - 2)
    h = ts[k + 1] - ts[k]
    s = q - ts[k]
    integral, w_s = _hermite(w[k], w[k + 1], dw[k], dw[k + 1], h, s / h)
    step = Rotation.from_rotvec(_step_rotvec(w[k], w_s, integral, s)).as_quat()
    return _quat_mul(prefix[k], step)


def _quat_mul(p: F64, q: F64) -> F64:
    """Products ``p q`` of unit quaternions (..., 4), scalar last, broadcast: scipy's
    ``Rotation`` p * q (q first, then p), without a Rotation object per step of the scan
    (the calibration integrates two spans of samples per update, and the frame path one
    per frame: ``tests/gyro/test_imu.py`` checks it against scipy)."""
    px, py, pz, pw = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qx, qy, qz, qw = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
            pw * qw - px * qx - py * qy - pz * qz,
        ],
        axis=-1,
    )


def _coerce(batch: object) -> tuple[F64, F64, F64] | None:
    """The batch as (t (N,), gyro (N, 3), accel (N, 3) with NaN when absent), or None."""
    try:
        t = np.asarray(getattr(batch, "t", None), dtype=np.float64).reshape(-1)
        g = np.asarray(getattr(batch, "gyro", None), dtype=np.float64)
        acc = getattr(batch, "accel", None)
        if g.ndim != 2 or g.shape[1] != 3 or g.shape[0] != t.shape[0]:
            return None
        if acc is None:
            a = np.full_like(g, np.nan)
        else:
            a = np.asarray(acc, dtype=np.float64)
            if a.shape != g.shape:
                a = np.full_like(g, np.nan)
        return t, g, a
    except (TypeError, ValueError):
        return None


def _guess_len(batch: object) -> int:
    try:
        return int(np.asarray(getattr(batch, "t", ()), dtype=object).reshape(-1).shape[0])
    except (TypeError, ValueError):
        return 0
