"""Registration error against ground truth (synthetic clips), full-resolution px.

The error of an applied warp ``W_i`` (input px -> output px) against the true homography
``H_i`` (frame i px -> reference px) is measured on a grid of cell centres of the frame
(:func:`grid_points`), and summarised into mean, percentiles, slow drift and fast jitter
(:func:`summarize_registration`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from service.arrays import F64
from service.engine.warps import apply_matrix


def grid_points(width: int, height: int, nx: int = 16, ny: int = 9) -> F64:
    """(nx * ny, 2) float64 cell centres of an nx x ny grid over a (width, height) frame:
    ``x_k = (k + 0.5) * width / nx - 0.5`` (px, OpenCV pixel-centre convention), same in y."""
    xs = (np.arange(nx) + 0.5) * width / nx - 0.5
    ys = (np.arange(ny) + 0.5) * height / ny - 0.5
    gx, gy = np.meshgrid(xs, ys)
    return np.column_stack([gx.ravel(), gy.ravel()])


def registration_error_vectors(
    warps: Sequence[F64] | F64,
    truths: Sequence[F64] | F64,
    size: tuple[int, int],
    nx: int = 16,
    ny: int = 9,
) -> F64:
    """Error vectors ``e_i(p) = W_i(p) - H_i(p)``, (n, nx * ny, 2) float64, full-res px.

    warps: n applied warps (3, 3), input px -> output px; truths: n true homographies (3, 3),
    frame-i px -> reference px; size: (W, H) of the frames; p runs over :func:`grid_points`."""
    w = np.asarray(warps, dtype=np.float64).reshape(-1, 3, 3)
    h = np.asarray(truths, dtype=np.float64).reshape(-1, 3, 3)
    if w.shape != h.shape:
        raise ValueError(f"{len(w)} warps but {len(h)} ground-truth homographies")
    pts = grid_points(size[0], size[1], nx, ny)
    return np.asarray(apply_matrix(w, pts) - apply_matrix(h, pts))


@dataclass(frozen=True)
class RegistrationSummary:
    """Registration error against ground truth, full-resolution px (see
    :func:`registration_error` for the exact definitions). ``per_frame``: (n,) float64."""

    n_frames: int
    mean_px: float
    p95_px: float
    max_px: float
    drift_px_per_min: float
    jitter_rms_px: float
    slow_start_px: float
    slow_end_px: float
    window_s: float
    per_frame: F64 = field(repr=False, compare=False)


def _centred_mean(x: F64, half: int) -> F64:
    """Centred moving average over ``2 * half + 1`` samples along axis 0. Near the ends the
    window shrinks *symmetrically* (half-width ``min(half, i, n - 1 - i)``), so it stays
    centred and a linear trend passes through unchanged."""
    n = len(x)
    c = np.concatenate([np.zeros((1, *x.shape[1:])), np.cumsum(x, axis=0)], axis=0)
    i = np.arange(n)
    hw = np.minimum(np.minimum(i, n - 1 - i), half)
    lo = i - hw
    hi = i + hw + 1
    counts = (hi - lo).reshape(-1, *([1] * (x.ndim - 1)))
    return np.asarray((c[hi] - c[lo]) / counts, dtype=np.float64)


def summarize_registration(errors: F64, fps: float, window_s: float = 2.0) -> RegistrationSummary:
    """Summary of error vectors ``errors`` (n, g, 2) (from :func:`registration_error_vectors`).

    Definitions (n frames, g grid points, i = frame index, t_i = i / fps):

    - per-frame error ``E_i = mean_p |e_i(p)|``; ``mean_px``, ``p95_px``, ``max_px`` are the
      mean, 95th percentile (linear interpolation) and maximum of ``E_i`` over all frames.
    - slow component ``s_i(p)``: the error *vector* field averaged over a centred window of
      ``2 * (round(window_s * fps) // 2) + 1`` frames (shrinking symmetrically at the clip
      ends, so it stays centred);
      slow magnitude ``S_i = mean_p |s_i(p)|``.
    - ``drift_px_per_min``: slope of the least-squares line fitted to ``S_i`` against
      ``t_i`` in minutes (0 for fewer than 2 frames).
    - fast component ``f_i(p) = e_i(p) - s_i(p)``; ``jitter_rms_px = sqrt(mean_{i,p} |f_i(p)|^2)``.
    - ``slow_start_px`` / ``slow_end_px``: ``S_i`` averaged over the first / last window.
    """
    e = np.asarray(errors, dtype=np.float64)
    if e.ndim != 3 or e.shape[2] != 2 or len(e) == 0:
        raise ValueError("errors must be (n >= 1, g, 2)")
    if fps <= 0.0 or window_s <= 0.0:
        raise ValueError("fps and window_s must be > 0")
    n = len(e)
    per_frame = np.linalg.norm(e, axis=2).mean(axis=1)
    win = max(round(window_s * fps), 1)
    half = win // 2
    slow = _centred_mean(e, half)
    slow_mag = np.linalg.norm(slow, axis=2).mean(axis=1)
    fast = e - slow
    jitter = float(np.sqrt(np.mean(np.sum(fast * fast, axis=2))))
    if n >= 2:
        t_min = np.arange(n) / fps / 60.0
        drift = float(np.polyfit(t_min, slow_mag, 1)[0])
    else:
        drift = 0.0
    edge = min(2 * half + 1, n)
    return RegistrationSummary(
        n_frames=n,
        mean_px=float(per_frame.mean()),
        p95_px=float(np.percentile(per_frame, 95)),
        max_px=float(per_frame.max()),
        drift_px_per_min=drift,
        jitter_rms_px=jitter,
        slow_start_px=float(slow_mag[:edge].mean()),
        slow_end_px=float(slow_mag[-edge:].mean()),
        window_s=window_s,
        per_frame=per_frame,
    )


def registration_error(
    warps: Sequence[F64] | F64,
    truths: Sequence[F64] | F64,
    size: tuple[int, int],
    fps: float,
    *,
    window_s: float = 2.0,
    nx: int = 16,
    ny: int = 9,
) -> RegistrationSummary:
    """Registration error of applied warps against ground truth, in full-res px.

    warps: n (3, 3) applied warps (input px -> output px); truths: n (3, 3) true homographies
    (frame i px -> reference px, e.g. ``SyntheticClip.homography(i)``); size: (W, H) px;
    fps: frames/s (for the drift slope in px/min). Error vectors on an nx x ny grid of cell
    centres (:func:`registration_error_vectors`), summarised by :func:`summarize_registration`.
    """
    errors = registration_error_vectors(warps, truths, size, nx, ny)
    return summarize_registration(errors, fps, window_s)
