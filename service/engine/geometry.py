"""Resolution conjugation and warp-space construction (docs/CONVENTIONS.md).

``Scaling`` moves (3, 3) transforms between full resolution (the input frame) and the
processing resolution the estimators work at. ``SPACES`` builds warp-space elements
for a frame size from a matrix; it is the one place that maps :class:`Space` to a type.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from service.arrays import Matrix
from service.engine.config import Space
from service.engine.warps import (
    CornerHomography,
    RigidWarp,
    Warp,
    apply_matrix,
    image_corners,
)


@dataclass(frozen=True, slots=True)
class Scaling:
    """Pixel-centre-exact scaling between full (W, H) and processing (w, h) resolution.

    ``a`` maps full-res px to proc px the way cv2.resize samples:
    ``x_p = (x_f + 0.5) * w / W - 0.5`` (same for y). A transform estimated at processing
    resolution is used at full resolution as ``a^-1 @ m_proc @ a``.
    """

    full: tuple[int, int]
    proc: tuple[int, int]
    a: Matrix = field(init=False)
    a_inv: Matrix = field(init=False)

    def __post_init__(self) -> None:
        sx = self.proc[0] / self.full[0]
        sy = self.proc[1] / self.full[1]
        a = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "a_inv", np.linalg.inv(a))

    def to_full(self, m_proc: Matrix) -> Matrix:
        """(3, 3) proc-res transform -> the same transform on full-res px."""
        m = self.a_inv @ m_proc @ self.a
        return np.asarray(m / m[2, 2], dtype=np.float64)

    def to_proc(self, m_full: Matrix) -> Matrix:
        """(3, 3) full-res transform -> the same transform on proc-res px."""
        m = self.a @ m_full @ self.a_inv
        return np.asarray(m / m[2, 2], dtype=np.float64)


def _rigid(m: Matrix, w: int, h: int) -> Warp:
    return RigidWarp.from_matrix(m)


def _perspective(m: Matrix, w: int, h: int) -> Warp:
    return CornerHomography.from_matrix(m, w, h)


# Space -> constructor (matrix, frame w, frame h) -> element. Raises ValueError when the
# matrix is not a valid element (degenerate quad, corner behind the horizon, non-finite).
SPACES: dict[Space, Callable[[Matrix, int, int], Warp]] = {
    Space.RIGID: _rigid,
    Space.PERSPECTIVE: _perspective,
}


def identity_warp(space: Space, w: int, h: int) -> Warp:
    """The identity element of ``space`` for a (w, h) frame."""
    return SPACES[space](np.eye(3), w, h)


def corner_offsets(m: Matrix, w: int, h: int) -> NDArray[np.float64]:
    """(4, 2) displacement of the (w, h) image corners TL, TR, BR, BL under (3, 3) ``m``."""
    c = image_corners(w, h)
    return apply_matrix(m, c) - c


def max_corner_distance(a: Matrix, b: Matrix, w: int, h: int) -> float:
    """Largest distance in px between the images of the frame corners under ``a`` and ``b``."""
    c = image_corners(w, h)
    d = apply_matrix(a, c) - apply_matrix(b, c)
    return float(np.hypot(d[:, 0], d[:, 1]).max())
