"""ViBe background subtraction (Barnich & Van Droogenbroeck, IEEE TIP 20(6), 2011), vectorised.

The published defaults: each pixel keeps N = 20 background samples; a pixel is background
when at least #min = 2 samples lie within radius R = 20 of its value; a background pixel
updates its own model with probability 1/phi (phi = 16, the sample replaced chosen at random)
and, independently with probability 1/phi, writes its value into a random sample of a random
8-neighbour's model (spatial propagation); foreground pixels never update (conservative
update). The model is initialised from the first frame: every sample of a pixel is the value
of a random 8-neighbour (border pixels clamp to the image). No post-filtering, no morphology.

Implementation notes: grayscale (BGR input is converted, the classic ViBe distance is then
|v - s|, "within R" meaning ``|v - s| < R``); the classification loops over the N samples,
never over pixels; all randomness comes from one ``numpy.random.Generator`` seeded at
construction, so the same frames give the same masks.
"""

from __future__ import annotations

import cv2
import numpy as np

from service.arrays import U8, BoolMask
from service.engine.image import to_gray

_NEIGHBOURS = np.array(
    [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)], dtype=np.intp
)


class ViBe:
    """Per-pixel sample-based background model.

    ``apply(frame, valid)`` classifies one frame and updates the model; it returns the
    foreground mask, (H, W) bool. The first frame (and the first frame after a size change or
    ``reset()``) initialises the model and returns an all-background mask.
    ``valid``: optional (H, W) bool; pixels outside it are never foreground and never update a
    model (for warped video, where the border has no data).
    """

    def __init__(
        self,
        n_samples: int = 20,
        radius: int = 20,
        min_matches: int = 2,
        subsampling: int = 16,
        seed: int = 0,
    ) -> None:
        if n_samples < 1 or not 1 <= min_matches <= n_samples:
            raise ValueError("need n_samples >= 1 and 1 <= min_matches <= n_samples")
        if not 1 <= radius <= 255 or subsampling < 1:
            raise ValueError("need 1 <= radius <= 255 and subsampling >= 1")
        self.n_samples = n_samples
        self.radius = radius
        self.min_matches = min_matches
        self.subsampling = subsampling
        self._seed = seed
        self._rng = np.random.default_rng(seed)
        self._samples: U8 | None = None  # (N, H, W)
        self._lottery_dtype = np.uint8 if subsampling <= 256 else np.int64

    @property
    def initialized(self) -> bool:
        return self._samples is not None

    def reset(self) -> None:
        """Forget the model (and restart the random stream): the next frame re-initialises."""
        self._samples = None
        self._rng = np.random.default_rng(self._seed)

    def apply(self, frame: U8, valid: BoolMask | None = None) -> BoolMask:
        """Classify ``frame`` ((H, W) gray or (H, W, 3) BGR uint8) and update the model."""
        if frame.ndim == 3 and frame.shape[2] != 3:
            raise ValueError("colour frames must have 3 channels (BGR)")
        gray = np.ascontiguousarray(to_gray(frame))
        h, w = gray.shape
        if valid is not None and valid.shape != (h, w):
            raise ValueError(f"valid mask shape {valid.shape} != frame shape {(h, w)}")
        if self._samples is None or self._samples.shape[1:] != (h, w):
            self._initialise(gray)
            return np.zeros((h, w), dtype=bool)
        samples = self._samples
        matches = np.zeros((h, w), dtype=np.uint8)
        for k in range(self.n_samples):
            matches += cv2.absdiff(samples[k], gray) < self.radius
        background = matches >= self.min_matches
        if valid is not None:
            background &= valid
        self._update(gray, background)
        foreground = ~background if valid is None else valid & ~background
        return np.asarray(foreground, dtype=bool)

    def _initialise(self, gray: U8) -> None:
        h, w = gray.shape
        pick = self._rng.integers(0, len(_NEIGHBOURS), size=(self.n_samples, h, w))
        off = _NEIGHBOURS[pick]  # (N, H, W, 2)
        ys = np.clip(np.arange(h)[None, :, None] + off[..., 0], 0, h - 1)
        xs = np.clip(np.arange(w)[None, None, :] + off[..., 1], 0, w - 1)
        self._samples = np.ascontiguousarray(gray[ys, xs])

    def _update(self, gray: U8, background: BoolMask) -> None:
        assert self._samples is not None
        h, w = gray.shape
        n = h * w
        flat_samples = self._samples.reshape(self.n_samples, n)
        flat_gray = gray.reshape(n)
        flat_bg = background.reshape(n)
        # own model, probability 1/phi per background pixel
        lottery = self._rng.integers(0, self.subsampling, size=n, dtype=self._lottery_dtype)
        own = np.flatnonzero(flat_bg & (lottery == 0))
        k = self._rng.integers(0, self.n_samples, size=own.size)
        flat_samples[k, own] = flat_gray[own]
        # spatial propagation into a random 8-neighbour, independent draw
        lottery = self._rng.integers(0, self.subsampling, size=n, dtype=self._lottery_dtype)
        src = np.flatnonzero(flat_bg & (lottery == 0))
        off = _NEIGHBOURS[self._rng.integers(0, len(_NEIGHBOURS), size=src.size)]
        ty = np.clip(src // w + off[:, 0], 0, h - 1)
        tx = np.clip(src % w + off[:, 1], 0, w - 1)
        k = self._rng.integers(0, self.n_samples, size=src.size)
        flat_samples[k, ty * w + tx] = flat_gray[src]
