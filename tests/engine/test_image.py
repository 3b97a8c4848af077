"""Frame preparation: the local contrast normalisation on images with known content."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.engine.image import _FIELD_STEP, _smooth, normalize_local


def _texture(seed: int, shape: tuple[int, int] = (324, 576)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = rng.integers(0, 256, shape, dtype=np.uint8)
    return np.asarray(cv2.GaussianBlur(noise, (0, 0), 1.5), dtype=np.uint8)


@pytest.mark.parametrize(("sigma", "floor"), [(8.0, 4.0), (3.0, 1.0), (20.0, 10.0)])
def test_the_in_place_filter_is_the_expression_bit_for_bit(sigma: float, floor: float) -> None:
    """``128 + 40 (g - mu) / (sd + floor)`` written plainly, with its temporaries."""
    gray = _texture(1)
    step = _FIELD_STEP if sigma >= 2.0 * _FIELD_STEP else 1
    g = gray.astype(np.float32)
    mu = _smooth(g, sigma, step)
    d = g - mu
    sd = np.sqrt(_smooth(d * d, sigma, step))
    plain = np.asarray(np.clip(128.0 + 40.0 * d / (sd + np.float32(floor)), 0, 255), np.uint8)
    assert np.array_equal(normalize_local(gray, sigma, floor), plain)
    assert np.array_equal(gray, _texture(1))  # the input is left as it was


def test_a_gain_and_an_offset_leave_the_normalised_image_as_it_was() -> None:
    """The sun or an auto-exposure step: 0.6 g + 30 looks like g to the trackers (the
    floor's share aside: within a few grey levels where the texture's contrast is)."""
    gray = _texture(2)
    darker = np.asarray(np.clip(0.6 * gray.astype(np.float64) + 30.0, 0, 255), np.uint8)
    a = normalize_local(gray, 8.0, 0.5).astype(np.int16)
    b = normalize_local(darker, 8.0, 0.5).astype(np.int16)
    assert np.median(np.abs(a - b)) <= 1.0
    raw = np.median(np.abs(gray.astype(np.int16) - darker.astype(np.int16)))
    assert raw > 10.0  # the raw grey levels differ by far more
