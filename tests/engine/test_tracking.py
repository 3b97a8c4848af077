"""Corners and tracks on images of known content: what is weak on ground with nothing to
track but its noise, and which tracks match their patch from one frame to the next."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.engine.config import LossConfig, TrackerConfig
from service.engine.image import normalize_local
from service.engine.tracking import (
    LKTracker,
    detect_corners,
    matches_its_patch,
    patch_std,
    weak_corners,
)
from service.sim import SceneConfig, SyntheticClip
from tests.fixtures import smooth_ground

CFG = TrackerConfig()
PROC = (576, 324)  # the default processing size of a 16:9 feed


def _processing(gray: np.ndarray) -> np.ndarray:
    """As the engine sees it: at the processing size, locally normalised."""
    small = np.asarray(cv2.resize(gray, PROC, interpolation=cv2.INTER_AREA), np.uint8)
    return normalize_local(small, CFG.photometric_sigma, CFG.photometric_floor)


def _noisy(gray: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    noise = np.random.default_rng(seed).normal(0.0, sigma, gray.shape)
    return np.asarray(np.clip(gray + noise, 0, 255), np.uint8)


def _grass(shift: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """A fine random texture at 1280x720 (blurred white noise: grass, gravel), moved by
    ``shift`` (px)."""
    rng = np.random.default_rng(4)
    tex = cv2.GaussianBlur(rng.integers(0, 256, (760, 1320), dtype=np.uint8), (0, 0), 2.0)
    m = np.array([[1.0, 0.0, 20.0 + shift[0]], [0.0, 1.0, 20.0 + shift[1]]])
    return np.asarray(cv2.warpAffine(tex, m, (1280, 720), flags=cv2.INTER_LINEAR), np.float64)


@pytest.mark.parametrize("sigma", [1.0, 3.0, 8.0])
@pytest.mark.parametrize("size", [(640, 360), (1920, 1080)])
def test_the_corners_of_noise_on_ground_with_nothing_to_track_are_weak(
    sigma: float, size: tuple[int, int]
) -> None:
    """A smooth shading plus sensor noise (at the frame size, before the downscaling
    correlates it): OpenCV's relative threshold returns 200 corners, noise. Fewer than a
    registration needs are not weak (at 1 grey level of noise the shading's own
    curvature shows here and there)."""
    img = _processing(_noisy(smooth_ground(3, size), sigma, seed=int(sigma)))
    pts = detect_corners(img, CFG)
    assert len(pts) == CFG.max_corners
    strong = int(np.count_nonzero(~weak_corners(img, pts, CFG.noise_corners)))
    assert strong < LossConfig().min_inliers
    if sigma >= 3.0:
        assert strong == 0
    assert not weak_corners(img, pts, 0.0).any()  # 0: the test is off


def test_the_corners_of_a_textured_view_are_not_weak() -> None:
    """The simulator's procedural ground (roads, fields, cars) at 720p with its noise."""
    clip = SyntheticClip(SceneConfig.calm(width=1280, height=720, n_frames=2, seed=1))
    img = _processing(cv2.cvtColor(clip.frame(0), cv2.COLOR_BGR2GRAY).astype(np.float64))
    pts = detect_corners(img, CFG)
    assert len(pts) == CFG.max_corners
    assert not weak_corners(img, pts, CFG.noise_corners).any()


def _match_share(before: np.ndarray, after: np.ndarray) -> tuple[float, int]:
    """Share of the weak corners of ``before`` whose tracks into ``after`` match."""
    pts = detect_corners(before, CFG)
    weak = weak_corners(before, pts, CFG.noise_corners)
    tracks = LKTracker(CFG).track(before, after, pts)
    ok = matches_its_patch(tracks, patch_std(before, pts, CFG.lk_window))
    return float(ok[weak[tracks.index]].mean()), int(weak.sum())


def test_the_weak_corners_of_a_fine_texture_match_in_the_next_frame() -> None:
    """One image cannot tell a fine random texture from noise (its corners are as weak),
    the next frame can: the texture is there again, moved, with fresh noise."""
    before = _processing(_noisy(_grass(), 2.0, seed=1))
    after = _processing(_noisy(_grass((3.4, -1.7)), 2.0, seed=2))
    share, weak = _match_share(before, after)
    assert weak >= 100  # the test below is what keeps these corners
    assert share >= 0.95


def test_the_tracks_of_noise_do_not_match() -> None:
    """Texture-poor ground: its corners are noise, drawn afresh in the next frame."""
    ground = smooth_ground(3, (1280, 720)).astype(np.float64)
    before = _processing(_noisy(ground, 3.0, seed=1))
    after = _processing(_noisy(ground, 3.0, seed=2))
    share, weak = _match_share(before, after)
    assert weak >= 0.95 * CFG.max_corners
    assert share <= 0.15


def test_a_blank_image_has_no_corners() -> None:
    blank = np.full((324, 576), 90, np.uint8)
    pts = detect_corners(blank, CFG)
    assert len(pts) == 0 and len(weak_corners(blank, pts, CFG.noise_corners)) == 0
