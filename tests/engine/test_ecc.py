"""The inverse-compositional ECC solver (service.engine.ecc) against known homographies,
and against OpenCV's forward-additive ``cv2.findTransformECC`` on the same pairs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.arrays import F32, U8, Matrix
from service.engine.ecc import EccTemplate, align
from tests.fixtures import smooth_ground

W, H = 576, 324
CORNERS = np.array([[0.0, 0.0], [W - 1.0, 0.0], [0.0, H - 1.0], [W - 1.0, H - 1.0]])
ITERATIONS, EPS = 40, 1e-4


def _pair(seed: int, noise: float) -> tuple[U8, F32, Matrix]:
    """(template uint8, frame float32, true template px -> frame px): texture-poor
    ground, the frame a random homography of it (3 px, 0.3 %, a little perspective),
    under another gain and offset of the light, with sensor noise."""
    rng = np.random.default_rng(seed)
    ground = smooth_ground(seed % 3 + 1, (W, H))
    a = rng.normal(0.0, 1.0, 8) * np.array([3e-3, 3e-3, 3.0, 3e-3, 3e-3, 3.0, 3e-6, 3e-6])
    to_ref = np.eye(3) + np.append(a, 0.0).reshape(3, 3)  # frame px -> template px
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    moved = cv2.warpPerspective(ground, to_ref, (W, H), flags=flags, borderMode=cv2.BORDER_REFLECT)
    frame = np.asarray(moved, np.float32) * np.float32(1.1) + np.float32(5.0)
    frame += np.asarray(rng.normal(0.0, noise, frame.shape), np.float32)
    return ground, frame, np.asarray(np.linalg.inv(to_ref), np.float64)


def _corner_error(m: Matrix | cv2.typing.MatLike, true: Matrix) -> float:
    a = cv2.perspectiveTransform(CORNERS[None], np.asarray(m, np.float64))[0]
    b = cv2.perspectiveTransform(CORNERS[None], true)[0]
    return float(np.abs(a - b).max())


@pytest.mark.parametrize("noise", [0.0, 3.0, 6.0])
def test_a_known_homography_is_recovered_as_well_as_opencv_does(noise: float) -> None:
    """Both solvers maximise the same correlation. Measured over these 12 pairs: the
    inverse-compositional solution 0.02-0.12 proc px from the truth at the corners,
    OpenCV's 0.04-0.28; the bound is set above both."""
    ours, opencv = [], []
    for seed in range(4):
        ground, frame, true = _pair(seed + int(noise) * 10, noise)
        cc, m = align(EccTemplate.of(ground), frame, np.eye(3), None, ITERATIONS, EPS)
        assert cc > 0.97, cc
        ours.append(_corner_error(m, true))
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, ITERATIONS, EPS)
        mask = np.full((H, W), 255, np.uint8)
        _, m_cv = cv2.findTransformECC(
            ground.astype(np.float32), frame, np.eye(3, dtype=np.float32),
            cv2.MOTION_HOMOGRAPHY, crit, mask, 3,
        )  # fmt: skip
        opencv.append(_corner_error(m_cv, true))
    assert max(ours) <= 0.3, ours
    assert np.mean(ours) <= np.mean(opencv) + 0.05, (ours, opencv)


def test_the_start_need_not_be_the_identity() -> None:
    """Started from the truth moved by a few px, the solver converges to the same place
    as from the identity (the update composes with any start)."""
    ground, frame, true = _pair(7, 3.0)
    tpl = EccTemplate.of(ground)
    start = np.array([[1.0, 0.0, -2.5], [0.0, 1.0, 1.5], [0.0, 0.0, 1.0]]) @ true
    _, from_start = align(tpl, frame, start, None, ITERATIONS, EPS)
    _, from_identity = align(tpl, frame, np.eye(3), None, ITERATIONS, EPS)
    assert _corner_error(from_start, true) <= 0.3
    assert _corner_error(from_start, from_identity) <= 0.05


def test_masked_pixels_do_not_pull_the_solution() -> None:
    """A bright block (a car) pasted into the frame: masked, the solution is as good as
    without it; unmasked, the block's pixels drag the correlation's optimum."""
    ground, frame, true = _pair(5, 3.0)
    tpl = EccTemplate.of(ground)
    car = frame.copy()
    car[100:220, 200:330] = 250.0
    mask = np.full((H, W), 255, np.uint8)
    mask[90:230, 190:340] = 0
    _, masked = align(tpl, car, np.eye(3), mask, ITERATIONS, EPS)
    _, unmasked = align(tpl, car, np.eye(3), None, ITERATIONS, EPS)
    assert _corner_error(masked, true) <= 0.3
    assert _corner_error(unmasked, true) > 2 * _corner_error(masked, true)


def test_images_that_do_not_overlap_have_no_solution() -> None:
    """A start that maps the whole template outside the frame leaves no pixel to use."""
    ground, frame, _ = _pair(0, 3.0)
    away = np.array([[1.0, 0.0, 5000.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    cc, _ = align(EccTemplate.of(ground), frame, away, None, ITERATIONS, EPS)
    assert cc == -1.0


def test_another_ground_correlates_poorly() -> None:
    """Another ground entirely: the coefficient stays far below what a registration needs
    (the direct fallback's ``min_cc`` is 0.8)."""
    ground, _, _ = _pair(0, 3.0)  # ground 1
    other = smooth_ground(2, (W, H)).astype(np.float32)
    cc, _ = align(EccTemplate.of(ground), other, np.eye(3), None, ITERATIONS, EPS)
    assert cc < 0.7, cc
