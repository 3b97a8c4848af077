"""Feature-centric re-weighting of an optimised path (Section V.B, Eq. 5).

    T~_t = (1 - W~) sum_{t' in w_t} G(|S_t' - S_t|) T^_t' / sum G(|S_t' - S_t|)
         +      W~  sum_{t' in w_t} G(|T^_t' - T^_t|) S_t' / sum G(|T^_t' - T^_t|)

S the original signal, T^ the IMF-ratio optimum, w_t the ``window`` frames around t (the
window is centred and cut at the clip's ends), G a Gaussian of standard deviation
``sigma`` on the *value* difference. Where the path moves slowly against sigma, both terms
average over the whole window (smooth); where it moves fast (a pan, a scene change), only
frames with nearby values weigh, so the result follows the original's trend and its turning
points ("extreme points") instead of cutting across them (less cropping).

Literally, the first term's Gaussian compares the *original* values S, which carry the
jitter: during any motion faster than about sigma per few frames the weights then follow
the jitter, the weighted mean time shifts with it and T~ copies S's jitter back (measured on
the real meshflow clip, 120 frames: Liu stability 0.987 without Eq. 5, 0.274 with it). By
default both Gaussians therefore compare the optimised path T^ (smooth weights; the
adaptation to fast motion is the same); ``literal=True`` gives the formula as printed.
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray

from service.arrays import F64

Signal = F64


def _windows(x: Signal, half: int) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """(N, 2 half + 1) values of x around each t, and which of them exist."""
    n = x.shape[0]
    pad = np.concatenate([np.zeros(half), x, np.zeros(half)])
    ok = np.concatenate([np.zeros(half, bool), np.ones(n, bool), np.zeros(half, bool)])
    return sliding_window_view(pad, 2 * half + 1), sliding_window_view(ok, 2 * half + 1)


def feature_centric(
    original: Signal,
    optimised: Signal,
    window: int,
    sigma: float,
    weight: float,
    literal: bool = False,
) -> Signal:
    """Eq. 5 for one signal. original, optimised: (N,), in units where ``sigma`` applies.

    window: frames in w_t (t itself and window // 2 on each side). weight: W~ in [0, 1].
    literal: the first Gaussian compares S as printed (see the module docstring).
    Returns (N,) float64.
    """
    s = np.asarray(original, dtype=np.float64)
    t_hat = np.asarray(optimised, dtype=np.float64)
    if s.shape[0] == 0:
        return t_hat.copy()
    half = max(1, window // 2)
    sw, ok = _windows(s, half)
    tw, _ = _windows(t_hat, half)
    inv = -0.5 / (sigma * sigma)
    g2 = np.exp(inv * (tw - t_hat[:, None]) ** 2) * ok
    g1 = np.exp(inv * (sw - s[:, None]) ** 2) * ok if literal else g2
    first = (g1 * tw).sum(axis=1) / g1.sum(axis=1)  # g1 > 0 at t itself
    second = (g2 * sw).sum(axis=1) / g2.sum(axis=1)
    return np.asarray((1.0 - weight) * first + weight * second, dtype=np.float64)
