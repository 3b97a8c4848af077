"""Stability score, cropping ratio and distortion of Liu et al. 2013 (Bundled Camera Paths).

Definitions and pitfalls are written down in ``service/evaluation/METRICS.md``.
All homographies are (3, 3) float64.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from service.arrays import Matrix
from service.evaluation.geometry import affine_singular_values, decompose

#: components 2..6 of the spectrum, counting DC as the 1st (indices 1..5)
LOW_BAND = slice(1, 6)


def low_frequency_share(signal: NDArray[np.float64]) -> float:
    """Energy of spectrum components 2..6 (DC = 1st) over all components but DC.

    signal: (N,) float64, one motion parameter per frame. Only the non-negative half of
    the spectrum (indices 1..N//2) is used; the other half mirrors it for a real signal.
    Returns NaN for N < 12 (too few components); 1.0 for a signal with no energy beyond DC
    (constant motion: nothing shakes).
    """
    n = signal.shape[0]
    if n < 12:
        return float("nan")
    energy = np.abs(np.fft.rfft(signal)) ** 2  # indices 0..N//2
    total = float(energy[1:].sum())
    if total <= 1e-18:
        return 1.0
    return float(energy[LOW_BAND].sum() / total)


def stability_components(interframe: Sequence[Matrix]) -> tuple[float, float]:
    """(translation, rotation) stability of an output video's inter-frame motion.

    interframe: the N-1 homographies mapping output frame i-1 to output frame i.
    Translation: tx and ty are two signals; their spectra are summed before the ratio
    (taking the magnitude sqrt(tx^2 + ty^2) would rectify the signal and move its energy
    to other frequencies). Rotation: ``atan2(h10, h00)`` in radians.
    """
    if len(interframe) < 12:
        return float("nan"), float("nan")
    sims = [decompose(h) for h in interframe]
    tx = np.array([s.tx for s in sims])
    ty = np.array([s.ty for s in sims])
    ang = np.array([s.angle for s in sims])

    def energy(sig: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(np.abs(np.fft.rfft(sig)) ** 2, dtype=np.float64)

    et = energy(tx) + energy(ty)
    total_t = float(et[1:].sum())
    trans = 1.0 if total_t <= 1e-18 else float(et[LOW_BAND].sum() / total_t)
    rot = low_frequency_share(ang)
    return trans, rot


def stability_score(interframe: Sequence[Matrix]) -> float:
    """Liu et al.'s stability: the smaller of the translation and rotation shares."""
    t, r = stability_components(interframe)
    return float(min(t, r))


def cropping_ratio(input_to_output: Sequence[Matrix]) -> float:
    """Mean over frames of 1 / scale of the input -> output homography (linear).

    1.0: the output shows the input at its own scale (no zoom-in crop); 0.9: a 10 % zoom.
    Black borders are not counted by this definition: see the valid-area ratio.
    """
    if not input_to_output:
        return float("nan")
    return float(np.mean([1.0 / decompose(h).scale for h in input_to_output]))


def distortion(input_to_output: Sequence[Matrix]) -> float:
    """Worst (lowest) over frames of sigma_min / sigma_max of the affine part. 1.0 = none."""
    if not input_to_output:
        return float("nan")
    ratios = []
    for h in input_to_output:
        smax, smin = affine_singular_values(h)
        ratios.append(smin / smax if smax > 0 else 0.0)
    return float(np.min(ratios))
