"""Empirical mode decomposition of a motion signal and the IMF-ratio optimisation (Eq. 3-4).

EMD comes from PyEMD (the ``EMD-signal`` package). Eq. 4,

    min_alpha ||D1 X||_1 + ||D2 X||_1 + ||D3 X||_1 + W ||X - S||_1,   X = F alpha,

(``F`` the (N, K) matrix of IMFs with the residue as the last column, ``Dk`` the k-th
forward difference) is a least-absolute-deviations problem ``min ||A alpha - b||_1`` with
``A = [D1 F; D2 F; D3 F; W F]`` and ``b = [0; 0; 0; W S]``. Its LP dual

    max_y b^T y   subject to   A^T y = 0,  -1 <= y <= 1

has only K equality constraints (one per IMF) and box bounds, which HiGHS solves in a few
milliseconds even for long clips; alpha is read off the multipliers of the equality
constraints, and the duality gap ``primal(alpha) - dual`` certifies the optimum.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linprog

from service.arrays import F64
from service.emd.config import SignalConfig
from service.emd.results import SignalFit

Signal = F64  # (N,) one motion parameter per frame

#: EMD needs a handful of samples to find extrema; shorter signals are their own residue
_MIN_EMD_SAMPLES = 8


def decompose(signal: Signal, cfg: SignalConfig) -> NDArray[np.float64]:
    """IMFs of ``signal`` and its residue: (K, N), IMF 1 (highest frequency) first, the
    residue last (the paper's ``f_{N+1} = r_N``). ``sum(axis=0)`` is the signal."""
    s = np.asarray(signal, dtype=np.float64)
    n = s.shape[0]
    if n < _MIN_EMD_SAMPLES or float(np.ptp(s)) < 1e-12:
        return s[None].copy()
    # imported here: PyEMD's package imports matplotlib's pylab (0.7 s), which a service
    # that never runs an EMD job should not pay at start-up
    from PyEMD import EMD

    emd = EMD(MAX_ITERATION=cfg.max_sifting)
    emd.emd(s, np.arange(n, dtype=np.float64), max_imf=cfg.max_imfs)
    imfs, residue = emd.get_imfs_and_residue()
    rows = [np.asarray(r, dtype=np.float64) for r in np.atleast_2d(imfs) if r.size == n]
    rows.append(np.asarray(residue, dtype=np.float64).reshape(n))
    return np.stack(rows, axis=0)


def lad_system(imfs: NDArray[np.float64], signal: Signal, fidelity: float) -> tuple[
    NDArray[np.float64], NDArray[np.float64]
]:  # fmt: skip
    """(A, b) of Eq. 4 as ``||A alpha - b||_1``. imfs: (K, N); A: (4N - 6, K)."""
    f = imfs.T
    blocks = [np.diff(f, n=k, axis=0) for k in (1, 2, 3) if f.shape[0] > k]
    a = np.vstack([*blocks, fidelity * f])
    zeros = sum(b.shape[0] for b in blocks)
    b = np.concatenate([np.zeros(zeros), fidelity * signal])
    return a, b


def objective(imfs: NDArray[np.float64], signal: Signal, alphas: Signal, fidelity: float) -> float:
    """Eq. 4 at ``alphas`` (the sum of the four L1 norms)."""
    a, b = lad_system(imfs, signal, fidelity)
    return float(np.abs(a @ alphas - b).sum())


def optimise_ratios(imfs: NDArray[np.float64], signal: Signal, fidelity: float) -> SignalFit:
    """The IMF ratios alpha minimising Eq. 4, by HiGHS on the LP dual (module docstring).

    imfs: (K, N) from :func:`decompose`; signal: (N,). A problem HiGHS cannot solve
    (never seen) falls back to alpha = 1 (the original signal), with ``gap = inf``.
    """
    k = imfs.shape[0]
    a, b = lad_system(imfs, signal, fidelity)
    if a.shape[0] == 0 or (not np.any(b) and not np.any(a)):
        return SignalFit(np.ones(k), 0.0, 0.0)
    res = linprog(-b, A_eq=a.T, b_eq=np.zeros(k), bounds=(-1.0, 1.0), method="highs")
    if res.status != 0 or res.eqlin is None:
        ones = np.ones(k)
        return SignalFit(ones, objective(imfs, signal, ones, fidelity), float("inf"))
    dual = -float(res.fun)
    marg = np.asarray(res.eqlin.marginals, dtype=np.float64)
    # the multipliers' sign depends on the solver's convention: keep the better one
    cands = [marg, -marg]
    objs = [float(np.abs(a @ c - b).sum()) for c in cands]
    best = int(np.argmin(objs))
    return SignalFit(cands[best], objs[best], objs[best] - dual)


def segment_bounds(n: int, length: int, overlap: int) -> list[tuple[int, int]]:
    """[start, end) of the LP segments of an n-frame signal: ``length`` frames each,
    consecutive ones sharing ``overlap`` frames; one segment when n <= length."""
    if n <= length:
        return [(0, n)]
    step = max(1, length - overlap)
    out: list[tuple[int, int]] = []
    start = 0
    while True:
        end = min(n, start + length)
        out.append((start, end))
        if end == n:
            return out
        start += step


def _ramp(n: int, start: int, end: int, fade_in: int, fade_out: int) -> NDArray[np.float64]:
    """Weight of one segment over the whole signal: linear fades, 0 outside."""
    w = np.zeros(n)
    w[start:end] = 1.0
    if fade_in:
        w[start : start + fade_in] = (np.arange(fade_in) + 0.5) / fade_in
    if fade_out:
        w[end - fade_out : end] = np.minimum(
            w[end - fade_out : end], (np.arange(fade_out)[::-1] + 0.5) / fade_out
        )
    return w


def smooth_signal(signal: Signal, cfg: SignalConfig) -> tuple[Signal, SignalFit]:
    """T^ = sum_k alpha_k f_k with the alphas of Eq. 4; returns (T^ (N,), the fit).

    A signal longer than ``cfg.lp_segment`` is decomposed whole, but its ratios are
    optimised per segment and cross-faded over the overlaps: ``T^_t = sum_k alpha_k(t)
    f_k(t)``, alpha(t) piecewise constant with linear transitions.
    """
    imfs = decompose(signal, cfg)
    n = signal.shape[0]
    bounds = segment_bounds(n, cfg.lp_segment, cfg.lp_overlap)
    if len(bounds) == 1:
        fit = optimise_ratios(imfs, signal, cfg.fidelity)
        return np.asarray(fit.alphas @ imfs, dtype=np.float64), fit
    k = imfs.shape[0]
    acc = np.zeros((n, k))
    wsum = np.zeros(n)
    objective, gap, mean = 0.0, 0.0, np.zeros(k)
    for i, (s, e) in enumerate(bounds):
        fit = optimise_ratios(imfs[:, s:e], signal[s:e], cfg.fidelity)
        fade_in = 0 if i == 0 else bounds[i - 1][1] - s
        fade_out = 0 if i == len(bounds) - 1 else e - bounds[i + 1][0]
        w = _ramp(n, s, e, fade_in, fade_out)
        acc += w[:, None] * fit.alphas[None, :]
        wsum += w
        objective += fit.objective
        gap = max(gap, fit.gap)
        mean += fit.alphas * (e - s)
    alpha_t = acc / wsum[:, None]
    out = np.einsum("tk,kt->t", alpha_t, imfs)
    total = sum(e - s for s, e in bounds)
    return np.asarray(out, dtype=np.float64), SignalFit(mean / total, objective, gap, len(bounds))
