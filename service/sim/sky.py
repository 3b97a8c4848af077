"""The sky-hard effects of a :class:`~service.sim.synthetic.SyntheticClip`, per frame.

The sensor render (when ``SceneConfig.maps_needed``): per sub-exposure, the ground maps of
:mod:`service.sim.render`, roofs and walls composited into them, one ``cv2.remap`` of the
texture, cars projected through the same sensor model; motion blur is the mean of the
sub-exposures. Then the light: cloud shadows (ground coordinates), the occluder, the
global gain (flicker x exposure pulses x illumination swing x exposure steps x
``light_gain``), sensor noise, blank frames; and last the stream compression.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
from numpy.typing import NDArray

from service.arrays import F32, F64, U8, BoolMask
from service.sim.codec import GopCodec
from service.sim.imu import Calibration, ImuLog, simulate_imu
from service.sim.lens import distort, is_monotone, pixels_to_rays
from service.sim.photometric import (
    BLANK_KINDS,
    CloudShadows,
    FrameNoise,
    Occluder,
    blank_frame,
    exposure_steps,
    illumination_swing,
    runs,
    shot_noise_lut,
)
from service.sim.render import GroundMaps, SensorGrid, rays_to_plane
from service.sim.structures import Buildings, place_buildings

if TYPE_CHECKING:
    from service.sim.synthetic import SyntheticClip


EFFECT_STREAMS = (
    "vibration",
    "drift",
    "buildings",
    "blanks",
    "occluders",
    "illumination",
    "clouds",
    "steps",
    "noise",
    "imu",
)
_OCCLUDER_ALPHA = 0.02  # opacity above which a pixel counts as occluded
_WALL_SHADE, _PARAPET_M = 0.45, 0.4
_NOISE_SCALE = 16.0
"""The shot-noise path's unit Gaussian, as int8: 16 steps a sigma."""


@dataclass(frozen=True)
class FrameMasks:
    """(H, W) bool masks of frame i at mid-exposure: ``cars`` (and their shadows, hidden
    parts excluded), ``structures`` (roofs and walls), ``occluder``; ``blank``: the frame
    shows nothing of the scene."""

    cars: BoolMask
    structures: BoolMask
    occluder: BoolMask
    blank: bool

    @property
    def ground(self) -> BoolMask:
        """Pixels that show the static ground plane."""
        if self.blank:
            return np.zeros_like(self.cars)
        return np.asarray(~(self.cars | self.structures | self.occluder), dtype=np.bool_)


def sensor_footprints(clip: SyntheticClip) -> F64:
    """(n, 60, 2) ground points (m) seen by the sensor's border (20 samples on its edges) at
    their row times and at both ends of the exposure: what the texture must cover."""
    cfg = clip.config
    w, h = cfg.width, cfg.height
    line_x = np.linspace(-0.5, w - 0.5, 5)
    line_y = np.linspace(-0.5, h - 0.5, 5)
    pts = np.vstack(
        [
            np.column_stack([line_x, np.full(5, -0.5)]),
            np.column_stack([line_x, np.full(5, h - 0.5)]),
            np.column_stack([np.full(5, -0.5), line_y]),
            np.column_stack([np.full(5, w - 0.5), line_y]),
        ]
    )
    rays = pixels_to_rays(pts, clip.intrinsics, clip.distortion)  # (20, 2)
    offsets = np.array([-0.5, 0.0, 0.5]) * cfg.exposure_s
    row_dt = cfg.readout_s * np.clip(pts[:, 1], 0.0, h - 1) / h
    out = np.empty((cfg.n_frames, len(pts) * len(offsets), 2))
    chunk = 2048
    for a in range(0, cfg.n_frames, chunk):
        t_frames = np.arange(a, min(a + chunk, cfg.n_frames)) / cfg.fps
        times = t_frames[:, None, None] + row_dt[None, :, None] + offsets[None, None, :]
        r = np.broadcast_to(rays[None, :, None, :], (*times.shape, 2))
        times = np.ascontiguousarray(times)
        xy, s = rays_to_plane(clip.path, np.ascontiguousarray(r), times)
        if np.any(s <= 0.0):
            raise ValueError("camera tilt too large: a sensor edge does not see the ground")
        out[a : a + len(t_frames)] = xy.reshape(len(t_frames), -1, 2)
    return out


