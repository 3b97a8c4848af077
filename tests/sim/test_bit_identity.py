"""With every new effect off, the presets render the same bytes as before the sky-hard
generator (the engine benchmark's published numbers depend on them).

The frame hashes were captured from the generator of commit a7acd79, before any change:
sha256 (first 16 hex digits) of a few frames and their car masks; captured again on
2026-12-25 when the sensor noise became a fresh draw for every frame
(``service.sim.photometric.FrameNoise``: it had been a shifted crop of one of four fixed
fields, so KLT could track it), the only change to these frames. The homographies were
hashed the same way until, on a machine of 2026-12-22, their last bits differed while the
frames stayed bit-identical, with the same hashes under numpy 2.3.5 and 2.4.6 and scipy
1.16 and 1.17 (so most likely the CPU: numpy dispatches its SIMD code by CPU features).
They are now checked by a weighted sum of every normalised homography, to 1e-10 relative,
which any real change of the path moves by far more (a 0.01 px shift of one frame moves
the calm clip's by 6e-6 relative).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from service.sim.synthetic import SceneConfig, SyntheticClip

Preset = Callable[..., SceneConfig]

_TEX = np.random.default_rng(5).integers(0, 255, (400, 600, 3), dtype=np.uint8)

CASES: dict[str, tuple[Preset, dict[str, Any], tuple[int, ...], float, str]] = {
    "calm": (
        SceneConfig.calm,
        {"width": 320, "height": 180, "n_frames": 300, "seed": 11},
        (0, 1, 150, 299),
        1647.9030485399394,
        "342865b2db469f6a",
    ),
    "windy": (
        SceneConfig.windy,
        {"width": 320, "height": 180, "n_frames": 300, "seed": 12},
        (0, 77, 200, 299),
        5381.142170612371,
        "cbb66bb95370a142",
    ),
    "heavy_traffic": (
        SceneConfig.heavy_traffic,
        {"width": 256, "height": 144, "n_frames": 200, "seed": 13},
        (0, 99, 199),
        279.1438970308268,
        "ef699fbb863d85c8",
    ),
    "low_altitude": (
        SceneConfig.low_altitude,
        {"width": 384, "height": 216, "n_frames": 250, "seed": 14, "fps": 12.5},
        (0, 60, 249),
        719.5537977419667,
        "9509e19fb360e376",
    ),
    "windy_tex": (
        SceneConfig.windy,
        {"width": 320, "height": 180, "n_frames": 200, "seed": 15, "texture": _TEX},
        (0, 120, 199),
        28.604712262728583,
        "7ae8d2a2610faf08",
    ),
    "windy_720p": (
        SceneConfig.windy,
        {"width": 1280, "height": 720, "n_frames": 400, "seed": 3},
        (0, 333),
        59925.04885058948,
        "4267be38d12bf06a",
    ),
}


def _path_sum(clip: SyntheticClip) -> float:
    """Every homography (normalised), weighted by fixed pseudo-random weights and summed."""
    hs = np.stack([clip.homography(i) for i in range(len(clip))])
    hs = hs / hs[:, 2:3, 2:3]
    weights = np.random.default_rng(0).uniform(0.5, 1.5, hs.shape)
    return float(np.sum(hs * weights))


def _frames_hash(clip: SyntheticClip, frames: tuple[int, ...], masks: bool = True) -> str:
    f = hashlib.sha256()
    for i in frames:
        f.update(clip.frame(i).tobytes())
        if masks:
            f.update(clip.foreground_mask(i).tobytes())
    return f.hexdigest()[:16]


@pytest.mark.parametrize("name", list(CASES))
def test_presets_render_the_bytes_they_always_did(name: str) -> None:
    preset, kwargs, frames, want_path, want_frames = CASES[name]
    clip = SyntheticClip(preset(**kwargs))
    assert _path_sum(clip) == pytest.approx(want_path, rel=1e-10, abs=0.0)
    assert _frames_hash(clip, frames) == want_frames


@pytest.mark.media
def test_engine_bench_clip_is_unchanged() -> None:
    """The engine benchmark's default clip: 1080p windy over the campus orthophoto."""
    import cv2

    from service.media.shared import find_shared_dir

    shared = find_shared_dir()
    path = None if shared is None else shared / "aerial" / _BENCH_TEXTURE
    if path is None or not path.is_file():
        pytest.skip("shared/aerial not found")
    tex = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    cfg = SceneConfig.windy(width=1920, height=1080, n_frames=3000, seed=0, n_cars=30, texture=tex)
    clip = SyntheticClip(cfg)
    assert _path_sum(clip) == pytest.approx(308898.83510796446, rel=1e-10, abs=0.0)
    assert _frames_hash(clip, (0, 1500, 2999), masks=False) == "74b7b00ef0fbc78e"


_BENCH_TEXTURE = "campus_roundabout_orthophoto_cropped_2612x3940.jpg"
