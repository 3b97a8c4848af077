"""Cheap online quality measures of a feed's stabilized output (the paper's Section 5.3).

Both run on a small grayscale rendition of the output (about ``width`` px wide): the input's
small grey image (the engine's processing image when there is one) warped by the
applied warp, scaled. That is the full-resolution output downscaled, up to resampling,
for a fraction of a millisecond per frame at any input size:

- mpvd: mean absolute grey-level difference between consecutive output frames, only
  where both frames hold warped input pixels (0..255, lower is steadier).
- fd: median displacement, in full-resolution px, of Shi-Tomasi corners tracked by
  pyramidal LK from the reference output frame to the current output frame, using the
  best 100 of 200 points by LK error (lower is better registered). Measured every
  ``fd_every`` frames.
"""

from __future__ import annotations

import math

from service.arrays import F64, U8
from service.engine.image import downsize
from service.quality.measures import FrameDisplacement, StreamingMpvd
from service.quality.view import MetricWarper


class FeedQualityMeter:
    """Per-feed mpvd / fd state, built on :mod:`service.quality` (the same warping, mpvd
    and fd code as the benchmarks, on a smaller image). Not thread-safe: one feed thread
    owns it."""

    def __init__(self, width: int = 320, fd_every: int = 10) -> None:
        self.width = width
        self.fd_every = fd_every
        self._warper: MetricWarper | None = None
        self._mpvd = StreamingMpvd()
        self._fd: FrameDisplacement | None = None
        self._count = 0

    def reset(self) -> None:
        """Forget both the previous and the reference frame (new reference / new size)."""
        self._mpvd.reset()
        self._fd = None
        self._count = 0

    def small_gray(self, image: U8) -> U8:
        """``image`` (any size, grey or colour uint8) as grey, about ``width`` wide: divided
        by the whole factor nearest to ``w / width`` (never upsampled). A whole factor takes
        OpenCV's fast area path: the engine's 576x324 processing image to 288x162 in 0.02
        ms, where 320x180 took 0.4-0.8 ms, on every frame of every feed."""
        h, w = image.shape[:2]
        step = max(1, round(w / self.width))
        return downsize(image, (max(1, w // step), max(1, h // step)))

    def update(
        self, small_input: U8, warp: F64, input_size: tuple[int, int]
    ) -> tuple[float | None, float | None]:
        """Feed one frame; returns (mpvd, fd), each None when not measurable.

        small_input: (h, w) uint8 grey input frame, scaled down from input_size (see
        :meth:`small_gray`); warp: (3, 3) full-res input px -> output px;
        input_size: (W, H) of the input frame, px.
        """
        h, w = small_input.shape[:2]
        warper = self._warper
        if warper is None or warper.full_size != input_size or warper.proc_size != (w, h):
            warper = self._warper = MetricWarper(input_size, proc=(w, h))
            self.reset()
        view = warper.warp_small(small_input, warp)

        value = self._mpvd.update(view.gray, view.valid)
        mpvd = None if math.isnan(value) else value

        fd: float | None = None
        if self._fd is None:
            self._fd = FrameDisplacement(view.gray, view.valid, px_scale=1.0 / warper.scale)
            fd = 0.0
        elif self._count % self.fd_every == 0:
            measured = self._fd(view.gray, view.valid)
            fd = None if math.isnan(measured) else measured
        self._count += 1
        return mpvd, fd
