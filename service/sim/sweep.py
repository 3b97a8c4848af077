"""A seeded stress sweep: short clips spread across every disturbance and their mixes.

``stress_sweep(n, seed)`` returns ``n`` named configurations. Clip k draws its family from
:data:`FAMILIES` in turn (every family appears once per cycle; the first cycle covers all
single disturbances, later ones add pairs, triples and everything at once), and its
magnitudes from ``seed`` and k, so the same call gives the same sweep.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from service.sim.synthetic import SceneConfig

DISTURBANCES = (
    "gust",
    "yaw_turn",
    "altitude",
    "blank",
    "occluder",
    "rolling_shutter",
    "distortion",
    "motion_blur",
    "low_light",
    "compression",
    "roofs",
    "illumination",
    "drift",
)

FAMILIES: tuple[tuple[str, ...], ...] = (
    *((d,) for d in DISTURBANCES),
    ("gust", "yaw_turn", "altitude", "blank", "occluder"),  # the windy mix
    ("rolling_shutter", "distortion"),
    ("low_light", "motion_blur", "compression"),
    ("roofs", "gust"),
    ("illumination", "drift"),
    ("rolling_shutter", "motion_blur", "gust"),
    ("roofs", "distortion", "rolling_shutter"),
    ("compression", "blank", "occluder"),
    DISTURBANCES,  # everything
)


@dataclass(frozen=True)
class SweepClip:
    """One clip of the sweep: ``name`` (unique, e.g. ``"s07-roofs+gust"``), the
    disturbances it carries, and its configuration."""

    name: str
    disturbances: tuple[str, ...]
    config: SceneConfig


def _fields(d: str, rng: np.random.Generator, seconds: float) -> dict[str, Any]:
    """Config fields of one disturbance at a random magnitude."""
    u = rng.uniform
    if d == "gust":
        return {
            "gusts": int(rng.integers(1, 3)),
            "gust_px": u(10.0, 60.0),
            "gust_tilt_px": u(40.0, 150.0),
            "gust_s": u(0.3, 0.8),
        }
    if d == "yaw_turn":
        return {"yaw_events": 1, "yaw_event_deg": u(4.0, 15.0), "yaw_event_s": u(1.0, 3.0)}
    if d == "altitude":
        return {
            "altitude_events": 1,
            "altitude_event_frac": u(0.02, 0.08) * rng.choice([-1.0, 1.0]),
            "altitude_event_s": u(1.0, 3.0),
        }
    if d == "blank":
        return {"blank_frames": int(rng.integers(2, 8))}
    if d == "occluder":
        return {
            "occluder_frames": int(rng.integers(5, 20)),
            "occluder_runs": int(rng.integers(1, 3)),
            "occluder_cover": u(0.1, 0.4),
        }
    if d == "rolling_shutter":
        lo = u(1.0, 3.0)
        return {
            "readout_s": u(0.015, 0.035),
            "vibration_px": (lo, lo + u(0.5, 2.0)),
            "vibration_hz": (u(6.0, 10.0), u(14.0, 22.0)),
            "imu_rate_hz": 400.0,
            "gyro_delay_s": u(-0.01, 0.01),
        }
    if d == "distortion":
        return {"distortion": (u(-0.2, -0.05), u(-0.02, 0.02), 0.0, 0.0, 0.0)}
    if d == "motion_blur":
        return {"exposure_s": u(0.004, 0.02)}
    if d == "low_light":
        return {"light_gain": u(0.3, 0.6), "noise": u(2.0, 4.0), "shot_noise": u(3.0, 8.0)}
    if d == "compression":
        if rng.random() < 0.5:
            return {"h264_crf": u(26.0, 34.0)}
        return {"h264_bitrate_kbps": u(800.0, 3000.0)}
    if d == "roofs":
        return {"roof_cover": u(0.1, 0.3), "roof_height_m": (u(5.0, 15.0), u(20.0, 40.0))}
    if d == "illumination":
        return {
            "illumination_swing": u(0.1, 0.3),
            "illumination_period_s": u(0.5, 1.0) * seconds,
            "cloud_shadow": u(0.15, 0.4),
            "cloud_speed_mps": u(5.0, 20.0),
            "exposure_steps": int(rng.integers(0, 3)),
        }
    if d == "drift":
        return {"heading_drift_deg": u(5.0, 30.0), "altitude_drift_frac": u(0.02, 0.08)}
    raise ValueError(f"unknown disturbance {d!r}")


def stress_sweep(
    n: int = 50,
    seed: int = 0,
    width: int = 1280,
    height: int = 720,
    seconds: float = 4.0,
    fps: float = 25.0,
) -> list[SweepClip]:
    """``n`` seeded short clips (``seconds`` long at ``fps``) across all disturbances and
    their combinations; clip k has seed ``seed * 1000 + k``.

    The sweep keeps the raw OU wind drift (``drift_response_s`` 0, unlike the sky-hard
    presets), so its figures stay comparable from stop to stop. Its 2D settings barely
    notice (the jerky translation is about a pixel per frame); the gyro cannot see it.
    Drawn with the presets' 0.5 s response instead, the clips change and the sweep's
    aggregates with them: combi-per's mean of clip means 0.150 -> 0.155 px, and 2 of 50
    clips where combi-per is more than 0.05 px worse than reglpos-per (s19 by 0.085 px,
    s42 by 0.060 px) where the raw drift has none."""
    if n < 1 or seconds <= 0.0:
        raise ValueError("n >= 1 and seconds > 0")
    out = []
    for k in range(n):
        family = FAMILIES[k % len(FAMILIES)]
        rng = np.random.default_rng([seed, k, 0x5EED])
        fields: dict[str, Any] = {
            "width": width,
            "height": height,
            "fps": fps,
            "n_frames": max(round(seconds * fps), 2),
            "seed": seed * 1000 + k,
            "n_cars": int(rng.integers(10, 41)),
        }
        for d in family:
            fields.update(_fields(d, rng, seconds))
        scale = width / 1280.0  # magnitudes in px are drawn for 720p
        for key in ("gust_px", "gust_tilt_px"):
            if key in fields:
                fields[key] *= scale
        if "vibration_px" in fields:
            fields["vibration_px"] = tuple(v * scale for v in fields["vibration_px"])
        name = f"s{k:02d}-" + ("all" if family == DISTURBANCES else "+".join(family))
        out.append(SweepClip(name, family, SceneConfig.calm(**fields)))
    return out
