"""Frame preparation: grayscale and the processing resolution (docs/CONVENTIONS.md).

The one owner of grey conversion and of the processing size, for the engine and for
everything that measures its output (``service.quality``, the evaluation).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from service.arrays import U8

Gray = U8
"""(h, w) uint8 grayscale."""


def proc_size(width: int, height: int, proc_width: int) -> tuple[int, int]:
    """(w, h) of the processing image for a (width, height) input; never upsamples.

    ``w = min(proc_width, width)``, ``h = round(height * w / width)`` (at least 1).
    """
    pw = min(proc_width, width)
    ph = max(1, round(height * pw / width))
    return pw, ph


def to_gray(frame: U8) -> Gray:
    """(H, W) uint8 gray from (H, W), (H, W, 1), (H, W, 3) BGR or (H, W, 4) BGRA uint8.

    Raises ValueError for anything else (another dtype, rank or channel count).
    """
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8:
        raise ValueError("frame must be a uint8 numpy array")
    if frame.ndim == 2:
        return frame
    if frame.ndim != 3 or frame.shape[2] not in (1, 3, 4):
        raise ValueError("frame must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4) uint8")
    channels = frame.shape[2]
    if channels == 1:
        return frame[:, :, 0]
    code = cv2.COLOR_BGR2GRAY if channels == 3 else cv2.COLOR_BGRA2GRAY
    return np.asarray(cv2.cvtColor(frame, code), dtype=np.uint8)


def prepare(frame: U8, size: tuple[int, int]) -> Gray:
    """Full-res frame -> (h, w) processing image: grayscale, then INTER_AREA downscaling.

    Converting first moves 1/3 of the bytes through the filters. While the image is at
    least twice the target size it is halved exactly (OpenCV's fast 2x2 box path), then
    one INTER_AREA resize finishes: ~35% cheaper than one non-integer INTER_AREA at 1080p.
    Each step maps pixel centres ``x -> (x + 0.5) * ratio - 0.5``, so the chain keeps the
    single-resize geometry that ``geometry.Scaling`` assumes.
    """
    gray = to_gray(frame)
    while gray.shape[1] >= 2 * size[0] and gray.shape[0] >= 2 * size[1]:
        if gray.shape[1] % 2 or gray.shape[0] % 2:
            break  # odd sizes would shift the centres; the final resize handles it
        half = (gray.shape[1] // 2, gray.shape[0] // 2)
        gray = np.asarray(cv2.resize(gray, half, interpolation=cv2.INTER_AREA), dtype=np.uint8)
    if (gray.shape[1], gray.shape[0]) == size:
        return np.ascontiguousarray(gray)
    return np.asarray(cv2.resize(gray, size, interpolation=cv2.INTER_AREA), dtype=np.uint8)


def downsize(frame: U8, size: tuple[int, int]) -> Gray:
    """``frame`` as grey, resized to ``size`` (w, h) with one INTER_AREA step (no-op at size)."""
    gray = to_gray(frame)
    if (gray.shape[1], gray.shape[0]) == size:
        return gray
    return np.asarray(cv2.resize(gray, size, interpolation=cv2.INTER_AREA), dtype=np.uint8)


def grey_std(gray: Gray) -> float:
    """Standard deviation of the grey levels (cv2.meanStdDev: 0.01 ms at 576x324, where
    numpy's ``std`` takes 0.4 ms: it is asked on every frame)."""
    return float(cv2.meanStdDev(gray)[1][0, 0])


def normalize_local(gray: Gray, sigma: float, floor: float) -> Gray:
    """Local contrast normalisation: ``128 + 40 (g - mu) / (sd + floor)``, clipped to uint8.

    ``mu`` and ``sd`` are the Gaussian-weighted (``sigma`` px) local mean and standard
    deviation of ``gray``. What the trackers see then no longer depends on the scene's
    illumination: a global gain or offset (sun, auto-exposure steps) and slow spatial
    changes (cloud shadows, vignetting) cancel, and KLT's brightness-constancy assumption
    holds between a frame and a reference taken hours earlier. ``floor`` (grey levels)
    keeps flat, noisy regions from being amplified into texture.

    Both fields are smooth at the scale ``sigma``, so they are computed on an area-averaged
    image ``_FIELD_STEP`` times smaller (a box average then a Gaussian of ``sigma / step``:
    about the full-resolution Gaussian) and brought back with bilinear interpolation. At
    576x324 this is 0.8 ms instead of 3.7 ms, within 0.6 grey levels of the full-resolution
    filter on average (bench numbers in docs/CONVENTIONS.md).
    """
    step = _FIELD_STEP if sigma >= 2.0 * _FIELD_STEP else 1
    # in place, in the expression's own order (the same bits): the expression made ten
    # full-size float arrays, and a new one can cost its page faults (0.4-0.5 ms apiece
    # at 576x324 in a fresh process, where its arithmetic takes 0.02-0.04 ms)
    d = gray.astype(np.float32)
    mu = _smooth(d, sigma, step)
    d -= mu  # g - mu
    sd = _smooth(np.multiply(d, d, out=mu), sigma, step)
    np.sqrt(sd, out=sd)
    sd += np.float32(floor)
    d *= np.float32(40.0)
    d /= sd
    d += np.float32(128.0)
    return np.asarray(np.clip(d, 0.0, 255.0, out=d), dtype=np.uint8)


_FIELD_STEP = 4
"""Downsampling of the normalisation's mean and deviation fields (see normalize_local)."""


def _smooth(img: NDArray[np.float32], sigma: float, step: int) -> NDArray[np.float32]:
    """Gaussian local mean of ``img`` at ``sigma`` px, computed ``step`` times smaller."""
    if step == 1:
        return np.asarray(cv2.GaussianBlur(img, (0, 0), sigma), dtype=np.float32)
    h, w = img.shape
    small = (max(1, w // step), max(1, h // step))
    low = cv2.resize(img, small, interpolation=cv2.INTER_AREA)
    low = cv2.GaussianBlur(low, (0, 0), sigma / step)
    return np.asarray(cv2.resize(low, (w, h), interpolation=cv2.INTER_LINEAR), dtype=np.float32)
