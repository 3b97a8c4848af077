"""The online mpvd / fd meter on images with known motion."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from service.quality import FeedQualityMeter


def _texture() -> NDArray[np.uint8]:
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, (300, 400), dtype=np.uint8)
    return np.asarray(cv2.GaussianBlur(noise, (0, 0), 2.0), dtype=np.uint8)


def _shift(image: NDArray[np.uint8], dx: float, dy: float) -> NDArray[np.uint8]:
    m = np.array([[1, 0, dx], [0, 1, dy]], np.float64)
    return np.asarray(cv2.warpAffine(image, m, image.shape[::-1]), dtype=np.uint8)


def _resize(image: NDArray[np.uint8], size: tuple[int, int]) -> NDArray[np.uint8]:
    return np.asarray(cv2.resize(image, size), dtype=np.uint8)


def _translation(dx: float, dy: float) -> NDArray[np.float64]:
    return np.array([[1, 0, dx], [0, 1, dy], [0, 0, 1]], np.float64)


def test_compensated_motion_is_steady_and_registered() -> None:
    """Input frames drift by (3i, 2i) full-res px; the warp undoes it exactly."""
    tex = _texture()
    meter = FeedQualityMeter(width=200, fd_every=1)
    full = (800, 600)  # the "full-resolution" input size the small images stand for
    mpvds, fds = [], []
    for i in range(6):
        small = meter.small_gray(_resize(_shift(tex, 1.5 * i, 1.0 * i), full))
        mpvd, fd = meter.update(small, _translation(-3.0 * i, -2.0 * i), full)
        mpvds.append(mpvd)
        fds.append(fd)
    assert mpvds[0] is None and fds[0] == 0.0
    assert max(m for m in mpvds[1:] if m is not None) < 3.0
    assert max(f for f in fds[1:] if f is not None) < 1.5  # full-res px


def test_uncompensated_motion_shows_in_both_measures() -> None:
    tex = _texture()
    meter = FeedQualityMeter(width=200, fd_every=1)
    full = (800, 600)
    results = []
    for i in range(4):
        small = meter.small_gray(_resize(_shift(tex, 1.5 * i, 1.0 * i), full))
        results.append(meter.update(small, np.eye(3), full))
    mpvd, fd = results[-1]
    assert mpvd is not None and mpvd > 5.0
    assert fd is not None and abs(fd - np.hypot(9.0, 6.0)) < 1.5  # 3 steps of (3, 2) px


def test_reset_and_size_change_start_over() -> None:
    meter = FeedQualityMeter(width=100)
    tex = _texture()
    assert meter.update(meter.small_gray(tex), np.eye(3), (400, 300)) == (None, 0.0)
    small = meter.small_gray(_resize(tex, (200, 100)))
    assert meter.update(small, np.eye(3), (200, 100)) == (None, 0.0)  # new size: new reference
    meter.reset()
    assert meter.update(small, np.eye(3), (200, 100)) == (None, 0.0)


def test_the_small_image_divides_the_input_by_a_whole_factor() -> None:
    """The nearest whole factor to ``w / width``: OpenCV's exact (and fast) area path, so
    each small pixel is the mean of a whole block of input pixels."""
    meter = FeedQualityMeter(width=320)
    gray = np.arange(324 * 576, dtype=np.uint32).reshape(324, 576).astype(np.uint8)
    small = meter.small_gray(gray)
    assert small.shape == (162, 288)  # 576 / 320 = 1.8: halved
    blocks = gray.reshape(162, 2, 288, 2).astype(np.float64).mean(axis=(1, 3))
    assert np.abs(small - blocks).max() <= 0.5
    assert meter.small_gray(np.zeros((720, 1280, 3), np.uint8)).shape == (180, 320)
    assert meter.small_gray(np.zeros((100, 200), np.uint8)).shape == (100, 200)  # never up
