"""Similarity fits, the processing-resolution map, path parametrisation."""

from __future__ import annotations

import numpy as np

from service.emd.geometry import apply, conjugate, fit_similarity, scale_angle, scaling, similarity
from service.emd.planner import global_path, path_from_signal


def test_similarity_fit_recovers_a_known_similarity() -> None:
    rng = np.random.default_rng(0)
    m = similarity(1.03, 0.05, np.array([100.0, 50.0]), np.array([4.0, -7.0]))
    src = rng.uniform(0, 640, (50, 2))
    got = fit_similarity(src, apply(m, src))
    np.testing.assert_allclose(got, m, atol=1e-9)
    np.testing.assert_allclose(scale_angle(got), (1.03, 0.05), atol=1e-12)


def test_scaling_is_pixel_centre_exact() -> None:
    """A pixel centre of the full image maps to where cv2.resize samples it."""
    a = scaling((1280, 720), (320, 180))
    # full px 1.5 is the centre of the first 4-px block: proc px 0
    np.testing.assert_allclose(apply(a, np.array([[1.5, 1.5]])), [[0.0, 0.0]], atol=1e-12)
    t_proc = np.array([[1.0, 0, 2.0], [0, 1.0, -1.0], [0, 0, 1.0]])
    np.testing.assert_allclose(conjugate(t_proc, a)[:2, 2], [8.0, -4.0], atol=1e-12)


def test_path_signal_round_trip() -> None:
    centre = np.array([319.5, 179.5])
    rng = np.random.default_rng(1)
    steps = np.stack(
        [np.eye(3)]
        + [
            similarity(
                1 + rng.normal(0, 0.01), rng.normal(0, 0.02), np.zeros(2), rng.normal(0, 5, 2)
            )
            for _ in range(30)
        ]
    )
    paths, sig = global_path(steps, centre)
    np.testing.assert_allclose(path_from_signal(sig, centre), paths, atol=1e-9)
    np.testing.assert_allclose(paths[5], np.linalg.multi_dot(list(steps[:6])), atol=1e-9)
