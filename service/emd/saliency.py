"""Spectral-residual saliency (Hou & Zhang, CVPR 2007), averaged per mesh cell.

The paper weights every cell's neighbour-consistency term by the mean saliency of the cell
(Section IV.B, the vector Psi_i). OpenCV's saliency module lives in the contrib build, which
cannot be installed beside the project's ``opencv-python-headless``, so the method (a few
FFTs) is written here.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from service.arrays import U8 as Gray


def spectral_residual(gray: Gray, size: int = 64) -> NDArray[np.float32]:
    """Saliency map of ``gray`` at (size, size), float32 in [0, 1] (1 = most salient).

    The log amplitude spectrum minus its 3x3 local mean (the "spectral residual"), returned
    to the image domain with the original phase, squared and blurred (Gaussian sigma 2.5 px
    at ``size``, Hou & Zhang's 8 px at 64 px, rescaled).
    """
    small = cv2.resize(gray, (size, size), interpolation=cv2.INTER_AREA).astype(np.float32)
    spec = np.fft.fft2(small)
    amp = np.abs(spec)
    log_amp = np.log(amp + 1e-6).astype(np.float32)
    residual = log_amp - cv2.blur(log_amp, (3, 3), borderType=cv2.BORDER_REFLECT)
    phase = np.angle(spec)
    back = np.fft.ifft2(np.exp(residual + 1j * phase))
    power = (np.abs(back) ** 2).astype(np.float32)
    sal = np.asarray(cv2.GaussianBlur(power, (0, 0), 2.5 * size / 64.0), dtype=np.float32)
    lo, hi = float(sal.min()), float(sal.max())
    if hi - lo < 1e-12:
        return np.zeros((size, size), np.float32)
    return np.asarray((sal - lo) / (hi - lo), dtype=np.float32)


def cell_saliency(gray: Gray, rows: int, cols: int, size: int = 64) -> NDArray[np.float64]:
    """Psi: mean saliency of each mesh cell, (rows, cols) float64 in [0, 1], max 1.

    A uniform image (no salient cell) gives all ones: every cell is kept equally rigid.
    """
    sal = spectral_residual(gray, size)
    cells = cv2.resize(sal, (cols, rows), interpolation=cv2.INTER_AREA).astype(np.float64)
    top = float(cells.max())
    if top <= 1e-9:
        return np.ones((rows, cols))
    return np.asarray(cells / top, dtype=np.float64)
