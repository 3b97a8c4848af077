"""ViBe: static scenes stay background, a moving square is foreground, determinism."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from service.quality import ViBe


def _smooth_scene(h: int = 120, w: int = 160, seed: int = 0) -> NDArray[np.uint8]:
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.uniform(40, 200, (h // 10, w // 10)).astype(np.float32), (w, h))
    return np.asarray(img, dtype=np.uint8)


def _noisy(img: np.ndarray, rng: np.random.Generator, std: float = 3.0) -> NDArray[np.uint8]:
    return np.asarray(np.clip(img + rng.normal(0, std, img.shape), 0, 255), dtype=np.uint8)


def test_first_frame_initialises_and_static_scene_stays_background() -> None:
    scene = _smooth_scene()
    rng = np.random.default_rng(1)
    vibe = ViBe(seed=0)
    assert not vibe.initialized
    assert not vibe.apply(_noisy(scene, rng)).any()
    assert vibe.initialized
    ratios = [vibe.apply(_noisy(scene, rng)).mean() for _ in range(30)]
    assert max(ratios) < 0.002


def test_moving_square_is_foreground_where_it_is() -> None:
    h, w = 120, 160
    bg = np.full((h, w), 60, np.uint8)
    vibe = ViBe(seed=3)
    vibe.apply(bg)
    for _ in range(10):
        vibe.apply(bg)
    for t in range(20):
        frame = bg.copy()
        x0 = 10 + 5 * t
        frame[40:70, x0 : x0 + 30] = 200
        fg = vibe.apply(frame)
    square = np.zeros((h, w), bool)
    square[40:70, x0 : x0 + 30] = True
    inter = (fg & square).sum()
    union = (fg | square).sum()
    assert inter / union > 0.95
    assert (fg & ~square).sum() == 0  # the trail behind it is background again


def test_valid_mask_excludes_pixels_and_is_checked() -> None:
    scene = _smooth_scene()
    vibe = ViBe()
    vibe.apply(scene)
    changed = np.full_like(scene, 250)
    valid = np.zeros(scene.shape, bool)
    valid[:, :80] = True
    fg = vibe.apply(changed, valid)
    assert fg[:, :80].mean() > 0.9 and not fg[:, 80:].any()
    with pytest.raises(ValueError):
        vibe.apply(scene, np.ones((10, 10), bool))


def test_same_seed_same_masks_and_colour_input() -> None:
    rng = np.random.default_rng(5)
    frames: list[NDArray[np.uint8]] = [
        np.asarray(cv2.cvtColor(_noisy(_smooth_scene(), rng, 15.0), cv2.COLOR_GRAY2BGR))
        for _ in range(12)
    ]
    a, b = ViBe(seed=7), ViBe(seed=7)
    for f in frames:
        assert np.array_equal(a.apply(f), b.apply(f))
    c = ViBe(seed=8)
    masks_c = [c.apply(f) for f in frames]
    a.reset()
    masks_a = [a.apply(f) for f in frames]
    assert any(not np.array_equal(x, y) for x, y in zip(masks_a, masks_c, strict=True))


def test_ghost_is_absorbed_by_spatial_propagation() -> None:
    """An object present in the first frame leaves: its ghost is foreground at first and is
    eaten from its border by the neighbours' propagated samples."""
    bg = _smooth_scene()
    first_frame = bg.copy()
    first_frame[50:70, 70:90] = 230
    vibe = ViBe(seed=0)
    vibe.apply(first_frame)
    first = int(vibe.apply(bg).sum())
    for _ in range(300):
        last = int(vibe.apply(bg).sum())
    assert first >= 18 * 18  # the outer ring was initialised from outside neighbours
    assert last < 0.5 * first


def test_invalid_parameters() -> None:
    with pytest.raises(ValueError):
        ViBe(n_samples=2, min_matches=3)
    with pytest.raises(ValueError):
        ViBe(radius=0)
    with pytest.raises(ValueError):
        ViBe().apply(np.zeros((4, 4), np.float32))
