"""Feature-centric re-weighting (Eq. 5)."""

from __future__ import annotations

import numpy as np
import pytest

from service.emd.smoothing import feature_centric


def test_constant_paths_are_fixed_points() -> None:
    s = np.full(80, 7.0)
    np.testing.assert_allclose(feature_centric(s, s, 60, 10.0, 0.4), s)
    np.testing.assert_allclose(feature_centric(s, s, 60, 10.0, 0.4, literal=True), s)


def test_wide_gaussian_is_a_blend_of_window_means() -> None:
    rng = np.random.default_rng(0)
    s, t_hat = rng.normal(0, 1, 100), rng.normal(0, 1, 100)
    out = feature_centric(s, t_hat, 10, 1e9, 0.4)
    t = 50
    win = slice(t - 5, t + 6)
    expect = 0.6 * t_hat[win].mean() + 0.4 * s[win].mean()
    assert out[t] == pytest.approx(expect, rel=1e-9)
    # at the clip's start the window is cut, not padded
    assert out[0] == pytest.approx(0.6 * t_hat[:6].mean() + 0.4 * s[:6].mean(), rel=1e-9)


def test_fast_motion_keeps_the_original_trend() -> None:
    """A fast pan the optimiser cut short: Eq. 5 pulls the path back towards the original."""
    t = np.arange(200, dtype=np.float64)
    s = np.where(t < 100, 0.0, 30.0 * (t - 100))  # a pan of 30 px/frame from frame 100
    t_hat = np.where(t < 100, 0.0, 20.0 * (t - 100))  # optimiser lags behind
    out = feature_centric(s, t_hat, 60, 10.0, 0.4)
    assert np.abs(out - s)[150] < np.abs(t_hat - s)[150]


def test_default_weights_do_not_copy_the_jitter_back() -> None:
    """The printed form (literal) returns S's jitter on a moving path; the default does not."""
    rng = np.random.default_rng(1)
    t = np.arange(300, dtype=np.float64)
    t_hat = 2.0 * t  # the smooth optimum of a 2 px/frame pan
    s = t_hat + rng.normal(0, 6.0, t.shape[0])

    def jitter(x: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.diff(x[40:-40], 2) ** 2)))

    lit = feature_centric(s, t_hat, 60, 10.0, 0.4, literal=True)
    dflt = feature_centric(s, t_hat, 60, 10.0, 0.4)
    assert jitter(dflt) < 0.2 * jitter(s)
    assert jitter(lit) > 2.0 * jitter(dflt)
