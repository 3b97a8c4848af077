"""The warp spaces as immutable group value types (paper Sections 3.1, 4.1, 4.2).

Two spaces, one interface (:class:`Warp`):

- :class:`RigidWarp`: the 2D similarity quartet (tx, ty, alpha, s), composed on the
  quartet itself, s != 0 enforced. Filter vector: (tx, ty, alpha, log s).
- :class:`CornerHomography`: a homography stored as the displacement of the 4 corners
  of a fixed (w, h) image (TL, TR, BR, BL). Composition maps the corners through both
  warps and re-solves; interpolation applies one coefficient to all 4 displacements.
  Filter vector: the 8 displacement coordinates.

All matrices are (3, 3) float64, column-vector convention (``B @ A`` = A first, then B),
in full-resolution pixels; directions are in docs/CONVENTIONS.md. Invalid values raise
``ValueError`` at construction; callers that handle untrusted estimates use
``from_matrix`` inside a guard or check :meth:`CornerHomography.is_degenerate`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any, Protocol, Self

import numpy as np
from numpy.typing import NDArray

from service.arrays import F64, Matrix

# A quad counts as degenerate below this share of the reference image's area, or when
# three of its corners are closer to collinear than this (|sin| of the corner angle).
MIN_AREA_RATIO = 1e-3
MIN_CORNER_SIN = 1e-3


class Warp(Protocol):
    """A group element acting on full-resolution pixel coordinates."""

    def compose(self, first: Self) -> Self:
        """``self ∘ first``: apply ``first``, then ``self`` (matrix ``self @ first``)."""
        ...

    def inverse(self) -> Self: ...

    def interpolate(self, other: Self, t: float) -> Self:
        """Point at ``t`` on the path from ``self`` (t=0) to ``other`` (t=1)."""
        ...

    def to_matrix(self) -> Matrix: ...

    def to_vector(self) -> F64:
        """Filter state vector (linear coordinates of the space); identity is all zeros."""
        ...

    def with_vector(self, v: F64) -> Self:
        """An element of the same space (same frame size) from a filter state vector."""
        ...

    def with_matrix(self, m: Matrix) -> Self:
        """An element of the same space (same frame size) from a (3, 3) matrix."""
        ...

    def identity(self) -> Self: ...

    def is_degenerate(self) -> bool: ...


def _check_finite(name: str, *values: float) -> None:
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name}: non-finite parameter")


@dataclass(frozen=True, slots=True)
class RigidWarp:
    """2D similarity: ``p' = s R(alpha) p + (tx, ty)``.

    tx, ty: translation in full-res px; alpha: rotation in radians (y down, so positive
    alpha turns clockwise on screen); s: scale, != 0 (the paper's group condition).
    Matrix: ``[[s cos a, -s sin a, tx], [s sin a, s cos a, ty], [0, 0, 1]]``.
    """

    tx: float = 0.0
    ty: float = 0.0
    alpha: float = 0.0
    s: float = 1.0

    def __post_init__(self) -> None:
        _check_finite("RigidWarp", self.tx, self.ty, self.alpha, self.s)
        if self.s == 0.0:
            raise ValueError("RigidWarp: s must be non-zero")

    # Group operations, computed on the quartet.
    def compose(self, first: RigidWarp) -> RigidWarp:
        c, sn = math.cos(self.alpha), math.sin(self.alpha)
        return RigidWarp(
            tx=self.s * (c * first.tx - sn * first.ty) + self.tx,
            ty=self.s * (sn * first.tx + c * first.ty) + self.ty,
            alpha=_wrap_angle(self.alpha + first.alpha),
            s=self.s * first.s,
        )

    def inverse(self) -> RigidWarp:
        c, sn = math.cos(self.alpha), math.sin(self.alpha)
        inv_s = 1.0 / self.s
        return RigidWarp(
            tx=-inv_s * (c * self.tx + sn * self.ty),
            ty=-inv_s * (-sn * self.tx + c * self.ty),
            alpha=_wrap_angle(-self.alpha),
            s=inv_s,
        )

    def interpolate(self, other: RigidWarp, t: float) -> RigidWarp:
        """Linear in (tx, ty, alpha, log s); the angle takes the short way round."""
        if self.s * other.s < 0:
            raise ValueError("RigidWarp.interpolate: scales of opposite sign")
        da = _wrap_angle(other.alpha - self.alpha)
        log_s = (1 - t) * math.log(abs(self.s)) + t * math.log(abs(other.s))
        return RigidWarp(
            tx=(1 - t) * self.tx + t * other.tx,
            ty=(1 - t) * self.ty + t * other.ty,
            alpha=_wrap_angle(self.alpha + t * da),
            s=math.copysign(math.exp(log_s), self.s),
        )

    def to_matrix(self) -> Matrix:
        c, sn = self.s * math.cos(self.alpha), self.s * math.sin(self.alpha)
        return np.array([[c, -sn, self.tx], [sn, c, self.ty], [0.0, 0.0, 1.0]])

    @classmethod
    def from_matrix(cls, m: Matrix) -> RigidWarp:
        """Nearest similarity to the top-left 2x2 of ``m`` (normalised so m[2,2] = 1).

        The rotation+scale part is the projection of the 2x2 block onto
        ``[[a, -b], [b, a]]``; for a similarity matrix this is exact.
        """
        m = _normalised(m)
        a = 0.5 * (m[0, 0] + m[1, 1])
        b = 0.5 * (m[1, 0] - m[0, 1])
        return cls(tx=float(m[0, 2]), ty=float(m[1, 2]), alpha=math.atan2(b, a), s=math.hypot(a, b))

    def to_vector(self) -> F64:
        return np.array([self.tx, self.ty, self.alpha, math.log(abs(self.s))])

    @classmethod
    def from_vector(cls, v: F64) -> RigidWarp:
        return cls(float(v[0]), float(v[1]), _wrap_angle(float(v[2])), math.exp(float(v[3])))

    def with_vector(self, v: F64) -> RigidWarp:
        return RigidWarp.from_vector(v)

    def with_matrix(self, m: Matrix) -> RigidWarp:
        return RigidWarp.from_matrix(m)

    def identity(self) -> RigidWarp:
        return RigidWarp()

    def is_degenerate(self) -> bool:
        return False  # closed group: s != 0 is enforced at construction


def _wrap_angle(a: float) -> float:
    """Angle in (-pi, pi]."""
    return a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi))


def _normalised(m: Matrix) -> Matrix:
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        raise ValueError("expected a finite (3, 3) matrix")
    if abs(m[2, 2]) < 1e-12:
        raise ValueError("matrix has m[2, 2] == 0")
    return np.asarray(m / m[2, 2], dtype=np.float64)


@functools.lru_cache(maxsize=64)
def _corners_cached(w: int, h: int) -> NDArray[np.float64]:
    c = image_corners(w, h)
    c.setflags(write=False)
    return c


def image_corners(w: int, h: int) -> NDArray[np.float64]:
    """(4, 2) float64 corners TL, TR, BR, BL of a (w, h) image, in pixel-centre coordinates."""
    return np.array([[0.0, 0.0], [w - 1.0, 0.0], [w - 1.0, h - 1.0], [0.0, h - 1.0]])


def apply_matrix(m: NDArray[Any], pts: NDArray[Any]) -> NDArray[np.float64]:
    """Points mapped through homographies: the one owner of ``p' ~ M @ [x, y, 1]^T``.

    m: (3, 3), or (n, 3, 3) for n transforms at once; pts: (N, 2). Returns (N, 2), or
    (n, N, 2) for stacked transforms, float64. Raises ValueError for points at infinity.
    """
    m = np.asarray(m)
    if m.ndim == 3:
        hom = np.einsum("nij,gj->ngi", m[:, :, :2], pts) + m[:, None, :, 2]
    else:
        hom = pts @ m[:, :2].T + m[:, 2]
    wz = hom[..., 2:3]
    if np.any(np.abs(wz) < 1e-12):
        raise ValueError("point mapped to infinity")
    return np.asarray(hom[..., :2] / wz, dtype=np.float64)


def quad_is_degenerate(quad: NDArray[np.float64], ref_area: float) -> bool:
    """True when the (4, 2) quad is not a strictly convex, non-flat, non-tiny tetragon.

    Plain float arithmetic on the 8 coordinates (this runs on every group element built).
    """
    pts = [(float(x), float(y)) for x, y in quad.tolist()]
    if not all(math.isfinite(x) and math.isfinite(y) for x, y in pts):
        return True
    sines = []
    area2 = 0.0
    for k in range(4):
        x0, y0 = pts[k]
        x1, y1 = pts[(k + 1) % 4]
        x2, y2 = pts[(k + 2) % 4]
        ex, ey = x1 - x0, y1 - y0  # edge k: corner k -> corner k+1
        fx, fy = x2 - x1, y2 - y1
        denom = math.hypot(ex, ey) * math.hypot(fx, fy)
        if denom <= 0.0:
            return True
        sines.append((ex * fy - ey * fx) / denom)
        area2 += x0 * y1 - x1 * y0
    # Strictly convex: every turn has the same sign and is far from flat.
    if not (all(v > MIN_CORNER_SIN for v in sines) or all(v < -MIN_CORNER_SIN for v in sines)):
        return True
    return 0.5 * abs(area2) < MIN_AREA_RATIO * ref_area


@dataclass(frozen=True, slots=True, eq=False)
class CornerHomography:
    """A homography as the displacement of the corners of a fixed (w, h) image.

    w, h: the frame size in full-res px. disp: (4, 2) float64, displacement of the
    corners TL, TR, BR, BL (``image_corners(w, h)``) under the homography, in px.
    The matrix is ``cv2.getPerspectiveTransform(corners, corners + disp)``.
    Degenerate quads (non-convex, collinear, tiny) raise ValueError at construction.
    """

    w: int
    h: int
    disp: NDArray[np.float64]
    _matrix: Matrix | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.w < 2 or self.h < 2:
            raise ValueError("CornerHomography: image must be at least 2x2")
        d = np.array(self.disp, dtype=np.float64).reshape(4, 2)
        d.setflags(write=False)
        object.__setattr__(self, "disp", d)
        if quad_is_degenerate(self.quad, float((self.w - 1) * (self.h - 1))):
            raise ValueError("CornerHomography: degenerate quad")

    @property
    def corners(self) -> NDArray[np.float64]:
        """(4, 2) the fixed source corners (a shared read-only array)."""
        return _corners_cached(self.w, self.h)

    @property
    def quad(self) -> NDArray[np.float64]:
        """(4, 2) the corners after the homography."""
        return np.asarray(self.corners + self.disp, dtype=np.float64)

    def _same_frame(self, other: CornerHomography) -> None:
        if (self.w, self.h) != (other.w, other.h):
            raise ValueError("CornerHomography: different frame sizes")

    def compose(self, first: CornerHomography) -> CornerHomography:
        """Map the corners through ``first`` then ``self``, re-solve (paper Section 4.2)."""
        self._same_frame(first)
        quad = apply_matrix(self.to_matrix(), first.quad)
        return CornerHomography(self.w, self.h, quad - self.corners)

    def inverse(self) -> CornerHomography:
        quad = apply_matrix(np.linalg.inv(self.to_matrix()), self.corners)
        return CornerHomography(self.w, self.h, quad - self.corners)

    def interpolate(self, other: CornerHomography, t: float) -> CornerHomography:
        """One coefficient on all four displacements; stays in the group while convex."""
        self._same_frame(other)
        return CornerHomography(self.w, self.h, (1.0 - t) * self.disp + t * other.disp)

    def to_matrix(self) -> Matrix:
        """(3, 3) float64, read-only (solved once per element, then cached)."""
        m = self._matrix
        if m is None:
            m = _rect_to_quad(self.w, self.h, self.quad)
            m.setflags(write=False)
            object.__setattr__(self, "_matrix", m)
        return m

    @classmethod
    def from_matrix(cls, m: Matrix, w: int, h: int) -> CornerHomography:
        m = _normalised(m)
        corners = image_corners(w, h)
        hom = corners @ m[:, :2].T + m[:, 2]
        if np.any(hom[:, 2] <= 1e-9):  # a corner crosses the horizon: not a valid view
            raise ValueError("CornerHomography: corner mapped behind the horizon")
        return cls(w, h, hom[:, :2] / hom[:, 2:3] - corners)

    def to_vector(self) -> F64:
        return np.asarray(self.disp.reshape(8).copy(), dtype=np.float64)

    def with_vector(self, v: F64) -> CornerHomography:
        return CornerHomography(self.w, self.h, np.asarray(v, dtype=np.float64).reshape(4, 2))

    def with_matrix(self, m: Matrix) -> CornerHomography:
        return CornerHomography.from_matrix(m, self.w, self.h)

    def identity(self) -> CornerHomography:
        return CornerHomography(self.w, self.h, np.zeros((4, 2)))

    def is_degenerate(self) -> bool:
        return quad_is_degenerate(self.quad, float((self.w - 1) * (self.h - 1)))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CornerHomography):
            return NotImplemented
        same_size = (self.w, self.h) == (other.w, other.h)
        return same_size and bool(np.array_equal(self.disp, other.disp))

    def __hash__(self) -> int:
        return hash((self.w, self.h, self.disp.tobytes()))


def _rect_to_quad(w: int, h: int, quad: NDArray[np.float64]) -> Matrix:
    """(3, 3) float64 homography with h22 = 1 mapping the corners of a (w, h) image (TL, TR,
    BR, BL, ``image_corners``) onto ``quad``: what ``cv2.getPerspectiveTransform`` solves as
    an 8x8 system, in closed form (Heckbert's square-to-quad, after scaling the image onto
    the unit square), in double precision (OpenCV's Python binding only takes float32
    points, which costs ~1e-4 px at 1080p). It agrees with the 8x8 solve to ~1e-12 px and
    takes a tenth of its time (it runs on every group element a frame builds)."""
    (x0, y0), (x1, y1), (x2, y2), (x3, y3) = quad.tolist()
    dx1, dx2, dy1, dy2 = x1 - x2, x3 - x2, y1 - y2, y3 - y2
    sx, sy = x0 - x1 + x2 - x3, y0 - y1 + y2 - y3
    den = dx1 * dy2 - dx2 * dy1
    if den == 0.0 or not math.isfinite(den):
        raise ValueError("CornerHomography: singular corner system")
    g = (sx * dy2 - dx2 * sy) / den
    k = (dx1 * sy - sx * dy1) / den
    iw, ih = 1.0 / (w - 1.0), 1.0 / (h - 1.0)
    return np.array(
        [
            [(x1 - x0 + g * x1) * iw, (x3 - x0 + k * x3) * ih, x0],
            [(y1 - y0 + g * y1) * iw, (y3 - y0 + k * y3) * ih, y0],
            [g * iw, k * ih, 1.0],
        ]
    )


__all__ = [
    "CornerHomography",
    "RigidWarp",
    "Warp",
    "apply_matrix",
    "image_corners",
    "quad_is_degenerate",
]
