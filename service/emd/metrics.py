"""The paper's quantitative measures (Section VI.E): Cropping Rate and Stability Rate.

Both compare an output video with its input, frame by frame, through SIFT:

- **Cropping Rate**: SIFT features of each input frame matched (ratio test) to the output
  frame and kept when they agree with the MSAC homography input -> output; the share of
  the input's features that survive, averaged over frames. 1.0: nothing lost.
- **Stability Rate**: the output's camera path ``P_t = S_t W_t^-1`` (``S_t`` the input's
  path, frame t -> frame 0; ``W_t`` the fitted homography input -> output) gives the
  translation (x, y of the frame centre) and rotation signals. Each is decomposed by EMD
  into IMFs (the residue, a trend without a frequency, is left out); the Hilbert transform
  of every IMF gives its instantaneous amplitude a(t) and frequency f(t) (cycles/frame,
  0..0.5). The rate is the energy sum a^2 at f < 0.25 (the lower half of the frequency
  range) over all of it; translation pools x and y; the reported rate is the smaller of
  translation and rotation. 1.0: all motion energy is slow.
The black border of an output is masked out of its features (pixels that are exactly
black, eroded by 2 px).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.signal import hilbert

from service.arrays import U8 as Frame
from service.arrays import Matrix as Mat3
from service.emd.config import MotionConfig, SignalConfig
from service.emd.features import SiftMatcher, proc_size, to_proc_gray
from service.emd.geometry import conjugate, scale_angle, scaling
from service.emd.signal import decompose

#: the "half of the lowest frequencies": below a quarter cycle per frame
LOW_FREQUENCY = 0.25


@dataclass(frozen=True, slots=True)
class StabilityRate:
    """Stability Rate and its two parts (each in [0, 1], NaN when undefined)."""

    translation: float
    rotation: float

    @property
    def value(self) -> float:
        return float(min(self.translation, self.rotation))


def _content_mask(gray: NDArray[np.uint8]) -> NDArray[np.uint8]:
    m = np.where(gray > 0, 255, 0).astype(np.uint8)
    return np.asarray(cv2.erode(m, np.ones((5, 5), np.uint8)), dtype=np.uint8)


class OutputMeter:
    """Fits every output frame to its input: the surviving-feature share and the homography.

    cfg: SIFT / MSAC settings (the stabilizer's own by default).
    """

    def __init__(self, cfg: MotionConfig | None = None) -> None:
        self.cfg = cfg or MotionConfig()
        self._matcher = SiftMatcher(self.cfg)
        self.rates: list[float] = []
        #: (3, 3) homographies input px -> output px (full resolution); None where it failed
        self.warps: list[Mat3 | None] = []

    def add(self, inp: Frame, out: Frame) -> None:
        """Measure one (input, output) pair, both (H, W, 3) uint8 BGR of one size."""
        h, w = inp.shape[:2]
        proc = proc_size(w, h, self.cfg.proc_width)
        a = scaling((w, h), proc)
        g_in = to_proc_gray(inp, proc)
        g_out = to_proc_gray(out, proc)
        f_in = self._matcher.detect(g_in)
        f_out = self._matcher.detect(g_out, _content_mask(g_out))
        fit = self._matcher.fit(f_in, f_out)
        self.rates.append(
            fit.inliers / len(f_in) if len(f_in) and fit.homography is not None else 0.0
        )
        self.warps.append(None if fit.homography is None else conjugate(fit.homography, a))

    @property
    def cropping_rate(self) -> float:
        """Mean share of input features that survive in the output (NaN before any frame)."""
        return float(np.mean(self.rates)) if self.rates else float("nan")

    def filled_warps(self) -> list[Mat3]:
        """The warps with failures replaced by the previous success (identity at the start)."""
        out: list[Mat3] = []
        last: Mat3 = np.eye(3)
        for wp in self.warps:
            last = wp if wp is not None else last
            out.append(last)
        return out


def output_path(input_path: NDArray[np.float64], warps: list[Mat3]) -> NDArray[np.float64]:
    """(N, 3, 3) output camera path ``P_t = S_t W_t^-1`` (output t px -> frame 0 px)."""
    inv = np.linalg.inv(np.stack(warps))
    return np.asarray(input_path @ inv, dtype=np.float64)


def path_components(path: NDArray[np.float64], width: int, height: int) -> NDArray[np.float64]:
    """(N, 3): x, y (px) of the frame centre's displacement and the rotation (rad,
    unwrapped) of each (3, 3) path matrix."""
    c = np.array([(width - 1) / 2.0, (height - 1) / 2.0, 1.0])
    moved = path @ c
    xy = moved[:, :2] / moved[:, 2:3] - c[:2]
    ang = np.unwrap(np.array([scale_angle(p / p[2, 2])[1] for p in path]))
    return np.column_stack([xy, ang])


def _hilbert_energy(signal: NDArray[np.float64], cfg: SignalConfig) -> tuple[float, float]:
    """(low-frequency energy, total energy) of the IMFs of ``signal`` (residue excluded)."""
    imfs = decompose(signal, cfg)[:-1]
    low = total = 0.0
    for imf in imfs:
        z = hilbert(imf)
        amp2 = np.abs(z) ** 2
        freq = np.abs(np.diff(np.unwrap(np.angle(z)))) / (2 * math.pi)
        e = 0.5 * (amp2[1:] + amp2[:-1])
        low += float(e[freq < LOW_FREQUENCY].sum())
        total += float(e.sum())
    return low, total


def stability_rate(
    components: NDArray[np.float64], cfg: SignalConfig | None = None
) -> StabilityRate:
    """Stability Rate of a path given as (N, 3) x, y, angle (see the module docstring).

    A component without any oscillation (no IMF energy) counts as 1.0; N < 8 gives NaN.
    """
    cfg = cfg or SignalConfig()
    if components.shape[0] < 8:
        return StabilityRate(float("nan"), float("nan"))
    lx, tx = _hilbert_energy(components[:, 0], cfg)
    ly, ty = _hilbert_energy(components[:, 1], cfg)
    lr, tr = _hilbert_energy(components[:, 2], cfg)
    trans = (lx + ly) / (tx + ty) if tx + ty > 1e-18 else 1.0
    rot = lr / tr if tr > 1e-18 else 1.0
    return StabilityRate(float(trans), float(rot))
