"""The output view of a stabilizer at processing resolution: what every measure looks at.

The measures are computed on the *output* video, i.e. every input frame warped by the
applied warp ``W_i`` (``FrameResult.warp``: input full-res px -> output px, output canvas
of the input's size). :class:`MetricWarper` produces that view at the *processing
resolution* (default 576 px wide, grayscale; size and full <-> processing conjugation as
in docs/CONVENTIONS.md, pixel-centre exact: ``service.engine.geometry.Scaling``): it
downsizes the input (INTER_AREA) and warps it with the conjugated warp ``A W_i A^-1``
(INTER_LINEAR, black border), together with the validity mask (pixels whose four bilinear
taps all come from inside the input). Downsizing before warping instead of after changes
the result only by interpolation order, and it is independent of the border policy of
the renderer. With a frame's sensor geometry (``FrameResult.geometry``: lens, rolling-
shutter rows; docs/CONVENTIONS.md, "The applied map") the view is that whole map, by one
remap of the downsized input; without one (or a plain one without lens) it is the warp.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from service.arrays import F64, U8, BoolMask
from service.engine.geometry import Scaling
from service.engine.image import downsize, proc_size
from service.engine.sensor import Geometry

PROC_WIDTH = 576
"""Default processing width of the measures, px (the engine's default too)."""


@dataclass(frozen=True, slots=True)
class WarpedFrame:
    """One output frame at processing resolution: gray (h, w) uint8, valid (h, w) bool."""

    gray: U8
    valid: BoolMask


class MetricWarper:
    """Renders the output view of (input frame, applied warp) at processing resolution.

    ``full_size``: (W, H) of the input frames, px. ``proc_width``: processing width, px;
    ``proc``: the processing size (w, h) itself, when the caller's small images have one.
    """

    def __init__(
        self,
        full_size: tuple[int, int],
        proc_width: int = PROC_WIDTH,
        proc: tuple[int, int] | None = None,
    ) -> None:
        self.full_size = (int(full_size[0]), int(full_size[1]))
        self.proc_size = proc or proc_size(*self.full_size, proc_width)
        self.scaling = Scaling(self.full_size, self.proc_size)
        self.scale = self.proc_size[0] / self.full_size[0]  # s: full px -> proc px (x)
        self._ones = np.full((self.proc_size[1], self.proc_size[0]), 255, dtype=np.uint8)

    def to_proc(self, warp: F64) -> F64:
        """Conjugate a full-res warp to processing resolution: ``A W A^-1`` (pixel-centre
        exact, docs/CONVENTIONS.md)."""
        return self.scaling.to_proc(np.asarray(warp, dtype=np.float64))

    def downsize(self, frame: U8) -> U8:
        """(H, W[, C]) uint8 full-res input -> (h, w) gray uint8 at processing resolution."""
        if (frame.shape[1], frame.shape[0]) != self.full_size:
            raise ValueError(f"frame size {frame.shape[1::-1]} != {self.full_size}")
        return downsize(frame, self.proc_size)

    def warp_small(
        self, small: U8, warp: F64 | None, geometry: Geometry | None = None
    ) -> WarpedFrame:
        """Warp a :meth:`downsize` d input by the full-res warp ``warp`` ((3, 3), input px ->
        output px; None = identity), conjugated to processing resolution; with a non-plain
        (or lens) ``geometry`` by the whole applied map."""
        if geometry is not None and not (geometry.plain and geometry.lens is None):
            rmap = geometry.proc_map(
                np.eye(3) if warp is None else np.asarray(warp, np.float64),
                self.scaling.a,
                self.proc_size,
            )
            out = cv2.remap(small, rmap, None, cv2.INTER_LINEAR)
            mask = cv2.remap(self._ones, rmap, None, cv2.INTER_LINEAR)
            return WarpedFrame(np.asarray(out, dtype=np.uint8), np.asarray(mask >= 255))
        if warp is None or np.allclose(warp, np.eye(3), atol=1e-12):
            return WarpedFrame(small, np.ones(small.shape, dtype=bool))
        m = self.to_proc(warp)
        out = cv2.warpPerspective(small, m, self.proc_size, flags=cv2.INTER_LINEAR)
        mask = cv2.warpPerspective(self._ones, m, self.proc_size, flags=cv2.INTER_LINEAR)
        return WarpedFrame(np.asarray(out, dtype=np.uint8), np.asarray(mask >= 255))

    def __call__(
        self, frame: U8, warp: F64 | None, geometry: Geometry | None = None
    ) -> WarpedFrame:
        """frame: (H, W[, 3]) uint8 input at full resolution; warp: (3, 3) input -> output px
        (None = identity); geometry: the frame's sensor geometry (see :meth:`warp_small`).
        Returns the warped gray view and its valid mask."""
        return self.warp_small(self.downsize(frame), warp, geometry)
