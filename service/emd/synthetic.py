"""Synthetic handheld clips with ground truth, for tests and benchmarks (no I/O).

A virtual camera looks at a large texture (a procedural one, or any image the caller
loads, e.g. an orthophoto). Its path is a known smooth trend (a slow pan and sway) plus
known jitter (sums of short sinusoids and noise, in translation and rotation). Frame t is
the texture read through ``M_t`` (frame-t px -> texture px), so the ground truth of the
chained path is ``H_t = M_0^-1 M_t`` (frame t px -> frame 0 px), the stabilizer's S_t.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from service.arrays import Matrix as Mat3
from service.emd.geometry import similarity


def procedural_texture(width: int, height: int, seed: int = 0) -> NDArray[np.uint8]:
    """(height, width, 3) uint8 BGR: multi-scale noise plus random discs and bars (rich in
    SIFT blobs at every scale, no repetition)."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((height, width, 3), np.float32)
    for scale, weight in ((64, 0.6), (16, 0.8), (4, 1.0)):
        small = rng.random((max(2, height // scale), max(2, width // scale), 3)).astype(np.float32)
        acc += weight * cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    img = np.clip(acc / 2.4 * 255.0, 0, 255).astype(np.uint8)
    n_shapes = width * height // 2500
    for _ in range(n_shapes):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        if rng.random() < 0.6:
            cv2.circle(img, (x, y), int(rng.integers(2, 14)), colour, -1, cv2.LINE_AA)
        else:
            dx, dy = (int(v) for v in rng.integers(-30, 31, 2))
            cv2.line(img, (x, y), (x + dx, y + dy), colour, int(rng.integers(1, 5)), cv2.LINE_AA)
    return np.asarray(img, dtype=np.uint8)


@dataclass(frozen=True, slots=True)
class ShakeSpec:
    """A synthetic clip's camera. Sizes px, angles degrees, periods frames.

    pan: px per frame of the smooth trend (x); sway: amplitude px of a slow sine (y, period
    ``sway_period``); jitter: px RMS of the translation jitter per axis; jitter_deg: RMS
    rotation jitter.
    """

    width: int = 640
    height: int = 360
    n_frames: int = 120
    pan: float = 1.5
    sway: float = 20.0
    sway_period: float = 150.0
    jitter: float = 6.0
    jitter_deg: float = 0.4
    seed: int = 0


class ShakyClip:
    """Frames and ground truth of one synthetic handheld clip over ``texture``."""

    def __init__(self, spec: ShakeSpec, texture: NDArray[np.uint8]) -> None:
        self.spec = spec
        self.texture = texture
        n = spec.n_frames
        rng = np.random.default_rng(spec.seed)
        t = np.arange(n, dtype=np.float64)

        def jitter(rms: float) -> NDArray[np.float64]:
            sig = np.zeros(n)
            for period in rng.uniform(3.0, 12.0, 4):
                sig += math.sqrt(2.0) * np.sin(2 * math.pi * t / period + rng.uniform(0, 6.3))
            sig = sig / 2.0 + 0.5 * rng.standard_normal(n)
            return rms * sig / max(float(np.sqrt((sig**2).mean())), 1e-9)

        #: (N, 3) the smooth trend: x, y (px, texture) and angle (rad)
        self.trend = np.column_stack(
            [spec.pan * t, spec.sway * np.sin(2 * math.pi * t / spec.sway_period), 0.0 * t]
        )
        #: (N, 3) the jitter added to the trend
        self.shake = np.column_stack(
            [jitter(spec.jitter), jitter(spec.jitter), np.radians(jitter(spec.jitter_deg))]
        )
        th, tw = texture.shape[:2]
        pos = self.trend[:, :2] + self.shake[:, :2]
        lo, hi = pos.min(axis=0), pos.max(axis=0)
        if tw < hi[0] - lo[0] + 1.2 * spec.width or th < hi[1] - lo[1] + 1.2 * spec.height:
            raise ValueError(f"texture {tw}x{th} is too small for this clip")
        #: texture px of the frame centre at pose (0, 0): the poses' range is centred
        self._origin = np.array([tw / 2.0, th / 2.0]) - (lo + hi) / 2.0

    def _texture_map(self, pose: NDArray[np.float64]) -> Mat3:
        """M: frame px -> texture px for a pose (x, y, angle) of the camera."""
        c = np.array([(self.spec.width - 1) / 2.0, (self.spec.height - 1) / 2.0])
        shift = self._origin + pose[:2] - c
        return similarity(1.0, float(pose[2]), c, shift)

    def to_texture(self, t: int) -> Mat3:
        """(3, 3) frame-t px -> texture px."""
        return self._texture_map(self.trend[t] + self.shake[t])

    def frame(self, t: int) -> NDArray[np.uint8]:
        """(H, W, 3) uint8 BGR frame t."""
        m = self.to_texture(t)
        out = cv2.warpPerspective(
            self.texture,
            m,
            (self.spec.width, self.spec.height),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REFLECT,
        )
        return np.asarray(out, dtype=np.uint8)

    def path(self, t: int) -> Mat3:
        """Ground truth S_t: (3, 3) frame-t px -> frame-0 px."""
        out = np.linalg.inv(self.to_texture(0)) @ self.to_texture(t)
        return np.asarray(out / out[2, 2], dtype=np.float64)

    def smooth_path(self, t: int) -> Mat3:
        """The trend alone (no jitter) as a path: virtual frame t px -> frame-0 px."""
        out = np.linalg.inv(self.to_texture(0)) @ self._texture_map(self.trend[t])
        return np.asarray(out / out[2, 2], dtype=np.float64)
