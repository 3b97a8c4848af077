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
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import gaussian_filter1d

from service.arrays import F64, U8
from service.sim.imu import Calibration, ImuLog
from service.sim.lens import Distortion, pixels_to_rays
from service.sim.path import CameraPath, Vibration
from service.sim.photometric import FrameNoise
from service.sim.render import rays_to_plane
from service.sim.sky import EFFECT_STREAMS, Effects, FrameMasks, sensor_footprints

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
MIN_SIDE = 16
"""The smallest frame side the simulator renders (px)."""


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

    The sky-hard effects (all off by default, so the presets above render what they always
    did; units px, s, m, Hz; the truth they come with is in docs/CONVENTIONS.md):

    - Motion: ``drift_response_s`` (> 0) low-passes the wind drift's position and altitude
      (a Gaussian of that std, s): the drone's mass and position control answer the wind
      within about that time. The raw OU path (0) jumps its velocity by about 2 m/s from
      frame to frame, which the IMU reports as about 11 g on the accelerometer and the
      gyro cannot see at all; at 0.5 s the velocity is at most about 0.4 m/s and the
      acceleration about 0.5 m/s^2 RMS. ``gust_px`` / ``gust_tilt_px`` (> 0) give the
      gusts' push and lean as image displacement at the reference view instead of
      ``gust_m`` / ``gust_tilt_deg``;
      ``heading_drift_deg`` and ``altitude_drift_frac``: one slow drift over the whole clip
      (random sign); ``vibration_px``: (min, max) amplitude of the analytic vibration
      (``vibration_tones`` sinusoids per axis in ``vibration_hz``, slowly varying amplitude).
    - Sensor: ``readout_s`` rolling-shutter readout time (row y of frame i is exposed at
      ``t_i + readout_s * y / height``); ``exposure_s`` > 0 renders motion blur as the mean
      of sub-exposures (at most ``blur_step_px`` apart, at most ``blur_max_samples``);
      ``distortion``: OpenCV (k1, k2, p1, p2, k3); ``map_step_px``: coarse-grid step of the
      sensor maps (0: 4 px with distortion, else 8 px; both keep the maps within 0.01 px
      of the truth for |k1| <= 0.12 at 720p, tests/sim/test_sensor.py).
    - Scene: ``roof_cover`` share of the ground covered by flat roofs ``roof_height_m`` high
      and ``roof_size_m`` wide; ``blank_frames`` blank frames (black/white/grey/noise, in
      runs of 1-3); ``occluder_frames`` frames, in ``occluder_runs`` runs, with a blurred
      object near the lens covering about ``occluder_cover`` of the view.
    - Light: ``light_gain`` scene brightness (< 1: low light), ``shot_noise`` signal-dependent
      noise std (DN at a 128 DN signal; ``noise`` is then the read noise);
      ``illumination_swing`` peak-to-peak relative gain swing over periods of
      ``illumination_period_s`` or longer; ``cloud_shadow`` depth of moving cloud shadows
      (``cloud_cover``, ``cloud_scale_m``, ``cloud_speed_mps``); ``exposure_steps`` sudden
      gain steps of up to ``exposure_step_gain``, recovering over ``exposure_step_recover_s``.
    - Compression: ``h264_crf`` or ``h264_bitrate_kbps`` (> 0) encodes closed GOPs of
      ``h264_gop`` frames with libx264 (``h264_preset``, one thread) and returns the decoded
      frames.
    - IMU (never changes the frames): ``imu_rate_hz``, ``gyro_delay_s`` (t_d),
      ``gyro_noise`` (rad/s/sqrt(Hz)), ``gyro_bias_std`` (rad/s, initial), ``gyro_bias_walk``
      (rad/s/sqrt(s)), ``cam_from_gyro_wxyz`` (unit quaternion of R_cam_from_gyro),
      ``accel_noise`` (m/s^2/sqrt(Hz)), ``accel_bias_std``, ``accel_bias_walk``.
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
    drift_response_s: float = 0.0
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
    # --- the sky-hard effects (all off by default; docs/CONVENTIONS.md "Simulator") ---
    # motion
    gust_px: float = 0.0
    gust_tilt_px: float = 0.0
    heading_drift_deg: float = 0.0
    altitude_drift_frac: float = 0.0
    vibration_px: tuple[float, float] = (0.0, 0.0)
    vibration_hz: tuple[float, float] = (8.0, 20.0)
    vibration_tones: int = 3
    # sensor
    readout_s: float = 0.0
    exposure_s: float = 0.0
    blur_step_px: float = 1.0
    blur_max_samples: int = 8
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    map_step_px: int = 0
    # scene
    roof_cover: float = 0.0
    roof_height_m: tuple[float, float] = (10.0, 40.0)
    roof_size_m: tuple[float, float] = (10.0, 30.0)
    blank_frames: int = 0
    occluder_frames: int = 0
    occluder_runs: int = 1
    occluder_cover: float = 0.25
    # light
    light_gain: float = 1.0
    shot_noise: float = 0.0
    illumination_swing: float = 0.0
    illumination_period_s: float = 120.0
    cloud_shadow: float = 0.0
    cloud_cover: float = 0.4
    cloud_scale_m: float = 150.0
    cloud_speed_mps: float = 4.0
    exposure_steps: int = 0
    exposure_step_gain: float = 0.2
    exposure_step_recover_s: float = 2.0
    # stream compression (H.264, one closed GOP at a time)
    h264_crf: float = 0.0
    h264_bitrate_kbps: float = 0.0
    h264_gop: int = 25
    h264_preset: str = "veryfast"
    # IMU (frames never depend on it)
    imu_rate_hz: float = 200.0
    gyro_delay_s: float = 0.0
    gyro_noise: float = 0.0
    gyro_bias_std: float = 0.0
    gyro_bias_walk: float = 0.0
    cam_from_gyro_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    accel_noise: float = 0.0
    accel_bias_std: float = 0.0
    accel_bias_walk: float = 0.0

    def __post_init__(self) -> None:
        if min(self.width, self.height) < MIN_SIDE:
            raise ValueError(
                f"frame size must be at least {MIN_SIDE}x{MIN_SIDE}, got {self.width}x{self.height}"
            )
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
        _validate_effects(self)

    @property
    def maps_needed(self) -> bool:
        """True when frames need per-pixel sensor maps (rolling shutter, lens distortion,
        roofs or motion blur) instead of one homography warp."""
        return (
            self.readout_s > 0.0
            or any(self.distortion)
            or self.roof_cover > 0.0
            or self.exposure_s > 0.0
        )

    @property
    def path_moves_between_frames(self) -> bool:
        """True when a frame's middle-row pose differs from its frame-time knots."""
        return self.readout_s > 0.0 or self.vibration_px[1] > 0.0

    @property
    def compressed(self) -> bool:
        return self.h264_crf > 0.0 or self.h264_bitrate_kbps > 0.0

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

    # ------------------------------------------------------------ the sky-hard presets
    # 720p, 30 s at 25 fps unless overridden: the harder clips that showed the failures.
    @classmethod
    def windy_hard(cls, **overrides: Any) -> SceneConfig:
        """Windy, as measured on the harder clips: a tilt gust of about 110 px with a 0.5 s
        time constant, a 7 degree yaw turn, a 3.5 % altitude change, 7 blank and 19
        occluded frames, 40 cars."""
        base: dict[str, Any] = {
            **_HARD_BASE,
            "drift_m": 2.5,
            "sway_deg": 0.6,
            "jitter_deg": 0.06,
            "gusts": 1,
            "gust_px": 30.0,
            "gust_tilt_px": 110.0,
            "gust_s": 0.5,
            "yaw_events": 1,
            "yaw_event_deg": 7.0,
            "yaw_event_s": 4.0,
            "altitude_events": 1,
            "altitude_event_frac": 0.035,
            "altitude_event_s": 5.0,
            "blank_frames": 7,
            "occluder_frames": 19,
            "occluder_runs": 2,
            "n_cars": 40,
            "flicker": 0.02,
        }
        return cls(**{**base, **overrides})

    @classmethod
    def heading_drift(cls, **overrides: Any) -> SceneConfig:
        """Slow heading drift of 26 degrees and altitude drift of 8 % over the clip."""
        base: dict[str, Any] = {
            **_HARD_BASE,
            "heading_drift_deg": 26.0,
            "altitude_drift_frac": 0.08,
        }
        return cls(**{**base, **overrides})

    @classmethod
    def rolling_shutter(cls, **overrides: Any) -> SceneConfig:
        """Rolling shutter with 30 ms readout and 2-4 px vibration at 8-20 Hz, with a
        realistic MEMS gyro (400 Hz, 4 ms delay, bias walk, a mounting rotation)."""
        base: dict[str, Any] = {
            **_HARD_BASE,
            **_REAL_IMU,
            "readout_s": 0.030,
            "vibration_px": (2.0, 4.0),
            "vibration_hz": (8.0, 20.0),
        }
        return cls(**{**base, **overrides})

    @classmethod
    def barrel(cls, **overrides: Any) -> SceneConfig:
        """Barrel lens distortion, k1 = -0.12 (OpenCV model)."""
        base: dict[str, Any] = {**_HARD_BASE, "distortion": (-0.12, 0.0, 0.0, 0.0, 0.0)}
        return cls(**{**base, **overrides})

    @classmethod
    def rooftops(cls, **overrides: Any) -> SceneConfig:
        """Flat roofs 10-40 m high over a quarter of the view (parallax)."""
        base: dict[str, Any] = {**_HARD_BASE, "roof_cover": 0.25, "roof_height_m": (10.0, 40.0)}
        return cls(**{**base, **overrides})

    @classmethod
    def low_light(cls, **overrides: Any) -> SceneConfig:
        """Low light: gain 0.35, noise sigma about 6 DN (read 4 + shot), motion blur over a
        20 ms exposure, H.264 at crf 30."""
        base: dict[str, Any] = {
            **_HARD_BASE,
            "light_gain": 0.35,
            "noise": 4.0,
            "shot_noise": 7.5,
            "exposure_s": 0.020,
            "h264_crf": 30.0,
        }
        return cls(**{**base, **overrides})

    @classmethod
    def afternoon(cls, **overrides: Any) -> SceneConfig:
        """6 minutes whose illumination swings slowly by up to 25 % (sun and clouds over an
        afternoon), with drifting cloud shadows."""
        base: dict[str, Any] = {
            **_HARD_BASE,
            "n_frames": 9000,
            "illumination_swing": 0.25,
            "illumination_period_s": 90.0,
            "cloud_shadow": 0.3,
            "exposure_steps": 2,
        }
        return cls(**{**base, **overrides})

    @classmethod
    def long_haul(cls, **overrides: Any) -> SceneConfig:
        """30 minutes of hover for long-term tests: a 25 % illumination swing, cloud
        shadows, slow heading and altitude drift."""
        base: dict[str, Any] = {
            **_HARD_BASE,
            "n_frames": 45000,
            "illumination_swing": 0.25,
            "illumination_period_s": 300.0,
            "cloud_shadow": 0.25,
            "heading_drift_deg": 20.0,
            "altitude_drift_frac": 0.05,
        }
        return cls(**{**base, **overrides})

    @classmethod
    def sky(cls, **overrides: Any) -> SceneConfig:
        """Everything at once: windy_hard's gusts, turns and losses, rolling shutter with
        vibration, barrel distortion, roofs, low light with blur and H.264, clouds."""
        base: dict[str, Any] = {
            **cls.windy_hard().__dict__,
            **_REAL_IMU,
            "readout_s": 0.030,
            "vibration_px": (2.0, 4.0),
            "distortion": (-0.12, 0.0, 0.0, 0.0, 0.0),
            "roof_cover": 0.25,
            "light_gain": 0.5,
            "noise": 3.0,
            "shot_noise": 5.0,
            "exposure_s": 0.010,
            "h264_crf": 28.0,
            "illumination_swing": 0.15,
            "cloud_shadow": 0.25,
        }
        return cls(**{**base, **overrides})