def ground_to_sensor(
    clip: SyntheticClip, i: int, offset: float, xy: F64, r_max: float = math.inf
) -> F64:
    """Sensor px (N, 2) of ground points (N, 2) m in frame i (sub-exposure ``offset`` s):
    the row whose pose sees the point there (fixed point in the row time) and the lens.
    Points whose ideal ray is further than ``r_max`` (normalised) from the axis, or behind
    the camera, come out far off the sensor (the lens polynomial folds back out there)."""
    cfg = clip.config
    k = clip.intrinsics
    n = len(xy)
    hom = np.column_stack([xy, np.ones(n)])
    y = np.full(n, (cfg.height - 1) / 2.0)
    px = np.zeros((n, 2))
    for _ in range(8 if cfg.readout_s > 0.0 else 1):
        t = clip.frame_time(i) + offset + cfg.readout_s * y / cfg.height
        y_prev = y
        q = np.einsum("nij,nj->ni", clip.path.ground_to_image(t, k), hom)
        ok = q[:, 2] > 0.0
        ideal = np.column_stack(
            [(q[:, 0] / q[:, 2] - k[0, 2]) / k[0, 0], (q[:, 1] / q[:, 2] - k[1, 2]) / k[1, 1]]
        )
        far = ~ok | (np.hypot(ideal[:, 0], ideal[:, 1]) > r_max)
        d = distort(ideal, clip.distortion) if any(clip.distortion) else ideal
        px = np.column_stack([d[:, 0] * k[0, 0] + k[0, 2], d[:, 1] * k[1, 1] + k[1, 2]])
        px[far] = -1e4
        y = np.clip(px[:, 1], -0.5 * cfg.height, 1.5 * cfg.height)
        if float(np.abs(y - y_prev).max(initial=0.0)) < 1e-6:
            break
    return px


@dataclass
class _Structures:
    """A frame's roofs and walls at mid-exposure. ``mask`` (H, W) bool; the rest index the
    flattened (H * W) pixels: ``roof_idx`` (k,) roof pixels, ``roof_texel`` (k, 2) float32
    their texel coordinates, ``lam`` (k, 1) float32 the scale of their motion relative to
    their ground point's, ``shade_idx`` (m,) walls and parapets (shaded texture)."""

    mask: BoolMask
    roof_idx: NDArray[np.intp]
    roof_texel: F32
    lam: F32
    shade_idx: NDArray[np.intp]

    @property
    def all_idx(self) -> NDArray[np.intp]:
        return np.asarray(np.flatnonzero(self.mask.ravel()), dtype=np.intp)


