"""With every new effect off, the presets render the same bytes as before the sky-hard
generator (the engine benchmark's published numbers depend on them).

The hashes were captured from the generator of commit a7acd79, before any change: sha256
(first 16 hex digits) of every homography, and of a few frames and their car masks.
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

CASES: dict[str, tuple[Preset, dict[str, Any], tuple[int, ...], str, str]] = {
    "calm": (
        SceneConfig.calm,
        {"width": 320, "height": 180, "n_frames": 300, "seed": 11},
        (0, 1, 150, 299),
        "e93b485c965361e6",
        "fad2e3817c94a6ef",
    ),
    "windy": (
        SceneConfig.windy,
        {"width": 320, "height": 180, "n_frames": 300, "seed": 12},
        (0, 77, 200, 299),
        "8a9a6370dae54d93",
        "ae86d77474bc22db",
    ),
    "heavy_traffic": (
        SceneConfig.heavy_traffic,
        {"width": 256, "height": 144, "n_frames": 200, "seed": 13},
        (0, 99, 199),
        "51ecae38cae6fcf4",
        "df39e642f89ce6e6",
    ),
    "low_altitude": (
        SceneConfig.low_altitude,
        {"width": 384, "height": 216, "n_frames": 250, "seed": 14, "fps": 12.5},
        (0, 60, 249),
        "cbf057a6b0305072",
        "77bb90b7e421bb2e",
    ),
    "windy_tex": (
        SceneConfig.windy,
        {"width": 320, "height": 180, "n_frames": 200, "seed": 15, "texture": _TEX},
        (0, 120, 199),
        "b3b5a703863af127",
        "ad718fca587775da",
    ),
    "windy_720p": (
        SceneConfig.windy,
        {"width": 1280, "height": 720, "n_frames": 400, "seed": 3},
        (0, 333),
        "34fd1b146d12bb8e",
        "2635027a48805fd5",
    ),
}


def _hashes(clip: SyntheticClip, frames: tuple[int, ...]) -> tuple[str, str]:
    h = hashlib.sha256()
    for i in range(len(clip)):
        h.update(clip.homography(i).tobytes())
    f = hashlib.sha256()
    for i in frames:
        f.update(clip.frame(i).tobytes())
        f.update(clip.foreground_mask(i).tobytes())
    return h.hexdigest()[:16], f.hexdigest()[:16]


@pytest.mark.parametrize("name", list(CASES))
def test_presets_render_the_bytes_they_always_did(name: str) -> None:
    preset, kwargs, frames, want_h, want_f = CASES[name]
    got_h, got_f = _hashes(SyntheticClip(preset(**kwargs)), frames)
    assert (got_h, got_f) == (want_h, want_f)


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
    h = hashlib.sha256()
    clip = SyntheticClip(cfg)
    for i in range(len(clip)):
        h.update(clip.homography(i).tobytes())
    f = hashlib.sha256()
    for i in (0, 1500, 2999):
        f.update(clip.frame(i).tobytes())
    assert (h.hexdigest()[:16], f.hexdigest()[:16]) == ("a68694a0d852632a", "60f335bbaf1bfa37")


_BENCH_TEXTURE = "campus_roundabout_orthophoto_cropped_2612x3940.jpg"
