"""Photometric effects: slow illumination swings, moving cloud shadows, exposure steps,
occluders near the lens, blank frames, and low-light sensor noise.

All are drawn from the clip's seed at construction (vectorised over frames) and evaluated
per frame as pure functions of the frame index.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import map_coordinates

from service.arrays import F32, F64, U8

BLANK_KINDS = ("black", "white", "grey", "noise")


def illumination_swing(rng: np.random.Generator, t: F64, swing: float, period_s: float) -> F64:
    """(n,) gain at times t: ``1 + swing * (u(t) - 1/2)`` with ``u`` a sum of three slow
    sinusoids (periods ``period_s`` .. 4 x that) rescaled to span [0, 1] over the clip,
    so the gain's peak-to-peak range is exactly ``swing`` (when the clip is long enough
    to see a swing)."""
    periods = rng.uniform(period_s, 4.0 * period_s, 3)
    phases = rng.uniform(0.0, 2.0 * math.pi, 3)
    weights = rng.uniform(0.5, 1.0, 3)
    u = (weights[None] * np.sin(2.0 * math.pi * t[:, None] / periods[None] + phases)).sum(1)
    span = float(u.max() - u.min()) if len(u) > 1 else 0.0
    u = (u - u.min()) / span if span > 0.0 else np.full_like(u, 0.5)
    return np.asarray(1.0 + swing * (u - 0.5), dtype=np.float64)


def exposure_steps(
    rng: np.random.Generator, t: F64, count: int, size: float, recover_s: float
) -> F64:
    """(n,) gain: ``count`` sudden steps of relative size up to ``size`` (random sign), each
    relaxing back exponentially with time constant ``recover_s`` (0: the step stays)."""
    gain = np.ones_like(t)
    if count == 0 or len(t) < 2:
        return gain
    duration = float(t[-1])
    slots = np.linspace(0.1, 0.9, count + 1)
    starts = np.sort(rng.uniform(slots[:-1], slots[1:]) * duration)
    for t0 in starts:
        s = size * rng.uniform(0.5, 1.0) * rng.choice([-1.0, 1.0])
        after = t >= t0
        decay = np.exp(-(t - t0) / recover_s) if recover_s > 0.0 else np.ones_like(t)
        gain *= np.where(after, 1.0 + s * decay, 1.0)
    return gain


@dataclass(frozen=True)
class CloudShadows:
    """Soft cloud shadows: a periodic random field on the ground (period ``period_m``),
    drifting with ``velocity`` (m/s); shadowed ground is darker by up to ``depth``."""

    field: F32  # (g, g) in [0, 1]: 1 = full shadow
    period_m: float
    velocity: F64  # (2,) m/s
    depth: float

    @classmethod
    def draw(
        cls,
        rng: np.random.Generator,
        depth: float,
        cover: float,
        scale_m: float,
        speed_mps: float,
    ) -> CloudShadows:
        g = 128
        period = 8.0 * scale_m
        white = rng.standard_normal((g, g))
        fy = np.fft.fftfreq(g)[:, None] * g / period  # cycles per metre
        fx = np.fft.fftfreq(g)[None, :] * g / period
        spectrum = np.exp(-((fx**2 + fy**2) * (scale_m**2)) * 2.0)
        smooth = np.real(np.fft.ifft2(np.fft.fft2(white) * spectrum))
        smooth = (smooth - smooth.mean()) / (smooth.std() + 1e-12)
        thr = float(np.quantile(smooth, 1.0 - cover))
        soft = np.clip((smooth - thr) / 0.6 + 0.5, 0.0, 1.0)
        soft = soft * soft * (3.0 - 2.0 * soft)
        ang = rng.uniform(0.0, 2.0 * math.pi)
        vel = speed_mps * np.array([math.cos(ang), math.sin(ang)])
        return cls(soft.astype(np.float32), period, vel, depth)

    def gain(self, xy: NDArray[np.floating], t: float) -> F64:
        """(...,) multiplicative gain at ground points xy (..., 2) m and time t s."""
        g = self.field.shape[0]
        p = (np.asarray(xy, dtype=np.float64) - self.velocity * t) / self.period_m * g
        coords = np.stack([p[..., 1].ravel(), p[..., 0].ravel()])
        shade = map_coordinates(self.field, coords, order=1, mode="grid-wrap")
        return np.asarray(1.0 - self.depth * shade.reshape(p.shape[:-1]), dtype=np.float64)


def runs(
    rng: np.random.Generator, n: int, total: int, n_runs: int, max_len: int | None = None
) -> NDArray[np.int64]:
    """(n,) run index per frame (-1 = none): ``total`` frames split into ``n_runs`` runs
    at random places in frames [5%, 95%) of the clip, never frame 0, never overlapping."""
    out = np.full(n, -1, dtype=np.int64)
    if total <= 0 or n_runs <= 0 or n < 4:
        return out
    n_runs = min(n_runs, total)
    cuts = np.zeros(0, dtype=np.int64)
    if n_runs > 1:
        cuts = np.sort(rng.choice(np.arange(1, total), n_runs - 1, replace=False))
    lengths = np.diff(np.concatenate([[0], cuts, [total]]))
    if max_len is not None:
        lengths = np.minimum(lengths, max_len)
    lo, hi = max(1, int(0.05 * n)), int(0.95 * n)
    slots = np.linspace(lo, hi, n_runs + 1).astype(np.int64)
    for k, length in enumerate(lengths):
        room = max(int(slots[k + 1] - slots[k] - length), 0)
        start = int(slots[k]) + int(rng.integers(0, room + 1))
        stop = min(start + int(length), int(slots[k + 1]), n)
        out[start:stop] = k
    return out


@dataclass(frozen=True)
class Occluder:
    """A large defocused object near the lens for one run of frames: an ellipse of
    ``axes`` (fraction of the frame width) crossing the view from ``start`` to ``stop``
    (fractions of the frame size), ``colour`` BGR, ``blur`` sigma (fraction of width)."""

    start: F64
    stop: F64
    axes: F64
    angle_deg: float
    colour: tuple[float, float, float]
    blur: float

    @classmethod
    def draw(cls, rng: np.random.Generator, cover: float, aspect: float) -> Occluder:
        side = rng.integers(4)
        centre_in = rng.uniform(0.3, 0.7)
        edges = [(0.0, centre_in), (1.0, centre_in), (centre_in, 0.0), (centre_in, 1.0)]
        start = np.array(edges[side])
        stop = np.array([rng.uniform(0.3, 0.7), rng.uniform(0.3, 0.7)])
        a = math.sqrt(cover * aspect / math.pi) * rng.uniform(1.0, 1.6)  # semi-axis (width units)
        axes = np.array([a, a * rng.uniform(0.3, 0.8)])
        shade = float(rng.uniform(15.0, 70.0))
        colour = (shade, shade * rng.uniform(0.9, 1.1), shade * rng.uniform(0.9, 1.2))
        return cls(start, stop, axes, float(rng.uniform(0, 180)), colour, rng.uniform(0.02, 0.05))

    def alpha(self, progress: float, width: int, height: int) -> F32:
        """(H, W) float32 opacity in [0, 1] at ``progress`` in [0, 1] through the run."""
        s = 8  # drawn at 1/8 resolution: the object is defocused anyway
        w, h = max(width // s, 4), max(height // s, 4)
        c = self.start + (self.stop - self.start) * progress
        small = np.zeros((h, w), np.float32)
        centre = (int(c[0] * w * 16), int(c[1] * h * 16))
        axes = (int(self.axes[0] * w * 16), int(self.axes[1] * w * 16))
        cv2.ellipse(small, centre, axes, self.angle_deg, 0, 360, 1.0, -1, cv2.LINE_AA, 4)
        sigma = self.blur * w
        small = np.asarray(cv2.GaussianBlur(small, (0, 0), sigma), dtype=np.float32)
        return np.asarray(
            cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR), np.float32
        )


def blank_frame(kind: str, height: int, width: int, seed: tuple[int, ...]) -> U8:
    """(H, W, 3) uint8 BGR blank of a kind in ``BLANK_KINDS`` (noise: seeded by ``seed``)."""
    if kind == "black":
        return np.zeros((height, width, 3), np.uint8)
    if kind == "white":
        return np.full((height, width, 3), 255, np.uint8)
    if kind == "grey":
        return np.full((height, width, 3), 128, np.uint8)
    rng = np.random.default_rng(list(seed))
    return rng.integers(0, 256, (height, width, 3), dtype=np.uint8)


def shot_noise_lut(read_noise: float, shot_noise: float) -> F32:
    """(256,) float32 noise std (DN) per signal level: ``sqrt(read^2 + shot^2 s / 128)``."""
    s = np.arange(256, dtype=np.float64)
    return np.sqrt(read_noise**2 + shot_noise**2 * s / 128.0).astype(np.float32)


class FrameNoise:
    """Sensor noise drawn afresh for every frame, as a sensor's is: an (h, w, 3) int8
    field of ``scale`` x a standard Gaussian, a pure function of the frame index.

    Each frame's field comes from its own counter-based stream (PCG64 keyed by the clip's
    draw and the index: random access, any order), 8 random bits a sample mapped through
    the 256 equiprobable quantiles of the Gaussian (unit variance, tails cut at 2.9
    sigma), then rounded to whole DN: 3 ms at 1280x720 where numpy's Gaussian takes 29.
    Fields cropped from a few precomputed banks at random offsets (the earlier way) made
    the noise of two frames a shifted copy of each other: KLT tracked the noise of
    texture-poor ground as if it were the ground, which a real sensor never allows.
    """

    def __init__(self, rng: np.random.Generator, scale: float) -> None:
        self._key = int(rng.integers(0, 2**63))
        z = np.array([NormalDist().inv_cdf((k + 0.5) / 256.0) for k in range(256)])
        z /= z.std()
        self._lut: NDArray[np.int8] = np.clip(np.rint(z * scale), -127, 127).astype(np.int8)

    def field(self, i: int, height: int, width: int) -> NDArray[np.int8]:
        """Frame ``i``'s noise, (height, width, 3) int8."""
        n = height * width * 3
        raw = np.random.PCG64([self._key, i]).random_raw(-(-n // 8)).view(np.uint8)[:n]
        out = cv2.LUT(raw.reshape(height, width * 3), self._lut)
        return np.asarray(out, dtype=np.int8).reshape(height, width, 3)