class Effects:
    """Per-clip state of the sky-hard effects and the frame pipeline that uses them."""

    def __init__(self, clip: SyntheticClip) -> None:
        self.clip = clip
        cfg = clip.config
        n = cfg.n_frames
        rng = {k: np.random.default_rng(v) for k, v in clip._fx_rng.items()}
        if not is_monotone(clip.intrinsics, clip.distortion, cfg.width, cfg.height):
            raise ValueError("distortion folds over within the field of view")
        self.photometric = (
            cfg.light_gain != 1.0
            or cfg.shot_noise > 0.0
            or cfg.illumination_swing > 0.0
            or cfg.cloud_shadow > 0.0
            or cfg.exposure_steps > 0
        )
        self.active = (
            cfg.maps_needed or self.photometric or cfg.blank_frames > 0 or cfg.occluder_frames > 0
        )
        self.grid: SensorGrid | None = None
        if cfg.maps_needed or cfg.cloud_shadow > 0.0:
            step = cfg.map_step_px or (4 if any(clip.distortion) else 8)
            self.grid = SensorGrid(cfg.width, cfg.height, clip.intrinsics, clip.distortion, step)
        corners = np.array([[-0.5, -0.5], [cfg.width - 0.5, cfg.height - 0.5]])
        corner_rays = pixels_to_rays(corners, clip.intrinsics, clip.distortion)
        self.r_max = 1.15 * float(np.hypot(corner_rays[:, 0], corner_rays[:, 1]).max())
        self.buildings = self._make_buildings(rng["buildings"])
        self.texture = clip._texture
        self._pixel_ids: NDArray[np.intp] | None = None
        if len(self.buildings):  # the texture and, below it, a shaded copy for walls
            shaded = cv2.convertScaleAbs(clip._texture, alpha=_WALL_SHADE)
            self.texture = np.ascontiguousarray(np.vstack([clip._texture, shaded]))
        t = np.arange(n) / cfg.fps
        # blanks: runs of 1-3 frames, each of one kind
        n_blank_runs = math.ceil(cfg.blank_frames / 2) if cfg.blank_frames else 0
        self.blank_run = runs(rng["blanks"], n, cfg.blank_frames, n_blank_runs, max_len=3)
        self.blank_kinds = [str(rng["blanks"].choice(BLANK_KINDS)) for _ in range(n_blank_runs)]
        # occluders: one object per run, crossing the view during the run
        self.occ_run = runs(rng["occluders"], n, cfg.occluder_frames, cfg.occluder_runs)
        self.occluders = [
            Occluder.draw(rng["occluders"], cfg.occluder_cover, cfg.height / cfg.width)
            for _ in range(cfg.occluder_runs)
        ]
        # the global gain (the legacy flicker and exposure pulses are applied on top)
        gain = np.full(n, cfg.light_gain)
        if cfg.illumination_swing > 0.0:
            gain *= illumination_swing(
                rng["illumination"], t, cfg.illumination_swing, cfg.illumination_period_s
            )
        if cfg.exposure_steps > 0:
            gain *= exposure_steps(
                rng["steps"],
                t,
                cfg.exposure_steps,
                cfg.exposure_step_gain,
                cfg.exposure_step_recover_s,
            )
        self.gain = gain
        self.clouds = None
        if cfg.cloud_shadow > 0.0:
            self.clouds = CloudShadows.draw(
                rng["clouds"],
                cfg.cloud_shadow,
                cfg.cloud_cover,
                cfg.cloud_scale_m,
                cfg.cloud_speed_mps,
            )
        self._noise_lut: F32 | None = None
        self._noise: FrameNoise | None = None
        if cfg.shot_noise > 0.0:
            self._noise_lut = shot_noise_lut(cfg.noise, cfg.shot_noise) / np.float32(_NOISE_SCALE)
            self._noise = FrameNoise(rng["noise"], _NOISE_SCALE)
        self._imu_rng_seed = clip._fx_rng["imu"]
        self.codec = GopCodec(clip.raw_frame, cfg) if cfg.compressed else None

    # ------------------------------------------------------------------ construction
    def _make_buildings(self, rng: np.random.Generator) -> Buildings:
        clip, cfg = self.clip, self.clip.config
        empty = Buildings(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
        if cfg.roof_cover <= 0.0:
            return empty
        if cfg.roof_height_m[1] >= 0.8 * clip.altitude_m:
            raise ValueError(
                f"roofs up to {cfg.roof_height_m[1]} m need an altitude above "
                f"{cfg.roof_height_m[1] / 0.8:.0f} m (the clip hovers at {clip.altitude_m:.0f} m)"
            )
        half_w = 0.65 * cfg.ground_width_m
        half_h = half_w * cfg.height / cfg.width
        lines = []
        for road in clip._roads:
            s = np.linspace(0.0, road.period, max(int(road.period / 2.0), 8))
            p, _ = road.at(s, np.zeros(s.size))
            lines.append(p)
        return place_buildings(
            rng, (half_w, half_h), cfg.roof_cover, cfg.roof_height_m, cfg.roof_size_m, lines
        )

    # ------------------------------------------------------------------ per frame
    def is_blank(self, i: int) -> bool:
        return bool(self.blank_run[i] >= 0)

    def occluder_alpha(self, i: int) -> F32 | None:
        """(H, W) float32 opacity of the occluder in frame i, or None."""
        k = int(self.occ_run[i])
        if k < 0:
            return None
        members = np.flatnonzero(self.occ_run == k)
        progress = (i - members[0]) / max(len(members) - 1, 1)
        cfg = self.clip.config
        return self.occluders[k].alpha(progress, cfg.width, cfg.height)

    def blur_offsets(self, i: int) -> F64:
        """Sub-exposure time offsets (s) of frame i: a box exposure sampled so neighbouring
        sub-exposures are at most ``blur_step_px`` apart (at most ``blur_max_samples``)."""
        cfg, clip = self.clip.config, self.clip
        if cfg.exposure_s <= 0.0:
            return np.zeros(1)
        px = np.array(
            [[u, v] for u in (0.0, cfg.width - 1.0) for v in (0.0, cfg.height - 1.0)]
            + [[(cfg.width - 1) / 2.0, (cfg.height - 1) / 2.0]]
        )
        rays = pixels_to_rays(px, clip.intrinsics, clip.distortion)
        rows = clip.row_times(i, px[:, 1])
        ground, _ = rays_to_plane(clip.path, rays, rows)
        hom = np.column_stack([ground, np.ones(len(px))])
        ends = []
        for dt in (-0.5 * cfg.exposure_s, 0.5 * cfg.exposure_s):
            q = np.einsum("nij,nj->ni", clip.path.ground_to_image(rows + dt, clip.intrinsics), hom)
            ends.append(q[:, :2] / q[:, 2:3])
        extent = float(np.linalg.norm(ends[1] - ends[0], axis=1).max())
        count = int(np.clip(math.ceil(extent / cfg.blur_step_px), 1, cfg.blur_max_samples))
        return np.asarray(cfg.exposure_s * ((np.arange(count) + 0.5) / count - 0.5))

    def _maps(self, i: int, offset: float) -> GroundMaps:
        clip = self.clip
        assert self.grid is not None
        return GroundMaps(
            self.grid,
            clip.path,
            clip.frame_time(i) + offset,
            clip.config.readout_s,
            clip._texel_m,
            clip._tex_origin,
        )

    def _structures(self, gm: GroundMaps) -> _Structures | None:
        """Roofs and walls seen by one sub-exposure (None without buildings). A pixel's ray
        meets roof b when its point at height h_b, ``c + (g - c) (alt - h_b) / alt``
        (``g`` its ground point, ``c`` the row's camera centre) lies in b's footprint
        (tallest first); it meets a wall when its ground point lies in a footprint and no
        roof took it (exact for these convex prisms except rays grazing a corner)."""
        bld = self.buildings
        if len(bld) == 0:
            return None
        assert self.grid is not None
        grid, clip = self.grid, self.clip
        h, w = clip.config.height, clip.config.width
        step, tm = grid.step, gm.texel_m
        mask = np.zeros((h, w), np.bool_)
        cc = gm.coarse_centre
        lo, hi = gm.coarse_xy.reshape(-1, 2).min(0), gm.coarse_xy.reshape(-1, 2).max(0)
        near = np.flatnonzero(
            np.all(bld.centres + bld.radii[:, None] >= lo, axis=1)
            & np.all(bld.centres - bld.radii[:, None] <= hi, axis=1)
        )
        margin = 2.5 * step * clip.gsd_m
        c_tex = ((gm.row_centre[:, :2] - gm.origin) / tm).astype(np.float32)
        alt_rows = -gm.row_centre[:, 2]
        alt_c = -cc[:, 2][:, None, None]

        def box(hit: BoolMask) -> tuple[slice, slice] | None:
            if not hit.any():
                return None
            rr, cols = np.nonzero(hit)
            r0, r1 = max(step * (int(rr.min()) - 2), 0), min(step * (int(rr.max()) + 1), h)
            c0, c1 = max(step * (int(cols.min()) - 2), 0), min(step * (int(cols.max()) + 1), w)
            return (slice(r0, r1), slice(c0, c1)) if r1 > r0 and c1 > c0 else None

        if self._pixel_ids is None:
            self._pixel_ids = np.arange(h * w, dtype=np.intp).reshape(h, w)
        idx_all = self._pixel_ids
        roof_idx: list[NDArray[np.intp]] = []
        shade_idx: list[NDArray[np.intp]] = []
        roof_tex: list[F32] = []
        lams: list[F32] = []
        walls = []
        for b in (int(v) for v in near):  # roofs, tallest first: the first a ray meets
            hb = float(bld.heights[b])
            centre = (bld.centres[b] - gm.origin) / tm
            roof_c = cc[:, None, :2] + (gm.coarse_xy - cc[:, None, :2]) * ((alt_c - hb) / alt_c)
            wall_box = box(bld.inside(b, gm.coarse_xy, margin))
            if wall_box is not None:
                walls.append((b, centre, wall_box))
            roof_box = box(bld.inside(b, roof_c, margin))
            if roof_box is None:
                continue
            sy, sx = roof_box
            lam_rows = ((alt_rows[sy] - hb) / alt_rows[sy]).astype(np.float32)[:, None, None]
            c = c_tex[sy][:, None, :]
            tex = c + (gm.texel[sy, sx] - c) * lam_rows
            hit = self._inside_texel(b, tex, centre, tm) & ~mask[sy, sx]
            if not hit.any():
                continue
            mask[sy, sx] |= hit
            vals = tex[hit]
            ids = idx_all[sy, sx][hit]
            roof_idx.append(ids)
            roof_tex.append(vals)
            lams.append(np.broadcast_to(lam_rows, (*hit.shape, 1))[hit])
            edge = ~self._inside_texel(b, vals, centre, tm, -_PARAPET_M)
            shade_idx.append(ids[edge])
        for b, centre, (sy, sx) in walls:  # then walls: no roof took the ray
            hit = self._inside_texel(b, gm.texel[sy, sx], centre, tm) & ~mask[sy, sx]
            mask[sy, sx] |= hit
            shade_idx.append(idx_all[sy, sx][hit])
        if not mask.any():
            return None

        def cat_ids(parts: list[NDArray[np.intp]]) -> NDArray[np.intp]:
            return np.concatenate(parts) if parts else np.zeros(0, np.intp)

        def cat_vals(parts: list[F32], cols: int) -> F32:
            return np.concatenate(parts) if parts else np.zeros((0, cols), np.float32)

        return _Structures(
            mask, cat_ids(roof_idx), cat_vals(roof_tex, 2), cat_vals(lams, 1), cat_ids(shade_idx)
        )

    def _inside_texel(
        self, b: int, tex: F32, centre: F64, texel_m: float, grow_m: float = 0.0
    ) -> BoolMask:
        """(...,) bool: texel points (..., 2) inside building b grown by ``grow_m`` m."""
        bld = self.buildings
        ax = bld.axes[b].astype(np.float32)
        d0 = tex[..., 0] - np.float32(centre[0])
        d1 = tex[..., 1] - np.float32(centre[1])
        hx, hy = ((bld.half[b] + grow_m) / texel_m).astype(np.float32)
        u = d0 * ax[0] + d1 * ax[1]
        v = d1 * ax[0] - d0 * ax[1]
        return np.asarray((np.abs(u) <= hx) & (np.abs(v) <= hy), dtype=np.bool_)

    def _apply_structures(self, st: _Structures | None, texel: F32, ground0: F32) -> None:
        """Write roofs and walls into a sub-exposure's ground map ``texel`` (in place).
        ``ground0`` is the mid-exposure ground map the structures were found on: a roof
        pixel moves by ``lam`` x its ground point's motion (the camera centre's own motion
        during one exposure is neglected there); walls and parapets sample the shaded copy
        of the texture (rows offset by the texture height)."""
        if st is None:
            return
        assert texel.flags.c_contiguous
        flat = texel.reshape(-1, 2)  # a view: writes go to texel
        g0 = ground0.reshape(-1, 2)
        moved = st.roof_texel + st.lam * (flat[st.roof_idx] - g0[st.roof_idx])
        flat[st.roof_idx] = moved
        flat[st.shade_idx, 1] += np.float32(self.clip._texture.shape[0])

    def _car_pixels(self, i: int, offset: float) -> F64 | None:
        clip = self.clip
        if clip.config.n_cars == 0:
            return None
        quads = clip.car_quads(i)
        px = ground_to_sensor(clip, i, offset, quads.reshape(-1, 2), self.r_max)
        return px.reshape(quads.shape)

    def _render_once(self, i: int, offset: float, mid: tuple[GroundMaps, _Structures | None]) -> U8:
        """One sub-exposure of the static scene (ground, roofs, walls)."""
        gm0, st = mid
        if offset == 0.0:
            texel = gm0.texel.copy()
            if st is not None:
                flat = texel.reshape(-1, 2)
                flat[st.roof_idx] = st.roof_texel
                flat[st.shade_idx, 1] += np.float32(self.clip._texture.shape[0])
        else:
            texel = self._maps(i, offset).texel
            self._apply_structures(st, texel, gm0.texel)
        return np.asarray(
            cv2.remap(self.texture, texel, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE),
            dtype=np.uint8,
        )

    def render(self, i: int, cars: bool = True) -> U8:
        """The sensor render of frame i, (H, W, 3) uint8 BGR: the static scene averaged
        over the sub-exposures (motion blur), then the cars at mid-exposure (not blurred),
        hidden where a roof or wall stands in front of them."""
        offsets = self.blur_offsets(i)
        gm0 = self._maps(i, 0.0)
        st = self._structures(gm0)
        mid = (gm0, st)
        if len(offsets) == 1:
            img = self._render_once(i, float(offsets[0]), mid)
        else:
            acc = np.zeros((self.clip.config.height, self.clip.config.width, 3), np.float32)
            for dt in offsets:
                cv2.accumulate(self._render_once(i, float(dt), mid), acc)
            img = np.asarray(cv2.convertScaleAbs(acc, alpha=1.0 / len(offsets)), dtype=np.uint8)
        pix = self._car_pixels(i, 0.0) if cars else None
        if pix is not None:
            idx = None if st is None else st.all_idx
            saved = None if idx is None else img.reshape(-1, 3)[idx]
            self.clip.draw_car_pixels(img, pix)
            if idx is not None and saved is not None:  # roofs and walls hide the cars
                img.reshape(-1, 3)[idx] = saved
        return img

    def masks(self, i: int) -> FrameMasks:
        clip, cfg = self.clip, self.clip.config
        h, w = cfg.height, cfg.width
        zeros = np.zeros((h, w), np.bool_)
        if self.is_blank(i):
            return FrameMasks(zeros, zeros.copy(), zeros.copy(), True)
        car_mask = np.zeros((h, w), np.uint8)
        structures = zeros.copy()
        if cfg.maps_needed:
            st = self._structures(self._maps(i, 0.0))
            if st is not None:
                structures = st.mask
            pix = self._car_pixels(i, 0.0)
            if pix is not None:
                clip.draw_car_pixels(car_mask, pix, mask_only=True)
        else:
            clip._draw_cars(car_mask, i, mask_only=True)
        cars = (car_mask > 0) & ~structures
        alpha = self.occluder_alpha(i)
        occ = zeros.copy() if alpha is None else alpha > _OCCLUDER_ALPHA
        return FrameMasks(cars, structures, occ, False)

    def light_field(self, i: int) -> F32 | None:
        """(H, W) float32 cloud-shadow gain of frame i, or None."""
        if self.clouds is None:
            return None
        assert self.grid is not None
        clip = self.clip
        xy, _ = rays_to_plane(clip.path, self.grid.rays, clip.row_times(i, self.grid.ys))
        field = self.clouds.gain(xy, clip.frame_time(i))
        return self.grid.upsample(field[..., None])[..., 0]

    def frame(self, i: int) -> U8:
        """Frame i before compression, (H, W, 3) uint8 BGR."""
        clip, cfg = self.clip, self.clip.config
        if self.is_blank(i):
            kind = self.blank_kinds[int(self.blank_run[i])]
            return blank_frame(kind, cfg.height, cfg.width, (cfg.seed, 77, i))
        if cfg.maps_needed:
            img = self.render(i)
        else:
            img = clip.background(i)
            clip._draw_cars(img, i)
        gain = float(clip._gain[i] * self.gain[i])
        field = self.light_field(i)
        alpha = self.occluder_alpha(i)
        if field is None and alpha is None:
            if gain != 1.0:
                img = np.asarray(cv2.convertScaleAbs(img, alpha=gain), np.uint8)
        else:
            f = img.astype(np.float32)
            if field is not None:
                f *= field[..., None]
            if alpha is not None:
                colour = np.array(self.occluders[int(self.occ_run[i])].colour, np.float32)
                a = alpha[..., None]
                f = f * (1.0 - a) + colour * a
            img = np.asarray(cv2.convertScaleAbs(f, alpha=gain), np.uint8)
        return self._add_noise(img, i)

    def _add_noise(self, img: U8, i: int) -> U8:
        clip = self.clip
        if self._noise is not None and self._noise_lut is not None:
            h, w = img.shape[:2]
            z = self._noise.field(i, h, w)
            std = cv2.LUT(img, self._noise_lut)
            f = cv2.add(img.astype(np.float32), cv2.multiply(z.astype(np.float32), std))
            return np.asarray(cv2.convertScaleAbs(np.maximum(f, 0.0)), dtype=np.uint8)
        if clip._noise is not None:
            h, w = img.shape[:2]
            crop = clip._noise.field(i, h, w)
            return np.asarray(cv2.add(img, crop, dtype=cv2.CV_8U), np.uint8)
        return img

    # ------------------------------------------------------------------ IMU and calibration
    def imu(self) -> ImuLog:
        return simulate_imu(self.clip, np.random.default_rng(self._imu_rng_seed))

    def calibration(self) -> Calibration:
        return Calibration.of(self.clip)
