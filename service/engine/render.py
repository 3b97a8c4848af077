"""Full-resolution rendering of the applied warp, with a border policy.

The output has the input's size and channels; ``warp`` (3, 3) float64 maps input px to
output px (``FrameResult.warp``). Border policies (:class:`BorderMode`):

- BLACK: zeros where the warped input has no pixels;
- REPLICATE: the input's edge pixels extended;
- KEEP: the previous output's pixels persist there (black on the first frame or after
  a size change).
- MOSAIC: a registered background of the reference view fills them (:class:`MosaicWarper`):
  what the reference frame and the later frames saw there, movers excluded, blended in
  over a seam like the offline stabilizer's completion.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from service.arrays import U8 as Image
from service.engine.bands import BAND_POOL, shifted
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
    inv = np.asarray(np.linalg.inv(warp), dtype=np.float64)  # output px -> input px
    src = frame[:, :, 0] if frame.ndim == 3 and frame.shape[2] == 1 else frame
    out = np.empty_like(src) if dst is None else dst.reshape(src.shape)
    if lens is not None:
        rmap = lens.remap_map(inv, (w, h), proc=False)

        def remap_band(y0: int, y1: int) -> None:
            part = rmap[y0:y1]
            cv2.remap(src, part, None, cv2.INTER_LINEAR, dst=out[y0:y1], borderMode=border)

        BAND_POOL.rows(h, remap_band)
        return np.asarray(out, dtype=np.uint8).reshape(frame.shape)

    def warp_band(y0: int, y1: int) -> None:
        m, size = shifted(inv, y0), (w, y1 - y0)
        cv2.warpPerspective(src, m, size, dst=out[y0:y1], flags=_FLAGS, borderMode=border)

    BAND_POOL.rows(h, warp_band)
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


def smoothstep(x: NDArray[np.float32]) -> NDArray[np.float32]:
    """3x^2 - 2x^3 on [0, 1] (0 and 1 outside): the blend profile across a seam (the same
    as the offline completion's, ``service.emd.completion``)."""
    c = np.clip(x, 0.0, 1.0)
    return np.asarray(c * c * (3.0 - 2.0 * c), dtype=np.float32)


class MosaicWarper:
    """MOSAIC: the output's lost border is filled from a background of the reference view.

    The live output is rendered in the reference view, so the background needs no
    registration of its own: it is an image in output px, initialised from the first
    output after :meth:`reset` (the reference frame itself, warp = identity) and refreshed
    every ``refresh_every`` frames where the current output is valid and *agrees* with it
    (grey difference at most ``max(agree, 3 x the frame's median difference)``, so a global
    exposure change still agrees): there it moves towards the output at ``rate``. A pixel
    that disagrees is a mover and leaves the background alone, unless it keeps disagreeing
    for ``absorb`` refreshes in a row (a parked car, a changed scene), which replaces it.
    Output pixels the frame does not cover take the background, blended over ``seam_px``
    with the cubic smoothstep of their distance to the uncovered region; pixels the
    background never saw stay black.

    Cost per frame: the one warp of the frame, a valid mask (a filled polygon for a plain
    homography), a distance transform and the composite of the seam band and the hole;
    every ``refresh_every`` frames a few whole-frame OpenCV operations.
    """

    def __init__(
        self,
        seam_px: int = 6,
        refresh_every: int = 4,
        rate: float = 0.25,
        agree: float = 20.0,
        absorb: int = 12,
    ) -> None:
        self.seam_px, self.refresh_every, self.rate = seam_px, refresh_every, rate
        self.agree, self.absorb = agree, absorb
        self._bg: Image | None = None
        self._bg_valid: Image | None = None  # (H, W) uint8, 255 where the background has content
        self._streak: Image | None = None  # (H, W) uint8 refreshes in a row of disagreement
        self._count = 0

    def reset(self) -> None:
        self._bg = self._bg_valid = self._streak = None
        self._count = 0

    def render(self, frame: Image, warp: NDArray[np.float64], sensor: Sensor = None) -> Image:
        src = frame[:, :, 0] if frame.ndim == 3 and frame.shape[2] == 1 else frame
        h, w = src.shape[:2]
        out, valid, edges = self._warp_with_mask(src, warp, sensor)
        if self._bg is None or self._bg.shape != out.shape:
            self._bg = out.copy()
            self._bg_valid = valid.copy()
            self._streak = np.zeros((h, w), np.uint8)
            self._count = 0
            return out.reshape(frame.shape)
        self._count += 1
        self._composite(out, valid, edges)
        if self._count % self.refresh_every == 0:
            self._refresh(out, valid)
        return out.reshape(frame.shape)

    def _warp_with_mask(
        self, src: Image, warp: NDArray[np.float64], sensor: Sensor
    ) -> tuple[Image, Image, NDArray[np.float64] | None]:
        """(output, valid (H, W) uint8 255 where the frame covers the output px, and for a
        plain homography the covered quad's edges as (4, 3) lines ``a x + b y + c`` >= 0
        inside, ``(a, b)`` unit normals: the signed distance to the edge, px)."""
        h, w = src.shape[:2]
        ones = np.full((h, w), 255, np.uint8)
        if isinstance(sensor, Geometry) and sensor.plain:
            sensor = sensor.lens
        if sensor is not None:  # a lens or rolling-shutter rows: the same one remap, twice
            out = _warp(src, warp, cv2.BORDER_CONSTANT, None, sensor)
            cover = _warp(ones, warp, cv2.BORDER_CONSTANT, None, sensor)
            return out, np.where(cover >= 255, 255, 0).astype(np.uint8), None
        plain = _warp(src, warp, cv2.BORDER_CONSTANT, None, None)
        # the input's outermost pixel centres (a bilinear read beyond them mixes in black,
        # which the seam's blend then mostly hides)
        rect = np.array([[0.0, 0.0], [w - 1.0, 0.0], [w - 1.0, h - 1.0], [0.0, h - 1.0]])
        homo = np.column_stack([rect, np.ones(4)]) @ warp.T
        if np.all(homo[:, 2] > 1e-9):
            quad = homo[:, :2] / homo[:, 2:3]
            mask = np.zeros((h, w), np.uint8)
            pts = np.round(quad * 16.0).astype(np.int32).reshape(-1, 1, 2)
            cv2.fillConvexPoly(mask, pts, 255, cv2.LINE_8, 4)
            return np.asarray(plain, dtype=np.uint8), mask, _edge_lines(quad)
        # the frame's plane crosses the horizon: rasterise the mask by warping it
        raw = _warp(ones, warp, cv2.BORDER_CONSTANT, None, None)
        mask = np.where(raw >= 255, 255, 0).astype(np.uint8)
        return np.asarray(plain, dtype=np.uint8), mask, None

    def _band(
        self, valid: Image, edges: NDArray[np.float64] | None
    ) -> tuple[NDArray[np.intp], NDArray[np.float32]]:
        """(flat indices, distance to the uncovered region px) of the output px within
        ``seam_px`` of it (0 in it). With the quad's edges only that band is visited: the
        px outside the quad shrunk by the seam (one polygon fill), the signed distance to the
        nearest edge computed there; otherwise a whole-frame distance transform."""
        h, w = valid.shape
        seam = float(max(self.seam_px, 1))
        if edges is not None:
            inner = _inset(edges, seam)
            if inner is not None:
                core = np.zeros((h, w), np.uint8)
                pts = np.round(inner * 16.0).astype(np.int32).reshape(-1, 1, 2)
                cv2.fillConvexPoly(core, pts, 255, cv2.LINE_8, 4)
                pos = cv2.findNonZero(cv2.bitwise_not(core))
                if pos is None:
                    return np.zeros(0, np.intp), np.zeros(0, np.float32)
                xy = pos.reshape(-1, 2)
                idx = (xy[:, 1].astype(np.intp) * w + xy[:, 0]).astype(np.intp)
                d = xy.astype(np.float64) @ edges[:, :2].T + edges[:, 2]
                dist = np.clip(d.min(axis=1), 0.0, None)
                dist[valid.ravel()[idx] == 0] = 0.0
                return idx, dist.astype(np.float32)
        full = cv2.distanceTransform(valid, cv2.DIST_L2, 3).ravel()
        idx = np.flatnonzero(full < seam)
        return idx, np.asarray(full[idx], dtype=np.float32)

    def _composite(self, out: Image, valid: Image, edges: NDArray[np.float64] | None) -> None:
        """Blend the background into ``out`` (in place) over the hole and the seam band."""
        assert self._bg is not None and self._bg_valid is not None
        idx, dist = self._band(valid, edges)
        if idx.size == 0:
            return
        if self.seam_px > 0:
            alpha = smoothstep(dist / np.float32(self.seam_px))
        else:
            alpha = (dist > 0).astype(np.float32)
        alpha = np.where(self._bg_valid.ravel()[idx] > 0, alpha, np.float32(1.0))
        h, w = valid.shape
        channels = 1 if out.ndim == 2 else out.shape[2]
        flat_out = out.reshape(h * w, channels)
        flat_bg = self._bg.reshape(h * w, channels)
        a = alpha[:, None]
        mixed = a * flat_out[idx].astype(np.float32) + (1.0 - a) * flat_bg[idx]
        flat_out[idx] = np.clip(mixed + 0.5, 0, 255).astype(np.uint8)

    def _refresh(self, out: Image, valid: Image) -> None:
        assert self._bg is not None and self._bg_valid is not None and self._streak is not None
        diff = cv2.absdiff(out, self._bg)
        if diff.ndim == 3:
            diff = cv2.cvtColor(diff, cv2.COLOR_BGR2GRAY)
        both = cv2.bitwise_and(valid, self._bg_valid)
        sample = diff[::8, ::8][both[::8, ::8] > 0]
        thr = max(self.agree, 3.0 * float(np.median(sample))) if sample.size else self.agree
        agree = cv2.bitwise_and(np.where(diff <= thr, 255, 0).astype(np.uint8), both)
        moving = cv2.bitwise_and(both, cv2.bitwise_not(agree))
        streak = cv2.bitwise_and(cv2.add(self._streak, 1), moving)  # 0 where not moving
        absorbed = np.where(streak >= self.absorb, 255, 0).astype(np.uint8)
        blended = cv2.addWeighted(self._bg, 1.0 - self.rate, out, self.rate, 0.0)
        cv2.copyTo(blended, agree, self._bg)
        fresh = cv2.bitwise_or(cv2.bitwise_and(valid, cv2.bitwise_not(self._bg_valid)), absorbed)
        cv2.copyTo(out, fresh, self._bg)
        self._streak = np.asarray(cv2.bitwise_and(streak, cv2.bitwise_not(absorbed)), np.uint8)
        self._bg_valid = np.asarray(cv2.bitwise_or(self._bg_valid, valid), dtype=np.uint8)


def _edge_lines(quad: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """(4, 3) lines ``(a, b, c)`` of a convex quad's edges, unit normal ``(a, b)`` pointing
    inside (``a x + b y + c`` is the signed distance, positive inside); None if degenerate."""
    lines = np.empty((4, 3))
    centre = quad.mean(axis=0)
    for i in range(4):
        p, q = quad[i], quad[(i + 1) % 4]
        n = np.array([p[1] - q[1], q[0] - p[0]])
        norm = float(np.hypot(*n))
        if norm < 1e-9:
            return None
        n /= norm
        c = -float(n @ p)
        if n @ centre + c < 0:
            n, c = -n, -c
        lines[i] = (n[0], n[1], c)
    return lines


def _inset(edges: NDArray[np.float64], d: float) -> NDArray[np.float64] | None:
    """The quad whose edges are ``edges`` moved ``d`` px inwards: (4, 2) vertices (the
    intersections of consecutive moved edges), or None when it collapses."""
    moved = edges.copy()
    moved[:, 2] -= d
    verts = np.empty((4, 2))
    for i in range(4):
        a, b = moved[i - 1], moved[i]
        m = np.array([a[:2], b[:2]])
        if abs(float(np.linalg.det(m))) < 1e-9:
            return None
        verts[i] = np.linalg.solve(m, -np.array([a[2], b[2]]))
    # collapsed: a moved vertex left the original quad
    if np.any(verts @ edges[:, :2].T + edges[:, 2] < d - 1e-6):
        return None
    return verts


WARPERS: dict[BorderMode, Callable[[], Warper]] = {
    BorderMode.BLACK: lambda: BorderWarper(cv2.BORDER_CONSTANT),
    BorderMode.REPLICATE: lambda: BorderWarper(cv2.BORDER_REPLICATE),
    BorderMode.KEEP: KeepWarper,
    BorderMode.MOSAIC: MosaicWarper,
}


def make_warper(border: BorderMode) -> Warper:
    """The renderer of a border policy."""
    return WARPERS[border]()
