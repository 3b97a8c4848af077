"""Raised structures: flat roofs on planes above the ground (parallax).

A building is an oriented rectangle on the ground (centre, unit axis, half sizes, metres)
raised to a height; its roof is the plane ``Z = -height`` (world Z points into the ground)
textured with the ground image beneath it, its walls are vertical. Buildings never overlap
each other or the roads (cars never drive under a roof).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from service.arrays import F64, BoolMask


@dataclass(frozen=True)
class Buildings:
    """``centres``: (m, 2) m; ``axes``: (m, 2) unit vectors of each rectangle's first side;
    ``half``: (m, 2) half length and half width, m; ``heights``: (m,) m above the ground."""

    centres: F64
    axes: F64
    half: F64
    heights: F64

    def __len__(self) -> int:
        return len(self.heights)

    @property
    def radii(self) -> F64:
        """(m,) circumscribed radius of each footprint, m."""
        return np.asarray(np.hypot(self.half[:, 0], self.half[:, 1]), dtype=np.float64)

    def local(self, b: int, xy: NDArray[np.floating]) -> tuple[F64, F64]:
        """Coordinates of points (..., 2) in building b's frame (along, across), m."""
        d0 = xy[..., 0] - self.centres[b, 0]
        d1 = xy[..., 1] - self.centres[b, 1]
        ax = self.axes[b]
        return d0 * ax[0] + d1 * ax[1], -d0 * ax[1] + d1 * ax[0]

    def inside(self, b: int, xy: NDArray[np.floating], margin: float = 0.0) -> BoolMask:
        """(...,) bool: points (..., 2) within building b's footprint grown by ``margin``."""
        u, v = self.local(b, xy)
        hx, hy = self.half[b] + margin
        return np.asarray((np.abs(u) <= hx) & (np.abs(v) <= hy), dtype=np.bool_)

    def edge_distance(self, b: int, xy: NDArray[np.floating]) -> F64:
        """(...,) distance (m) of inside points to the footprint's nearest side."""
        u, v = self.local(b, xy)
        hx, hy = self.half[b]
        return np.asarray(np.minimum(hx - np.abs(u), hy - np.abs(v)), dtype=np.float64)

    def corners(self, b: int) -> F64:
        """(4, 2) footprint corners, m."""
        ax = self.axes[b]
        nx = np.array([-ax[1], ax[0]])
        hx, hy = self.half[b]
        signs = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64)
        out = self.centres[b] + signs[:, :1] * hx * ax + signs[:, 1:] * hy * nx
        return np.asarray(out, dtype=np.float64)


def place_buildings(
    rng: np.random.Generator,
    half_extent: tuple[float, float],
    cover: float,
    heights: tuple[float, float],
    sizes: tuple[float, float],
    road_polylines: Sequence[F64],
    road_clear_m: float = 7.0,
) -> Buildings:
    """Buildings covering about ``cover`` of the box ``|X| <= hx, |Y| <= hy`` (m): oriented
    rectangles with sides in ``sizes`` (m) and heights in ``heights`` (m), kept
    ``road_clear_m`` from every road centre line and 1.5 m from each other (rejection
    sampling on a 0.5 m occupancy raster)."""
    hx, hy = half_extent
    res = 0.5
    gw, gh = math.ceil(2 * hx / res), math.ceil(2 * hy / res)
    occupied = np.zeros((gh, gw), np.uint8)

    def to_px(p: F64) -> NDArray[np.int32]:
        return np.asarray(np.rint((p + np.array([hx, hy])) / res * 16.0), dtype=np.int32)

    clear_px = max(round(2 * road_clear_m / res), 1)
    for line in road_polylines:
        cv2.polylines(occupied, [to_px(line)], False, 1, clear_px, cv2.LINE_8, 4)
    target = cover * (2 * hx) * (2 * hy)
    centres, axes, halves, hs = [], [], [], []
    area = 0.0
    for _ in range(4000):
        if area >= target:
            break
        c = rng.uniform([-hx, -hy], [hx, hy])
        length, width = sorted(rng.uniform(sizes[0], sizes[1], 2), reverse=True)
        ang = rng.uniform(0.0, math.pi)
        ax = np.array([math.cos(ang), math.sin(ang)])
        cand = Buildings(c[None], ax[None], np.array([[length / 2, width / 2]]), np.zeros(1))
        quad = to_px(cand.corners(0))
        grown = Buildings(c[None], ax[None], cand.half + 1.5, np.zeros(1))
        probe = np.zeros_like(occupied)
        cv2.fillConvexPoly(probe, to_px(grown.corners(0)), 1, cv2.LINE_8, 4)
        if np.any(probe & occupied):
            continue
        cv2.fillConvexPoly(occupied, quad, 1, cv2.LINE_8, 4)
        centres.append(c)
        axes.append(ax)
        halves.append([length / 2, width / 2])
        hs.append(rng.uniform(heights[0], heights[1]))
        area += length * width
    if not centres:
        return Buildings(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
    order = np.argsort(hs)[::-1]  # tallest first: the first roof a ray meets wins
    return Buildings(
        np.asarray(centres)[order],
        np.asarray(axes)[order],
        np.asarray(halves, dtype=np.float64)[order],
        np.asarray(hs, dtype=np.float64)[order],
    )
