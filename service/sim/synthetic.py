"""Synthetic ground-truth clips: a hovering camera over a textured ground plane.

Geometry (all lengths in metres, angles in radians internally):

- World frame: the ground is the plane ``Z = 0``; ``X`` points right and ``Y`` down in the
  texture image, so ``Z = X x Y`` points *into* the ground. The camera hovers at
  ``C = (cx, cy, -h)`` with ``h > 0`` its altitude.
- Camera: pinhole, square pixels, focal ``f = (W / 2) / tan(fov / 2)`` px, principal point at
  the image centre ``((W - 1) / 2, (H - 1) / 2)``. A world point ``P`` maps to camera
  coordinates ``R (P - C)`` with ``R = Rz(yaw) Ry(roll) Rx(pitch)``; at ``R = I`` the camera
  looks straight down with image x along ground X and image y along ground Y.
- For a ground point ``(X, Y, 0)`` this gives the plane-induced homography
  ``G_i = K R_i [[1, 0, -cx], [0, 1, -cy], [0, 0, h]]`` (ground metres -> frame-i pixels), and
  the ground truth of the clip ``H_i = G_0 G_i^-1`` (frame-i pixels -> frame-0 pixels).
- The texture covers the ground with square texels of ``texel_m`` metres; the camera is placed
  so that no frame ever sees outside it (checked on every frame's footprint).

Every random quantity (camera path, cars, noise, flicker, exposure) is drawn in ``__init__``
from the seed, so ``frame(i)`` is a pure function of ``(config, i)``: random access equals
iteration and the same seed gives identical bytes.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]

_CAR_COLOURS = np.array(
    [
        (235, 235, 235),
        (30, 30, 32),
        (128, 128, 130),
        (185, 185, 190),
        (40, 40, 170),
        (150, 70, 30),
        (60, 110, 60),
        (40, 150, 220),
    ],
    dtype=np.float64,
)
_SHADOW = (28.0, 30.0, 34.0)
_NOISE_BANKS = 4
_NOISE_PAD = 32


@dataclass(frozen=True)
class SceneConfig:
    """Parameters of one synthetic clip. Lengths in metres, angles in degrees, times in s.

    Camera motion = slow wind drift (Ornstein-Uhlenbeck on position, std ``drift_m``, time
    constant ``drift_tau_s``; altitude std ``altitude_std_m``), sway (OU on roll/pitch, std
    ``sway_deg``), vibration jitter (fast AR(1) rotations, std ``jitter_deg``, correlation
    time ``jitter_tau_s``), slow yaw wander (OU, ``yaw_std_deg``) plus ``yaw_events`` smooth yaw
    turns of ``yaw_event_deg`` over ``yaw_event_s``, ``altitude_events`` smooth altitude
    changes of ``altitude_event_frac`` x altitude, and ``gusts`` wind pushes of ``gust_m``
    (with a tilt of ``gust_tilt_deg``) rising over ``gust_s`` and decaying over 3 x that.

    ``ground_width_m``: ground width seen by the reference (frame 0, nadir) view; it sets the
    scale of the cars. ``texels_per_px``: texture density at the reference view for the
    procedural texture (a caller texture is used at that density when large enough, else
    stretched to fit: see ``SyntheticClip.texels_per_px``). ``texture``: optional (h, w, 3)
    BGR or (h, w) gray uint8 ground image (e.g. a real orthophoto); None = procedural.
    ``noise``: sensor noise std in 8-bit DN. ``flicker``: relative brightness amplitude.
    ``exposure_events``: auto-exposure swings, each a smooth brightness pulse of relative size
    up to ``exposure_event_gain`` (random sign) lasting ``exposure_event_s``.
    """

    width: int = 1920
    height: int = 1080
    n_frames: int = 3000
    fps: float = 25.0
    seed: int = 0
    fov_deg: float = 60.0
    ground_width_m: float = 120.0
    texels_per_px: float = 1.0
    texture: U8 | None = field(default=None, compare=False, repr=False)
    n_cars: int = 24
    n_roads: int = 4
    n_loops: int = 1
    car_speed_mps: tuple[float, float] = (4.0, 14.0)
    noise: float = 2.0
    flicker: float = 0.0
    drift_m: float = 1.0
    drift_tau_s: float = 10.0
    altitude_std_m: float = 0.3
    sway_deg: float = 0.25
    sway_tau_s: float = 3.0
    jitter_deg: float = 0.03
    jitter_tau_s: float = 0.04
    yaw_std_deg: float = 0.5
    yaw_tau_s: float = 20.0
    yaw_events: int = 0
    yaw_event_deg: float = 15.0
    yaw_event_s: float = 6.0
    altitude_events: int = 0
    altitude_event_frac: float = 0.1
    altitude_event_s: float = 8.0
    gusts: int = 0
    gust_m: float = 3.0
    gust_tilt_deg: float = 1.0
    gust_s: float = 1.5
    exposure_events: int = 0
    exposure_event_gain: float = 0.35
    exposure_event_s: float = 4.0

    def __post_init__(self) -> None:
        if self.width < 16 or self.height < 16:
            raise ValueError(f"frame size must be at least 16x16, got {self.width}x{self.height}")
        if self.n_frames < 1 or self.fps <= 0.0:
            raise ValueError("n_frames must be >= 1 and fps > 0")
        if not 10.0 <= self.fov_deg <= 120.0:
            raise ValueError(f"fov_deg must be in [10, 120], got {self.fov_deg}")
        if self.ground_width_m <= 0.0 or self.texels_per_px <= 0.0:
            raise ValueError("ground_width_m and texels_per_px must be > 0")
        if min(self.n_cars, self.n_roads, self.n_loops, self.yaw_events) < 0:
            raise ValueError("counts must be >= 0")
        if min(self.altitude_events, self.gusts, self.exposure_events) < 0 or self.noise < 0.0:
            raise ValueError("counts and noise must be >= 0")
        if self.n_cars > 0 and self.n_roads + self.n_loops == 0:
            raise ValueError("cars need at least one road or loop")
        if not 0.0 <= self.flicker < 0.5 or abs(self.altitude_event_frac) >= 0.5:
            raise ValueError("flicker must be in [0, 0.5) and |altitude_event_frac| < 0.5")
        if not 0.0 <= self.exposure_event_gain < 0.9:
            raise ValueError("exposure_event_gain must be in [0, 0.9)")
        if self.sway_deg > 5.0 or self.jitter_deg > 2.0 or self.gust_tilt_deg > 5.0:
            raise ValueError("sway_deg <= 5, jitter_deg <= 2 and gust_tilt_deg <= 5")
        if self.texture is not None:
            tex = self.texture
            ok_shape = tex.ndim == 2 or (tex.ndim == 3 and tex.shape[2] == 3)
            if tex.dtype != np.uint8 or not ok_shape or min(tex.shape[:2]) < 16:
                raise ValueError("texture must be a (h, w, 3) or (h, w) uint8 array, >= 16 px")

    @classmethod
    def calm(cls, **overrides: Any) -> SceneConfig:
        """Light wind, gentle vibration, moderate traffic."""
        base: dict[str, Any] = {"drift_m": 0.8, "sway_deg": 0.2, "jitter_deg": 0.02}
        return cls(**{**base, **overrides})

    @classmethod
    def heavy_traffic(cls, **overrides: Any) -> SceneConfig:
        """Many cars on more roads (foreground-heavy), moderate wind."""
        base: dict[str, Any] = {
            "n_cars": 72,
            "n_roads": 7,
            "n_loops": 2,
            "drift_m": 1.2,
            "jitter_deg": 0.04,
        }
        return cls(**{**base, **overrides})

    @classmethod
    def low_altitude(cls, **overrides: Any) -> SceneConfig:
        """A low hover over a car park: the view is 30 m wide, so slow cars cover a large
        share of it (like the real top-down parking-lot clip), with auto-exposure swings."""
        base: dict[str, Any] = {
            "ground_width_m": 30.0,
            "n_cars": 8,
            "n_roads": 2,
            "n_loops": 0,
            "car_speed_mps": (2.0, 5.0),
            "drift_m": 0.5,
            "altitude_std_m": 0.1,
            "exposure_events": 3,
        }
        return cls(**{**base, **overrides})

    @classmethod
    def windy(cls, **overrides: Any) -> SceneConfig:
        """Gusts, strong sway and vibration, slow yaw turns and an altitude change."""
        base: dict[str, Any] = {
            "drift_m": 2.5,
            "sway_deg": 0.6,
            "jitter_deg": 0.06,
            "gusts": 4,
            "yaw_events": 2,
            "altitude_events": 1,
            "flicker": 0.02,
        }
        return cls(**{**base, **overrides})


def _ou(rng: np.random.Generator, n: int, dt: float, tau: float, std: float, dims: int) -> F64:
    """Ornstein-Uhlenbeck samples, (n, dims), starting at 0, stationary std ``std``."""
    out = np.zeros((n, dims))
    if std <= 0.0 or n < 2:
        return out
    a = math.exp(-dt / max(tau, 1e-6))
    eps = rng.standard_normal((n, dims)) * std * math.sqrt(1.0 - a * a)
    for k in range(1, n):
        out[k] = a * out[k - 1] + eps[k]
    return out


def _smoothstep(x: F64) -> F64:
    c = np.clip(x, 0.0, 1.0)
    return np.asarray(c * c * (3.0 - 2.0 * c), dtype=np.float64)


def _event_times(rng: np.random.Generator, count: int, duration: float) -> F64:
    """Start times of ``count`` events spread over 10%..80% of the clip, sorted (s)."""
    if count == 0:
        return np.zeros(0)
    slots = np.linspace(0.1, 0.8, count + 1)
    return np.asarray(np.sort(rng.uniform(slots[:-1], slots[1:]) * duration), dtype=np.float64)


def _rotation(pitch: float, roll: float, yaw: float) -> F64:
    cx, sx = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(roll), math.sin(roll)
    cz, sz = math.cos(yaw), math.sin(yaw)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    return np.asarray(rz @ ry @ rx, dtype=np.float64)


@dataclass(frozen=True)
class _Road:
    """A two-lane road: straight (centre line through ``origin`` along ``direction``,
    ``length`` m) or a loop (circle of ``radius`` m around ``origin``)."""

    origin: F64
    direction: F64
    length: float
    radius: float  # 0 for straight roads

    def at(self, s: F64, side: F64) -> tuple[F64, F64]:
        """Centre (n, 2) and heading unit vector (n, 2) at arc length s (n,), lane offset side."""
        if self.radius > 0.0:
            r = self.radius + side
            phi = s / self.radius
            c, sn = np.cos(phi), np.sin(phi)
            pos = self.origin + np.stack([r * c, r * sn], axis=-1)
            head = np.stack([-sn, c], axis=-1)
            return pos, head
        u = self.direction
        nrm = np.array([-u[1], u[0]])
        pos = self.origin + (s - self.length / 2.0)[:, None] * u + side[:, None] * nrm
        return pos, np.broadcast_to(u, pos.shape).copy()

    @property
    def period(self) -> float:
        return 2.0 * math.pi * self.radius if self.radius > 0.0 else self.length


class SyntheticClip:
    """A deterministic synthetic hovering-camera clip with exact ground truth.

    ``frame(i)``: (H, W, 3) uint8 BGR. ``homography(i)``: (3, 3) float64, maps frame-i pixels
    to reference (frame 0) pixels, normalised so ``H[2, 2] == 1``. Iterating yields
    ``(frame(i), homography(i))`` for i in ``range(len(clip))``.
    """

    def __init__(self, config: SceneConfig) -> None:
        self.config = config
        cfg = config
        seeds = np.random.SeedSequence(cfg.seed).spawn(5)
        rng_cam, rng_ev, rng_road, rng_car, rng_img = (np.random.default_rng(s) for s in seeds)
        self._w, self._h = cfg.width, cfg.height
        f = (cfg.width / 2.0) / math.tan(math.radians(cfg.fov_deg) / 2.0)
        self.intrinsics: F64 = np.array(
            [[f, 0.0, (cfg.width - 1) / 2.0], [0.0, f, (cfg.height - 1) / 2.0], [0.0, 0.0, 1.0]]
        )
        self.gsd_m = cfg.ground_width_m / cfg.width  # metres per px at the reference view
        self.altitude_m = f * self.gsd_m
        self._ground_to_img = self._camera_path(rng_cam, rng_ev)
        g0 = self._ground_to_img[0]
        inv = np.linalg.inv(self._ground_to_img)
        hs = g0[None] @ inv
        self._homographies: F64 = hs / hs[:, 2:3, 2:3]
        self._roads = self._make_roads(rng_road)
        self._car_pos, self._car_head, self._car_dims, self._car_cols = self._make_cars(rng_car)
        rng_tex, rng_noise, rng_gain = rng_img.spawn(3)
        self._texture, self._texel_m, self._tex_origin = self._make_texture(rng_tex)
        a_inv = np.array(
            [
                [self._texel_m, 0.0, self._tex_origin[0]],
                [0.0, self._texel_m, self._tex_origin[1]],
                [0.0, 0.0, 1.0],
            ]
        )
        self._tex_to_img: F64 = self._ground_to_img @ a_inv
        self._noise_banks, self._noise_idx = self._make_noise(rng_noise)
        self._gain = self._brightness(rng_gain)

    # ---------------------------------------------------------------- public API
    def __len__(self) -> int:
        return self.config.n_frames

    def __iter__(self) -> Iterator[tuple[U8, F64]]:
        for i in range(len(self)):
            yield self.frame(i), self.homography(i)

    def homography(self, i: int) -> F64:
        """(3, 3) float64: frame-i pixels -> reference (frame 0) pixels."""
        return np.array(self._homographies[self._index(i)])

    def ground_to_image(self, i: int) -> F64:
        """(3, 3) float64: ground-plane metres (X, Y) -> frame-i pixels."""
        return np.array(self._ground_to_img[self._index(i)])

    def texture_to_image(self, i: int) -> F64:
        """(3, 3) float64: texture texel coordinates -> frame-i pixels (what ``frame`` warps)."""
        return np.array(self._tex_to_img[self._index(i)])

    @property
    def texels_per_px(self) -> float:
        """Texture texels per image pixel at the reference view (< 1: texture magnified)."""
        return self.gsd_m / self._texel_m

    @property
    def texture_shape(self) -> tuple[int, int]:
        """(height, width) of the ground texture in texels."""
        return (int(self._texture.shape[0]), int(self._texture.shape[1]))

    def background(self, i: int) -> U8:
        """Frame i of the static scene only: (H, W, 3) uint8 BGR, no cars, noise or flicker."""
        return np.asarray(
            cv2.warpPerspective(
                self._texture,
                self._tex_to_img[self._index(i)],
                (self._w, self._h),
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REPLICATE,
            ),
            dtype=np.uint8,
        )

    def foreground_mask(self, i: int) -> NDArray[np.bool_]:
        """(H, W) bool: pixels of frame i covered by a car or its shadow (true movers)."""
        mask = np.zeros((self._h, self._w), dtype=np.uint8)
        self._draw_cars(mask, self._index(i), mask_only=True)
        return mask > 0

    def frame(self, i: int) -> U8:
        """Render frame i: (H, W, 3) uint8 BGR. Costs one warpPerspective plus the cars."""
        i = self._index(i)
        img = self.background(i)
        self._draw_cars(img, i)
        if self._gain[i] != 1.0:
            img = np.asarray(cv2.convertScaleAbs(img, alpha=float(self._gain[i])), np.uint8)
        if self._noise_banks is not None:
            b, oy, ox = (int(v) for v in self._noise_idx[i])
            crop = self._noise_banks[b, oy : oy + self._h, ox : ox + self._w]
            img = np.asarray(cv2.add(img, crop, dtype=cv2.CV_8U), np.uint8)
        return np.asarray(img, dtype=np.uint8)

    # ---------------------------------------------------------------- construction
    def _index(self, i: int) -> int:
        i = int(i)
        if not 0 <= i < self.config.n_frames:
            raise IndexError(f"frame index {i} outside [0, {self.config.n_frames})")
        return i

    def _camera_path(self, rng: np.random.Generator, rng_ev: np.random.Generator) -> F64:
        """Per-frame ground -> image homographies G_i, (n, 3, 3)."""
        cfg, n = self.config, self.config.n_frames
        dt = 1.0 / cfg.fps
        t = np.arange(n) * dt
        # one independent stream per component: changing e.g. jitter_deg keeps the wind path
        r_pos, r_alt, r_sway, r_jit, r_yaw = rng.spawn(5)
        pos = _ou(r_pos, n, dt, cfg.drift_tau_s, cfg.drift_m, 2)
        alt = self.altitude_m + _ou(r_alt, n, dt, cfg.drift_tau_s, cfg.altitude_std_m, 1)[:, 0]
        sway = np.radians(_ou(r_sway, n, dt, cfg.sway_tau_s, cfg.sway_deg, 2))
        jit = np.radians(_ou(r_jit, n, dt, cfg.jitter_tau_s, cfg.jitter_deg, 3))
        yaw = (
            np.radians(_ou(r_yaw, n, dt, cfg.yaw_tau_s, cfg.yaw_std_deg, 1)[:, 0]) + jit[:, 2] * 0.5
        )
        tilt = sway + jit[:, :2]
        for t0 in _event_times(rng_ev, cfg.yaw_events, n * dt):
            sign = rng_ev.choice([-1.0, 1.0])
            yaw += sign * math.radians(cfg.yaw_event_deg) * _smoothstep((t - t0) / cfg.yaw_event_s)
        for t0 in _event_times(rng_ev, cfg.altitude_events, n * dt):
            sign = rng_ev.choice([-1.0, 1.0])
            step = _smoothstep((t - t0) / cfg.altitude_event_s)
            alt *= 1.0 + sign * cfg.altitude_event_frac * step
        for t0 in _event_times(rng_ev, cfg.gusts, n * dt):
            ang = rng_ev.uniform(0.0, 2.0 * math.pi)
            u = np.array([math.cos(ang), math.sin(ang)])
            x = (t - t0) / cfg.gust_s
            bump = np.where(x < 1.0, _smoothstep(x), np.exp(-np.maximum(x - 1.0, 0.0) / 3.0))
            bump = np.where(x < 0.0, 0.0, bump)
            pos += cfg.gust_m * bump[:, None] * u
            # the drone leans into the gust: tilt about the axis perpendicular to the push
            tilt += math.radians(cfg.gust_tilt_deg) * bump[:, None] * np.array([u[1], -u[0]])
        out = np.empty((n, 3, 3))
        k = self.intrinsics
        for i in range(n):
            r = _rotation(float(tilt[i, 0]), float(tilt[i, 1]), float(yaw[i]))
            m = np.array([[1.0, 0.0, -pos[i, 0]], [0.0, 1.0, -pos[i, 1]], [0.0, 0.0, alt[i]]])
            g = k @ r @ m
            out[i] = g / g[2, 2]
        return out

    def _brightness(self, rng: np.random.Generator) -> F64:
        """Per-frame brightness gain (n,): flicker (OU through tanh) x exposure pulses."""
        cfg, n = self.config, self.config.n_frames
        r_flicker, r_events = rng.spawn(2)
        gain = np.ones(n)
        if cfg.flicker > 0.0:
            gain += cfg.flicker * np.tanh(_ou(r_flicker, n, 1.0 / cfg.fps, 1.0, 1.0, 1)[:, 0])
        t = np.arange(n) / cfg.fps
        for t0 in _event_times(r_events, cfg.exposure_events, n / cfg.fps):
            size = cfg.exposure_event_gain * r_events.uniform(0.5, 1.0) * r_events.choice([-1, 1])
            x = np.clip((t - t0) / cfg.exposure_event_s, 0.0, 1.0)
            gain *= 1.0 + size * np.sin(np.pi * x) ** 2
        return gain

    def _footprints(self) -> F64:
        """Ground coordinates (n, 4, 2) in metres of every frame's image corners."""
        w, h = self._w, self._h
        corners = np.array([[-0.5, -0.5, 1.0], [w - 0.5, -0.5, 1.0], [w - 0.5, h - 0.5, 1.0]])
        corners = np.vstack([corners, [-0.5, h - 0.5, 1.0]])
        g = np.linalg.inv(self._ground_to_img) @ corners.T  # (n, 3, 4)
        if np.any(g[:, 2] <= 0.0):
            raise ValueError("camera tilt too large: an image corner does not see the ground")
        return np.asarray(np.transpose(g[:, :2] / g[:, 2:3], (0, 2, 1)), dtype=np.float64)

    def _make_roads(self, rng: np.random.Generator) -> list[_Road]:
        cfg = self.config
        half_w = cfg.ground_width_m / 2.0
        half_h = half_w * cfg.height / cfg.width
        reach = 3.0 * math.hypot(half_w, half_h)
        roads: list[_Road] = []
        for k in range(cfg.n_roads):
            ang = (k / max(cfg.n_roads, 1)) * math.pi + rng.uniform(-0.25, 0.25)
            u = np.array([math.cos(ang), math.sin(ang)])
            nrm = np.array([-u[1], u[0]])
            off = rng.uniform(-0.6, 0.6) * half_h
            roads.append(_Road(nrm * off, u, 2.0 * reach, 0.0))
        for _ in range(cfg.n_loops):
            radius = rng.uniform(0.25, 0.45) * half_h
            centre = np.array([rng.uniform(-0.5, 0.5) * half_w, rng.uniform(-0.4, 0.4) * half_h])
            roads.append(_Road(centre, np.array([1.0, 0.0]), 0.0, radius))
        return roads

    def _make_cars(self, rng: np.random.Generator) -> tuple[F64, F64, F64, F64]:
        """Car centres (n, c, 2) m, headings (n, c, 2), dims (c, 2) (length, width) m,
        colours (c, 3) BGR. Cars of one lane share its speed, so they never collide."""
        cfg, n = self.config, self.config.n_frames
        c = cfg.n_cars
        pos = np.zeros((n, c, 2))
        head = np.zeros((n, c, 2))
        dims = np.zeros((c, 2))
        cols = np.zeros((c, 3))
        if c == 0:
            return pos, head, dims, cols
        t = np.arange(n) / cfg.fps
        lanes = [(r, d) for r in range(len(self._roads)) for d in (-1.0, 1.0)]
        lane_of = np.arange(c) % len(lanes)
        for li, (ri, direction) in enumerate(lanes):
            members = np.flatnonzero(lane_of == li)
            if members.size == 0:
                continue
            road = self._roads[ri]
            speed = rng.uniform(*cfg.car_speed_mps) * direction
            starts = (np.arange(members.size) + rng.uniform(0.0, 0.6, members.size)) * (
                road.period / members.size
            )
            for car, s0 in zip(members, starts, strict=True):
                length = rng.uniform(3.8, 5.0) if rng.random() > 0.1 else rng.uniform(7.0, 11.0)
                dims[car] = (length, rng.uniform(1.7, 2.1) if length < 6.0 else 2.5)
                cols[car] = _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))]
                s = np.mod(s0 + speed * t, road.period)
                p, hd = road.at(s, np.full(n, 1.75 * direction))
                pos[:, car] = p
                head[:, car] = hd * direction
        return pos, head, dims, cols

    def _make_texture(self, rng: np.random.Generator) -> tuple[U8, float, F64]:
        """Texture (h, w, 3) uint8, texel size (m) and ground position (m) of texel (0, 0)."""
        cfg = self.config
        feet = self._footprints().reshape(-1, 2)
        lo, hi = feet.min(axis=0), feet.max(axis=0)
        margin = 4  # texels: bilinear support plus rounding
        want = self.gsd_m / cfg.texels_per_px
        if cfg.texture is None:
            size = np.ceil((hi - lo) / want).astype(int) + 2 * margin
            origin = lo - margin * want
            proc = _procedural_texture(rng, int(size[0]), int(size[1]), want, self, origin)
            return proc, want, origin
        tex: U8 = cfg.texture
        if tex.ndim == 2:
            tex = np.asarray(cv2.cvtColor(tex, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
        th, tw = tex.shape[:2]
        fit = max((hi[0] - lo[0]) / (tw - 2 * margin), (hi[1] - lo[1]) / (th - 2 * margin))
        texel = max(want, fit)
        centre = (lo + hi) / 2.0
        origin = centre - np.array([(tw - 1) / 2.0, (th - 1) / 2.0]) * texel
        return np.ascontiguousarray(tex), float(texel), origin

    def _make_noise(
        self, rng: np.random.Generator
    ) -> tuple[NDArray[np.int8] | None, NDArray[np.int64]]:
        """A few int8 Gaussian noise fields, cropped at per-frame random offsets."""
        cfg, n = self.config, self.config.n_frames
        idx = np.stack(
            [
                rng.integers(0, _NOISE_BANKS, n),
                rng.integers(0, _NOISE_PAD + 1, n),
                rng.integers(0, _NOISE_PAD + 1, n),
            ],
            axis=1,
        )
        if cfg.noise <= 0.0:
            return None, idx
        shape = (_NOISE_BANKS, cfg.height + _NOISE_PAD, cfg.width + _NOISE_PAD, 3)
        banks = np.empty(shape, dtype=np.int8)
        for b in range(_NOISE_BANKS):
            z = rng.standard_normal(shape[1:], dtype=np.float32) * np.float32(cfg.noise)
            banks[b] = np.clip(np.rint(z), -127, 127).astype(np.int8)
        return banks, idx

    def _draw_cars(self, img: U8, i: int, mask_only: bool = False) -> None:
        """Draw the cars of frame i into img (BGR), or their footprint (255) into a mask."""
        if self.config.n_cars == 0:
            return
        pos, head, dims = self._car_pos[i], self._car_head[i], self._car_dims
        side = np.stack([-head[:, 1], head[:, 0]], axis=-1)
        lo = (dims[:, 0] / 2.0)[:, None] * head
        wi = (dims[:, 1] / 2.0)[:, None] * side
        body = np.stack([pos + lo + wi, pos + lo - wi, pos - lo - wi, pos - lo + wi], axis=1)
        front = np.stack(
            [
                pos + 0.25 * lo + 0.8 * wi,
                pos + 0.25 * lo - 0.8 * wi,
                pos - 0.05 * lo - 0.8 * wi,
                pos - 0.05 * lo + 0.8 * wi,
            ],
            axis=1,
        )
        shadow = body + np.array([0.7, 0.5])
        quads = np.concatenate([shadow, body, front], axis=0).reshape(-1, 2)
        g = self._ground_to_img[i]
        ph = np.hstack([quads, np.ones((len(quads), 1))]) @ g.T
        pix = (ph[:, :2] / ph[:, 2:3]).reshape(3, -1, 4, 2)
        fixed = np.rint(pix * 16.0).astype(np.int32)
        w, h = self._w, self._h
        for c in range(self.config.n_cars):
            q = pix[0, c]
            if q[:, 0].max() < -4 or q[:, 1].max() < -4 or q[:, 0].min() > w + 4:
                continue
            if q[:, 1].min() > h + 4:
                continue
            if mask_only:
                for layer in (0, 1):
                    cv2.fillConvexPoly(img, fixed[layer, c], 255, lineType=cv2.LINE_8, shift=4)
                continue
            col = self._car_cols[c]
            dark = tuple(float(v) * 0.35 for v in col)
            for layer, colour in ((0, _SHADOW), (1, tuple(float(v) for v in col)), (2, dark)):
                cv2.fillConvexPoly(img, fixed[layer, c], colour, lineType=cv2.LINE_AA, shift=4)


def _procedural_texture(
    rng: np.random.Generator, w: int, h: int, texel_m: float, clip: SyntheticClip, origin: F64
) -> U8:
    """Ground texture (h, w, 3) uint8 BGR: multi-scale value noise tinted as grass/soil,
    buildings and blobs (trees, bushes), and the clip's roads with lane markings."""
    base = np.zeros((h, w), dtype=np.float32)
    for cell_m, amp in ((40.0, 0.8), (12.0, 0.5), (4.0, 0.35), (1.2, 0.25), (0.4, 0.15)):
        cells = max(round(max(w, h) * texel_m / cell_m), 2)
        gy, gx = max(int(cells * h / max(w, h)), 2), max(int(cells * w / max(w, h)), 2)
        small = rng.standard_normal((gy + 1, gx + 1)).astype(np.float32)
        base += amp * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    base = (base - base.mean()) / (base.std() + 1e-6)
    grass = np.array([60.0, 120.0, 90.0], dtype=np.float32)  # BGR
    soil = np.array([90.0, 130.0, 160.0], dtype=np.float32)
    mix = (np.tanh(base * 0.8)[..., None] + 1.0) / 2.0
    tex = grass * (1 - mix) + soil * mix + (base[..., None] * 18.0)

    def px(p: F64) -> NDArray[np.int32]:
        return np.rint((p - origin) / texel_m * 16.0).astype(np.int32)

    area = w * h * texel_m * texel_m
    n_build = int(area / 900.0)
    for _ in range(n_build):  # buildings: bright/dark rotated rectangles with a roof ridge
        c = origin + rng.uniform(0, 1, 2) * np.array([w, h]) * texel_m
        sx, sy = rng.uniform(6.0, 22.0, 2)
        ang = rng.uniform(0, math.pi)
        box = cv2.boxPoints(((float(c[0]), float(c[1])), (float(sx), float(sy)), math.degrees(ang)))
        colour = tuple(float(v) for v in rng.uniform(60, 230, 3))
        cv2.fillConvexPoly(tex, px(box.astype(np.float64)), colour, cv2.LINE_AA, 4)
        cv2.polylines(
            tex, [px(box.astype(np.float64))], True, (30.0, 30.0, 30.0), 1, cv2.LINE_AA, 4
        )
    for _ in range(int(area / 150.0)):  # trees and bushes: dark blobs
        c = origin + rng.uniform(0, 1, 2) * np.array([w, h]) * texel_m
        r = rng.uniform(0.8, 3.5) / texel_m
        shade = float(rng.uniform(20, 70))
        centre = tuple(int(v) for v in px(c))
        cv2.circle(tex, centre, int(r * 16), (shade, shade + 35, shade + 10), -1, cv2.LINE_AA, 4)
    for road in clip._roads:
        s = np.linspace(0.0, road.period, max(int(road.period / 2.0), 8))
        for side, width_m, colour in ((0.0, 8.0, (70.0, 72.0, 75.0)),):
            p, _ = road.at(s, np.full(s.size, side))
            thick = max(round(width_m / texel_m), 1)
            cv2.polylines(tex, [px(p)], road.radius > 0, colour, thick, cv2.LINE_AA, 4)
        for edge in (-3.7, 3.7):  # solid edge lines
            p, _ = road.at(s, np.full(s.size, edge))
            thick = max(round(0.15 / texel_m), 1)
            cv2.polylines(
                tex, [px(p)], road.radius > 0, (220.0, 220.0, 220.0), thick, cv2.LINE_AA, 4
            )
        dashes = np.arange(0.0, road.period, 9.0)  # dashed centre line: 3 m dash, 6 m gap
        for d in dashes:
            p, _ = road.at(np.array([d, d + 3.0]), np.zeros(2))
            thick = max(round(0.15 / texel_m), 1)
            a, b = (tuple(int(v) for v in px(q)) for q in p)
            cv2.line(tex, a, b, (235.0, 235.0, 235.0), thick, cv2.LINE_AA, 4)
    grain = rng.standard_normal((h, w, 1)).astype(np.float32) * 6.0
    return np.asarray(np.clip(tex + grain, 0, 255), dtype=np.uint8)