DRIFT_RESPONSE_S = 0.5
"""The sky-hard clips' ``drift_response_s``: a position that answers the wind within about
half a second, as a hovering multirotor's does."""

_HARD_BASE: dict[str, Any] = {
    "width": 1280,
    "height": 720,
    "n_frames": 750,
    "fps": 25.0,
    "drift_response_s": DRIFT_RESPONSE_S,
}
_REAL_IMU: dict[str, Any] = {
    "imu_rate_hz": 400.0,
    "gyro_delay_s": 0.004,
    # rad/s/sqrt(Hz), 0.23 deg/s/sqrt(Hz): about 16x the white noise of a consumer MEMS
    # part's data sheet (BMI088: 0.014 deg/s/sqrt(Hz) = 2.4e-4, bench.gyro_engine_bench's
    # "consumer MEMS gyro"), for a gyro on a vibrating frame: the harder case
    "gyro_noise": 0.004,
    "gyro_bias_std": 0.01,
    "gyro_bias_walk": 0.0005,
    "cam_from_gyro_wxyz": (0.9990482, 0.0, 0.0, 0.0436194),  # 5 degrees about z
    "accel_noise": 0.03,
    "accel_bias_std": 0.05,
    "accel_bias_walk": 0.002,
}


def _validate_effects(c: SceneConfig) -> None:
    """Range checks of the sky-hard fields (ValueError)."""
    checks: list[tuple[bool, str]] = [
        (c.gust_px >= 0.0 and c.gust_tilt_px >= 0.0, "gust px must be >= 0"),
        (
            c.gust_tilt_px <= c.width / 2 / math.tan(math.radians(c.fov_deg) / 2) * 0.18,
            "gust_tilt_px: a lean of at most 10 degrees",
        ),
        (abs(c.altitude_drift_frac) < 0.5, "|altitude_drift_frac| must be < 0.5"),
        (0.0 <= c.vibration_px[0] <= c.vibration_px[1] <= 50.0, "vibration_px: 0<=lo<=hi<=50"),
        (0.0 < c.vibration_hz[0] <= c.vibration_hz[1], "vibration_hz: 0 < lo <= hi"),
        (c.vibration_tones >= 1, "vibration_tones must be >= 1"),
        (0.0 <= c.readout_s < 1.0 / c.fps, "readout_s must be in [0, 1/fps)"),
        (0.0 <= c.exposure_s <= 1.0 / c.fps, "exposure_s must be in [0, 1/fps]"),
        (c.blur_step_px > 0.0 and c.blur_max_samples >= 1, "blur step > 0 and samples >= 1"),
        (len(c.distortion) == 5, "distortion is (k1, k2, p1, p2, k3)"),
        (c.map_step_px == 0 or 2 <= c.map_step_px <= 32, "map_step_px: 0 (auto) or 2..32"),
        (0.0 <= c.roof_cover <= 0.6, "roof_cover must be in [0, 0.6]"),
        (0.0 < c.roof_height_m[0] <= c.roof_height_m[1], "roof_height_m: 0 < lo <= hi"),
        (2.0 <= c.roof_size_m[0] <= c.roof_size_m[1], "roof_size_m: 2 <= lo <= hi"),
        (min(c.blank_frames, c.occluder_frames) >= 0, "blank/occluder frames must be >= 0"),
        (c.occluder_runs >= 1 and 0.0 < c.occluder_cover <= 0.8, "occluder runs/cover"),
        (0.0 < c.light_gain <= 2.0 and c.shot_noise >= 0.0, "light_gain in (0, 2], shot >= 0"),
        (0.0 <= c.illumination_swing < 0.9, "illumination_swing must be in [0, 0.9)"),
        (c.illumination_period_s > 0.0, "illumination_period_s must be > 0"),
        (0.0 <= c.cloud_shadow < 0.9 and 0.0 < c.cloud_cover < 1.0, "cloud shadow/cover"),
        (c.cloud_scale_m > 0.0 and c.cloud_speed_mps >= 0.0, "cloud scale > 0, speed >= 0"),
        (c.exposure_steps >= 0 and 0.0 <= c.exposure_step_gain < 0.9, "exposure steps"),
        (c.exposure_step_recover_s >= 0.0, "exposure_step_recover_s must be >= 0"),
        (0.0 <= c.h264_crf <= 51.0 and c.h264_bitrate_kbps >= 0.0, "h264 crf/bitrate"),
        (0.0 <= c.drift_response_s <= 60.0, "drift_response_s in [0, 60]"),
        (not (c.h264_crf > 0.0 and c.h264_bitrate_kbps > 0.0), "h264: crf or bitrate, not both"),
        (c.h264_gop >= 1, "h264_gop must be >= 1"),
        (c.imu_rate_hz > 0.0 and abs(c.gyro_delay_s) < 1.0, "imu rate > 0, |delay| < 1 s"),
        (len(c.cam_from_gyro_wxyz) == 4, "cam_from_gyro_wxyz is a quaternion (w, x, y, z)"),
        (abs(float(np.linalg.norm(c.cam_from_gyro_wxyz)) - 1.0) < 1e-6, "unit quaternion"),
        (
            min(c.gyro_noise, c.gyro_bias_std, c.gyro_bias_walk) >= 0.0
            and min(c.accel_noise, c.accel_bias_std, c.accel_bias_walk) >= 0.0,
            "IMU noise terms must be >= 0",
        ),
    ]
    for ok, message in checks:
        if not ok:
            raise ValueError(message)


