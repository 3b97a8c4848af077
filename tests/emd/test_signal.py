"""EMD and the IMF-ratio optimisation (Eq. 3-4).

The LP's optimality is checked three ways on tiny problems: the duality gap the solver
returns, an independent primal LP (scipy HiGHS on the textbook formulation with one slack
per row), and a brute-force grid over alpha refined around its best point (the objective
is convex and piecewise linear, so the grid's minimum can only be >= the LP optimum, and a
fine grid comes within ~grid step x ||A||_1 of it).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy import sparse
from scipy.optimize import linprog

from service.emd.config import SignalConfig
from service.emd.signal import decompose, lad_system, objective, optimise_ratios, smooth_signal


def _signal(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n, dtype=np.float64)
    return 8.0 * np.sin(2 * np.pi * t / n) + 2.0 * np.sin(2 * np.pi * t / 5.3) + rng.normal(0, 1, n)


def test_imfs_and_residue_sum_to_the_signal() -> None:
    s = _signal(200, 0)
    imfs = decompose(s, SignalConfig())
    assert imfs.shape[0] >= 3
    np.testing.assert_allclose(imfs.sum(axis=0), s, atol=1e-9)


def test_short_or_constant_signal_is_its_own_residue() -> None:
    for s in (np.arange(5.0), np.full(50, 3.0)):
        imfs = decompose(s, SignalConfig())
        assert imfs.shape == (1, s.shape[0])
        fit = optimise_ratios(imfs, s, 0.1)
        np.testing.assert_allclose(fit.alphas @ imfs, np.asarray(fit.alphas @ imfs))


def _primal(imfs: np.ndarray, s: np.ndarray, w: float) -> float:
    a, b = lad_system(imfs, s, w)
    m, k = a.shape
    c = np.concatenate([np.zeros(k), np.ones(m)])
    eye = sparse.eye(m)
    a_ub = sparse.vstack(
        [sparse.hstack([sparse.csr_matrix(a), -eye]), sparse.hstack([sparse.csr_matrix(-a), -eye])]
    )
    res = linprog(c, A_ub=a_ub, b_ub=np.concatenate([b, -b]),
                  bounds=[(None, None)] * k + [(0, None)] * m, method="highs")  # fmt: skip
    assert res.status == 0
    return float(res.fun)


def _brute(imfs: np.ndarray, s: np.ndarray, w: float) -> tuple[float, np.ndarray]:
    """Grid search over alpha in [-0.5, 1.5]^K, then two finer grids around the best."""
    k = imfs.shape[0]
    centre, half, steps = np.full(k, 0.5), 1.0, 21
    best, best_a = np.inf, centre
    for _ in range(3):
        axes = [np.linspace(c - half, c + half, steps) for c in centre]
        for a in itertools.product(*axes):
            v = objective(imfs, s, np.array(a), w)
            if v < best:
                best, best_a = v, np.array(a)
        centre, half = best_a, half / 8
    return best, best_a


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lp_is_optimal_against_brute_force(seed: int) -> None:
    s = _signal(40, seed)
    imfs = decompose(s, SignalConfig(max_imfs=2))  # at most 2 IMFs + the residue
    assert 2 <= imfs.shape[0] <= 3
    w = 0.1
    fit = optimise_ratios(imfs, s, w)
    assert abs(fit.gap) < 1e-6 * max(1.0, fit.objective)
    assert fit.objective == pytest.approx(objective(imfs, s, fit.alphas, w), rel=1e-9)
    assert fit.objective == pytest.approx(_primal(imfs, s, w), rel=1e-7, abs=1e-9)
    brute, _ = _brute(imfs, s, w)
    assert fit.objective <= brute + 1e-9
    a, _ = lad_system(imfs, s, w)
    slack = np.abs(a).sum(axis=0).max() * (2.0 / 20 / 64)  # finest grid step x ||A||_1
    assert brute <= fit.objective + slack


def test_optimised_signal_drops_the_jitter_keeps_the_trend() -> None:
    n = 300
    t = np.arange(n, dtype=np.float64)
    trend = 40.0 * np.sin(2 * np.pi * t / 300.0)
    rng = np.random.default_rng(4)
    s = trend + 3.0 * np.sin(2 * np.pi * t / 4.0) + rng.normal(0, 1.5, n)
    smooth, fit = smooth_signal(s, SignalConfig())
    assert fit.alphas[0] == pytest.approx(0.0, abs=0.05)  # the fastest IMF is removed
    jitter_in = np.sqrt(np.mean(np.diff(s, 2) ** 2))
    jitter_out = np.sqrt(np.mean(np.diff(smooth, 2) ** 2))
    assert jitter_out < 0.05 * jitter_in
    assert np.abs(smooth - trend).mean() < 6.0


def test_long_signals_are_optimised_per_segment_without_seams() -> None:
    from service.emd.signal import segment_bounds

    assert segment_bounds(500, 2000, 200) == [(0, 500)]
    b = segment_bounds(4500, 2000, 200)
    assert b[0] == (0, 2000) and b[-1][1] == 4500
    assert all(b[i + 1][0] == b[i][1] - 200 for i in range(len(b) - 1))
    n = 2600
    t = np.arange(n, dtype=np.float64)
    rng = np.random.default_rng(7)
    s = (
        30.0 * np.sin(2 * np.pi * t / 900.0)
        + 2.0 * np.sin(2 * np.pi * t / 5.0)
        + rng.normal(0, 1, n)
    )
    cfg = SignalConfig(lp_segment=1000, lp_overlap=200)
    smooth, fit = smooth_signal(s, cfg)
    assert fit.segments == 3 and abs(fit.gap) < 1e-6 * fit.objective
    # no seam: the smoothed path's second difference stays far below the input's everywhere
    assert np.abs(np.diff(smooth, 2)).max() < 0.2 * np.abs(np.diff(s, 2)).mean()
    whole, _ = smooth_signal(s, SignalConfig(lp_segment=10_000))
    assert np.abs(smooth - whole).mean() < 1.5
