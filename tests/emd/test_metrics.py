"""The paper's Cropping Rate and Stability Rate."""

from __future__ import annotations

import numpy as np

from service.emd.geometry import similarity
from service.emd.metrics import OutputMeter, path_components, stability_rate

from .conftest import Analysed


def test_cropping_rate_counts_surviving_features(shaky: Analysed) -> None:
    meter = OutputMeter()
    f = shaky.frames[10]
    meter.add(f, f)
    half = f.copy()
    half[:, f.shape[1] // 2 :] = 0
    meter.add(f, half)
    assert meter.rates[0] > 0.95
    assert 0.3 < meter.rates[1] < 0.65
    warp = meter.warps[0]
    assert warp is not None
    np.testing.assert_allclose(warp, np.eye(3), atol=1e-2)


def _path(xy: np.ndarray, angle: np.ndarray) -> np.ndarray:
    c = np.zeros(2)
    return np.stack([similarity(1.0, a, c, p) for p, a in zip(xy, angle, strict=True)])


def test_stability_rate_prefers_slow_motion() -> None:
    t = np.arange(300, dtype=np.float64)
    rng = np.random.default_rng(0)
    slow_xy = np.column_stack([30 * np.sin(2 * np.pi * t / 200), 10 * np.cos(2 * np.pi * t / 150)])
    slow_a = 0.01 * np.sin(2 * np.pi * t / 250)
    shaky_xy = slow_xy + rng.normal(0, 4, slow_xy.shape)
    shaky_a = slow_a + rng.normal(0, 0.004, t.shape)
    smooth = stability_rate(path_components(_path(slow_xy, slow_a), 640, 360))
    rough = stability_rate(path_components(_path(shaky_xy, shaky_a), 640, 360))
    assert smooth.value > 0.95
    assert rough.value < smooth.value - 0.1
    assert rough.value == min(rough.translation, rough.rotation)


def test_stability_rate_of_a_still_path_is_one() -> None:
    r = stability_rate(np.zeros((50, 3)))
    assert r.translation == 1.0 and r.rotation == 1.0
    assert np.isnan(stability_rate(np.zeros((5, 3))).value)