def _respond(path: F64, response_s: float, dt: float) -> F64:
    """``path`` (n, dims) low-passed along time by a Gaussian of std ``response_s`` (s; 0:
    unchanged), its ends held (``SceneConfig.drift_response_s``)."""
    if response_s <= 0.0:
        return path
    return np.asarray(gaussian_filter1d(path, response_s / dt, axis=0, mode="nearest"), np.float64)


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
        # the sky-hard effects draw from their own streams, so the five above are unchanged
        fx_seeds = np.random.SeedSequence(cfg.seed, spawn_key=(99,)).spawn(len(EFFECT_STREAMS))
        self._fx_rng = dict(zip(EFFECT_STREAMS, fx_seeds, strict=True))
        self._w, self._h = cfg.width, cfg.height
        f = (cfg.width / 2.0) / math.tan(math.radians(cfg.fov_deg) / 2.0)
        self.intrinsics: F64 = np.array(
            [[f, 0.0, (cfg.width - 1) / 2.0], [0.0, f, (cfg.height - 1) / 2.0], [0.0, 0.0, 1.0]]
        )
        self.gsd_m = cfg.ground_width_m / cfg.width  # metres per px at the reference view
        self.altitude_m = f * self.gsd_m
        self._ground_to_img = self._camera_path(rng_cam, rng_ev)
        self._path: CameraPath | None = None
        self.distortion: Distortion = tuple(float(v) for v in cfg.distortion)  # type: ignore[assignment]
        if cfg.path_moves_between_frames:  # frame i's pose is its middle row's, with vibration
            self._ground_to_img = self.path.ground_to_image(
                self.middle_row_times(), self.intrinsics
            )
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
        self._noise = FrameNoise(rng_noise, cfg.noise) if cfg.noise > 0.0 else None
        self._gain = self._brightness(rng_gain)
        self._effects = Effects(self)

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
        """Frame i of the static scene only: (H, W, 3) uint8 BGR, no cars, noise, light
        effects or compression (with sensor maps: the sensor's view, roofs included)."""
        i = self._index(i)
        if self.config.maps_needed:
            return self._effects.render(i, cars=False)
        return np.asarray(
            cv2.warpPerspective(
                self._texture,
                self._tex_to_img[i],
                (self._w, self._h),
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REPLICATE,
            ),
            dtype=np.uint8,
        )

    def reference_view(self) -> U8:
        """(H, W, 3) uint8 BGR: the ground texture seen by the reference view (the ideal
        pinhole camera at frame 0's middle-row pose), no cars, roofs or sensor effects."""
        return np.asarray(
            cv2.warpPerspective(
                self._texture,
                self._tex_to_img[0],
                (self._w, self._h),
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REPLICATE,
            ),
            dtype=np.uint8,
        )

    def foreground_mask(self, i: int) -> NDArray[np.bool_]:
        """(H, W) bool: pixels of frame i covered by a car or its shadow (true movers)."""
        i = self._index(i)
        if self.config.maps_needed:
            return self._effects.masks(i).cars
        mask = np.zeros((self._h, self._w), dtype=np.uint8)
        self._draw_cars(mask, i, mask_only=True)
        return mask > 0

    def masks(self, i: int) -> FrameMasks:
        """What frame i shows that is not the static ground: cars, structures (roofs and
        walls), the occluder, and whether the frame is blank (at mid-exposure)."""
        return self._effects.masks(self._index(i))

    def ground_mask(self, i: int) -> NDArray[np.bool_]:
        """(H, W) bool: pixels of frame i that show the static ground plane (what
        ``true_points`` and ``homography`` describe)."""
        return self.masks(i).ground

    def frame(self, i: int) -> U8:
        """Render frame i: (H, W, 3) uint8 BGR. Without sensor effects it costs one
        warpPerspective plus the cars; see ``Effects`` for the rest."""
        i = self._index(i)
        if self._effects.codec is not None:
            return self._effects.codec.frame(i)
        return self.raw_frame(i)

    def packet_bytes(self, i: int) -> int:
        """Size in bytes of frame i's H.264 packet (0 for a clip without compression)."""
        i = self._index(i)
        codec = self._effects.codec
        return 0 if codec is None else codec.packet_bytes(i)

    def raw_frame(self, i: int) -> U8:
        """Frame i before stream compression: (H, W, 3) uint8 BGR."""
        i = self._index(i)
        if not self._effects.active:
            img = self.background(i)
            self._draw_cars(img, i)
            if self._gain[i] != 1.0:
                img = np.asarray(cv2.convertScaleAbs(img, alpha=float(self._gain[i])), np.uint8)
            if self._noise is not None:
                crop = self._noise.field(i, self._h, self._w)
                img = np.asarray(cv2.add(img, crop, dtype=cv2.CV_8U), np.uint8)
            return np.asarray(img, dtype=np.uint8)
        return self._effects.frame(i)

    # ---------------------------------------------------------------- continuous time, truth
    @property
    def path(self) -> CameraPath:
        """The continuous camera path (splines through the frame-time knots + vibration)."""
        if self._path is None:
            cfg = self.config
            t, tilt, yaw, pos, alt = self._knots
            vib = None
            if cfg.vibration_px[1] > 0.0:
                half_diag = math.hypot(cfg.width, cfg.height) / 2.0
                vib = Vibration.draw(
                    np.random.default_rng(self._fx_rng["vibration"]),
                    cfg.vibration_px,
                    cfg.vibration_hz,
                    cfg.vibration_tones,
                    float(self.intrinsics[0, 0]),
                    half_diag,
                )
            angles = np.asarray(np.column_stack([tilt, yaw]), dtype=np.float64)
            times = np.asarray(t, dtype=np.float64)
            self._path = CameraPath(times, angles, pos, alt, vib)
        return self._path

    def frame_time(self, i: int) -> float:
        """t_i = i / fps: frame i's timestamp, camera clock (s); row 0 is exposed then."""
        return self._index(i) / self.config.fps

    def row_times(self, i: int, rows: ArrayLike | None = None) -> F64:
        """Camera-clock times (s) at which sensor rows (default all, (H,)) of frame i are
        exposed (mid-exposure): ``t_i + readout_s * y / H``."""
        y = np.arange(self._h, dtype=np.float64) if rows is None else np.asarray(rows, float)
        return np.asarray(self.frame_time(i) + self.config.readout_s * y / self._h)

    def middle_row_times(self) -> F64:
        """(n,) camera-clock time of every frame's middle row ``y = (H - 1) / 2``."""
        cfg = self.config
        mid = cfg.readout_s * ((self._h - 1) / 2.0) / self._h
        return np.asarray(np.arange(cfg.n_frames) * (1.0 / cfg.fps) + mid, dtype=np.float64)

    def true_points(self, i: int, pts: ArrayLike) -> F64:
        """(N, 2) sensor px of frame i -> their exact positions (N, 2) in the reference view,
        through the ground plane: undistort, the sensor row's time, the pose then, the ray's
        ground point, projected by the reference view."""
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        rays = pixels_to_rays(p, self.intrinsics, self.distortion)
        times = self.row_times(i, p[:, 1])
        ground, _ = rays_to_plane(self.path, rays, times)
        q = np.column_stack([ground, np.ones(len(p))]) @ self._ground_to_img[0].T
        return np.asarray(q[:, :2] / q[:, 2:3], dtype=np.float64)

    def row_homographies(self, i: int) -> F64:
        """(H, 3, 3): for each sensor row y of frame i, the ground-plane homography from the
        ideal (undistorted) pinhole px of row y's pose to reference px. Without distortion it
        maps the sensor pixels of row y themselves; undistort first otherwise."""
        g = self.path.ground_to_image(self.row_times(i), self.intrinsics)
        hs = self._ground_to_img[0][None] @ np.linalg.inv(g)
        return np.asarray(hs / hs[:, 2:3, 2:3], dtype=np.float64)

    def imu(self) -> ImuLog:
        """The clip's IMU log (gyro clock): times, gyro, accelerometer and their biases."""
        return self._effects.imu()

    @property
    def calibration(self) -> Calibration:
        """The true calibration: K, distortion, readout, gyro delay, camera-gyro rotation."""
        return self._effects.calibration()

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
        pos = _respond(_ou(r_pos, n, dt, cfg.drift_tau_s, cfg.drift_m, 2), cfg.drift_response_s, dt)
        alt = (
            self.altitude_m
            + _respond(
                _ou(r_alt, n, dt, cfg.drift_tau_s, cfg.altitude_std_m, 1), cfg.drift_response_s, dt
            )[:, 0]
        )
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
        gust_m = cfg.gust_px * self.gsd_m if cfg.gust_px > 0.0 else cfg.gust_m
        lean = cfg.gust_tilt_deg
        if cfg.gust_tilt_px > 0.0:
            lean = math.degrees(math.atan(cfg.gust_tilt_px / self.intrinsics[0, 0]))
        for t0 in _event_times(rng_ev, cfg.gusts, n * dt):
            ang = rng_ev.uniform(0.0, 2.0 * math.pi)
            u = np.array([math.cos(ang), math.sin(ang)])
            x = (t - t0) / cfg.gust_s
            bump = np.where(x < 1.0, _smoothstep(x), np.exp(-np.maximum(x - 1.0, 0.0) / 3.0))
            bump = np.where(x < 0.0, 0.0, bump)
            pos += gust_m * bump[:, None] * u
            # the drone leans into the gust: tilt about the axis perpendicular to the push
            tilt += math.radians(lean) * bump[:, None] * np.array([u[1], -u[0]])
        if cfg.heading_drift_deg != 0.0 or cfg.altitude_drift_frac != 0.0:
            r_drift = np.random.default_rng(self._fx_rng["drift"])
            ramp = _smoothstep(np.asarray((t - 0.05 * n * dt) / (0.9 * n * dt), dtype=np.float64))
            yaw = yaw + r_drift.choice([-1.0, 1.0]) * math.radians(cfg.heading_drift_deg) * ramp
            alt = alt * (1.0 + r_drift.choice([-1.0, 1.0]) * cfg.altitude_drift_frac * ramp)
        self._knots = (t, tilt, yaw, pos, alt)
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
        if cfg.maps_needed or cfg.path_moves_between_frames:
            feet = np.vstack([feet, sensor_footprints(self).reshape(-1, 2)])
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

    def car_quads(self, i: int) -> F64:
        """(3, c, 4, 2) ground quads (m) of frame i's cars: shadows, bodies, windscreens."""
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
        return np.stack([shadow, body, front], axis=0)

    def _draw_cars(self, img: U8, i: int, mask_only: bool = False) -> None:
        """Draw the cars of frame i into img (BGR), or their footprint (255) into a mask."""
        if self.config.n_cars == 0:
            return
        quads = self.car_quads(i).reshape(-1, 2)
        g = self._ground_to_img[i]
        ph = np.hstack([quads, np.ones((len(quads), 1))]) @ g.T
        pix = (ph[:, :2] / ph[:, 2:3]).reshape(3, -1, 4, 2)
        self.draw_car_pixels(img, pix, mask_only)

    def draw_car_pixels(self, img: U8, pix: F64, mask_only: bool = False) -> None:
        """Draw cars given their quads' image px (3, c, 4, 2) into img (or 255 into a mask)."""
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


def featureless_ground(seed: int = 1, size: tuple[int, int] = (2400, 1800)) -> U8:
    """(h, w, 3) BGR ground texture of ``size`` (w, h) with nothing for a corner detector:
    a smooth random grey shading (snow, water, fresh asphalt seen from above), what the
    engine's direct (ECC) fallback is for."""
    rng = np.random.default_rng(seed)
    small = rng.uniform(40, 210, (9, 12)).astype(np.float32)
    grey = np.asarray(
        np.clip(cv2.resize(small, size, interpolation=cv2.INTER_CUBIC), 0, 255), np.uint8
    )
    return np.asarray(cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
