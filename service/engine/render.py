"""Full-resolution rendering of the applied warp, with a border policy.

The output has the input's size and channels; ``warp`` (3, 3) float64 maps input px to
output px (``FrameResult.warp``). Border policies (:class:`BorderMode`):

- BLACK: zeros where the warped input has no pixels;
- REPLICATE: the input's edge pixels extended;
- KEEP: the previous output's pixels persist there (black on the first frame or after
  a size change).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from service.arrays import U8 as Image
from service.engine.config import BorderMode
from service.engine.lens import Lens
from service.engine.sensor import Geometry

_FLAGS = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP


Sensor = Lens | Geometry | None
"""What the warp acts after: nothing (sensor px), a lens (ideal px), or the frame's whole
sensor geometry (``sensor.Geometry``: lens, rolling-shutter rows, post)."""


class Warper(Protocol):
    """Renders ``frame`` under ``warp`` (input px -> output px; with a lens or a geometry,
    ideal px of the frame's pose -> output px: the output is the undistorted, rolling-
    shutter corrected view, in one remap)."""

    def render(self, frame: Image, warp: NDArray[np.float64], sensor: Sensor = None) -> Image: ...

    def reset(self) -> None:
        """Forget any state carried between frames (new reference, new size)."""
        ...


def _warp(
    frame: Image, warp: NDArray[np.float64], border: int, dst: Image | None, sensor: Sensor
) -> Image:
    if isinstance(sensor, Geometry):
        if not sensor.plain:
            return sensor.render(frame, warp, border, dst)
        sensor = sensor.lens
    lens = sensor
    h, w = frame.shape[:2]
    inv = np.linalg.inv(warp)  # output px -> input px, the map warpPerspective samples
    src = frame[:, :, 0] if frame.ndim == 3 and frame.shape[2] == 1 else frame
    if dst is not None:
        dst = dst.reshape(src.shape)
    if lens is None:
        out = cv2.warpPerspective(src, inv, (w, h), dst=dst, flags=_FLAGS, borderMode=border)
    else:
        rmap = lens.remap_map(np.asarray(inv, dtype=np.float64), (w, h), proc=False)
        out = cv2.remap(src, rmap, None, cv2.INTER_LINEAR, dst=dst, borderMode=border)
    return np.asarray(out, dtype=np.uint8).reshape(frame.shape)


class BorderWarper:
    """BLACK / REPLICATE: a stateless cv2.warpPerspective with that border mode."""

    def __init__(self, border: int) -> None:
        self._border = border

    def render(self, frame: Image, warp: NDArray[np.float64], sensor: Sensor = None) -> Image:
        return _warp(frame, warp, self._border, None, sensor)

    def reset(self) -> None:
        return None


class KeepWarper:
    """KEEP: warp onto a copy of the previous output with a transparent border."""

    def __init__(self) -> None:
        self._prev: Image | None = None

    def render(self, frame: Image, warp: NDArray[np.float64], sensor: Sensor = None) -> Image:
        prev = self._prev
        # a copy: the array returned for the previous frame must not change under the caller
        fresh = prev is None or prev.shape != frame.shape
        dst = np.zeros_like(frame) if fresh or prev is None else prev.copy()
        out = _warp(frame, warp, cv2.BORDER_TRANSPARENT, dst, sensor)
        self._prev = out
        return out

    def reset(self) -> None:
        self._prev = None


WARPERS: dict[BorderMode, Callable[[], Warper]] = {
    BorderMode.BLACK: lambda: BorderWarper(cv2.BORDER_CONSTANT),
    BorderMode.REPLICATE: lambda: BorderWarper(cv2.BORDER_REPLICATE),
    BorderMode.KEEP: KeepWarper,
}


def make_warper(border: BorderMode) -> Warper:
    """The renderer of a border policy."""
    return WARPERS[border]()
