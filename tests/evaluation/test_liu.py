"""Liu et al. 2013 measures and warp decomposition on constructed warps (hand-computed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.evaluation.geometry import (
    affine_singular_values,
    decompose,
    grid_displacement,
)
from service.evaluation.liu import (
    cropping_ratio,
    distortion,
    low_frequency_share,
    stability_components,
    stability_score,
)


def rot(deg: float, cx: float = 0.0, cy: float = 0.0) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    t = np.array([[1, 0, cx], [0, 1, cy], [0, 0, 1.0]])
    r = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return np.asarray(t @ r @ np.linalg.inv(t), dtype=np.float64)


def translation(tx: float, ty: float) -> np.ndarray:
    return np.array([[1, 0, tx], [0, 1, ty], [0, 0, 1.0]])


def test_pure_rotation_gives_its_angle_about_any_centre() -> None:
    for deg in (-30.0, -0.5, 3.0, 7.0, 120.0):
        sim = decompose(rot(deg, 320.0, 180.0))
        assert sim.angle == pytest.approx(math.radians(deg), abs=1e-12)
        assert sim.scale == pytest.approx(1.0, abs=1e-12)


def test_rotation_sign_uses_h10_not_h01() -> None:
    # y points down: a positive angle turns +x towards +y, so h10 = +sin(angle).
    h = rot(10.0)
    assert h[1, 0] > 0 and decompose(h).angle > 0


def test_grid_displacement_of_a_shift() -> None:
    assert grid_displacement(translation(3.0, 4.0), 640, 360) == pytest.approx(5.0)


def test_low_frequency_share_is_the_energy_ratio() -> None:
    n = 40
    i = np.arange(n)
    low = np.cos(2 * np.pi * 2 * i / n)  # spectrum index 2: the 3rd component, in the band
    high = np.cos(2 * np.pi * 9 * i / n)  # index 9: outside the band
    assert low_frequency_share(low) == pytest.approx(1.0)
    assert low_frequency_share(high) == pytest.approx(0.0, abs=1e-12)
    a, b = 2.0, 1.0
    # equal-length cosines: energy ratio a^2 / (a^2 + b^2); a DC offset changes nothing
    assert low_frequency_share(5.0 + a * low + b * high) == pytest.approx(0.8)


def test_stability_takes_the_smaller_of_translation_and_rotation() -> None:
    n = 60
    i = np.arange(n)
    tx = 3.0 * np.sin(2 * np.pi * 3 * i / n)  # smooth: low band
    ang = 0.4 * np.where(i % 2 == 0, 1.0, -1.0)  # alternating: Nyquist
    warps = [translation(float(x), 0.0) @ rot(float(a)) for x, a in zip(tx, ang, strict=True)]
    t, r = stability_components(warps)
    assert t == pytest.approx(1.0, abs=1e-6)
    assert r == pytest.approx(0.0, abs=1e-6)
    assert stability_score(warps) == pytest.approx(0.0, abs=1e-6)


def test_still_video_is_perfectly_stable() -> None:
    warps = [np.eye(3)] * 30
    assert stability_score(warps) == 1.0


def test_too_short_is_nan() -> None:
    assert math.isnan(stability_score([np.eye(3)] * 5))


def test_cropping_ratio_of_a_zoom() -> None:
    zoom = np.diag([1.25, 1.25, 1.0])
    assert cropping_ratio([zoom, zoom]) == pytest.approx(0.8)
    assert cropping_ratio([np.eye(3), zoom]) == pytest.approx(0.9)
    assert cropping_ratio([rot(20.0) @ zoom]) == pytest.approx(0.8)  # rotation-invariant


def test_distortion_uses_singular_values_of_a_rotated_anisotropic_scale() -> None:
    aniso = rot(30.0) @ np.diag([1.2, 0.9, 1.0]) @ rot(-75.0)
    smax, smin = affine_singular_values(aniso)
    assert (smax, smin) == pytest.approx((1.2, 0.9))
    # the eigenvalues of this linear part are complex: eigenvalue ratios are meaningless
    assert np.iscomplexobj(np.linalg.eigvals(aniso[:2, :2]))
    assert distortion([np.eye(3), aniso, rot(5.0)]) == pytest.approx(0.75)
