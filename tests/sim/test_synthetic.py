"""Synthetic ground-truth clips: determinism, exact homographies, bounds, rendering."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.sim.synthetic import SceneConfig, SyntheticClip


def _corners(w: int, h: int) -> np.ndarray:
    return np.array([[0.0, 0.0, 1.0], [w - 1, 0.0, 1.0], [w - 1, h - 1, 1.0], [0.0, h - 1, 1.0]])


def _apply(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    q = pts @ m.T
    return np.asarray(q[:, :2] / q[:, 2:3])


def test_frame_shape_dtype_and_len(small_clip: SyntheticClip) -> None:
    f = small_clip.frame(0)
    assert f.shape == (180, 320, 3) and f.dtype == np.uint8
    assert len(small_clip) == 120
    assert small_clip.homography(0) == pytest.approx(np.eye(3), abs=1e-12)
    with pytest.raises(IndexError):
        small_clip.frame(120)
    with pytest.raises(IndexError):
        small_clip.homography(-1)


def test_same_seed_same_bytes_and_random_access_equals_iteration(
    small_scene: SceneConfig, small_clip: SyntheticClip
) -> None:
    other = SyntheticClip(small_scene)
    for i in (0, 1, 57, 119):
        assert np.array_equal(small_clip.frame(i), other.frame(i))
        assert np.array_equal(small_clip.homography(i), other.homography(i))
    for i, (frame, h) in enumerate(small_clip):
        if i in (0, 3, 64):
            assert np.array_equal(frame, small_clip.frame(i))
            assert np.array_equal(h, small_clip.homography(i))
        if i > 64:
            break
    different = SyntheticClip(SceneConfig.calm(width=320, height=180, n_frames=120, seed=4))
    assert not np.array_equal(different.frame(10), small_clip.frame(10))


def test_homography_maps_projected_ground_points(small_clip: SyntheticClip) -> None:
    """Project ground points into frame i and frame 0 with the camera model; H_i must map one
    to the other (exactly, up to float rounding)."""
    rng = np.random.default_rng(0)
    ground = np.column_stack([rng.uniform(-40, 40, 50), rng.uniform(-20, 20, 50), np.ones(50)])
    g0 = small_clip.ground_to_image(0)
    for i in (1, 30, 119):
        p_i = _apply(small_clip.ground_to_image(i), ground)
        p_0 = _apply(g0, ground)
        mapped = _apply(small_clip.homography(i), np.column_stack([p_i, np.ones(50)]))
        assert np.abs(mapped - p_0).max() < 1e-6


def test_nadir_reference_camera_geometry() -> None:
    """Frame 0 looks straight down: a ground metre spans 1 / gsd px at the image centre."""
    clip = SyntheticClip(SceneConfig.calm(width=320, height=180, n_frames=2, noise=0.0))
    g0 = clip.ground_to_image(0)
    a, b = _apply(g0, np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]]))
    assert a == pytest.approx([159.5, 89.5], abs=1e-9)  # camera starts above the origin
    assert np.linalg.norm(b - a) == pytest.approx(1.0 / clip.gsd_m, rel=1e-9)
    assert clip.gsd_m == pytest.approx(120.0 / 320.0)


def test_rendered_frames_agree_with_ground_truth() -> None:
    """Warping frame i into the reference with H_i reproduces frame 0 (no cars, no noise) up to
    interpolation; without the warp the frames differ a lot."""
    cfg = SceneConfig.windy(
        width=320, height=180, n_frames=400, seed=1, n_cars=0, noise=0.0, flicker=0.0
    )
    clip = SyntheticClip(cfg)
    ref = cv2.cvtColor(clip.frame(0), cv2.COLOR_BGR2GRAY).astype(np.float32)
    for i in (150, 399):
        cur = cv2.cvtColor(clip.frame(i), cv2.COLOR_BGR2GRAY)
        warped = cv2.warpPerspective(cur, clip.homography(i), (320, 180), flags=cv2.INTER_LINEAR)
        valid_u8 = cv2.warpPerspective(
            np.full((180, 320), 255, np.uint8),
            clip.homography(i),
            (320, 180),
            flags=cv2.INTER_NEAREST,
        )
        valid = cv2.erode(valid_u8, np.ones((5, 5), np.uint8)) > 0
        assert valid.mean() > 0.5
        aligned = np.abs(warped.astype(np.float32) - ref)[valid]
        raw = np.abs(cur.astype(np.float32) - ref)
        assert np.median(aligned) < 3.0
        assert aligned.mean() < 0.4 * raw.mean()


@pytest.mark.parametrize(
    "cfg",
    [
        SceneConfig.windy(width=320, height=180, n_frames=600, seed=2),
        SceneConfig.heavy_traffic(width=256, height=256, n_frames=300, seed=5),
        SceneConfig.windy(
            width=320,
            height=180,
            n_frames=600,
            seed=2,
            yaw_event_deg=60.0,
            texture=np.random.default_rng(0).integers(0, 255, (150, 200, 3), dtype=np.uint8),
        ),
    ],
)
def test_camera_never_sees_outside_the_texture(cfg: SceneConfig) -> None:
    clip = SyntheticClip(cfg)
    th, tw = clip.texture_shape
    corners = _corners(cfg.width, cfg.height)
    corners[:, :2] += [[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]
    for i in range(len(clip)):
        uv = _apply(np.linalg.inv(clip.texture_to_image(i)), corners)
        assert uv.min() >= 1.0 and uv[:, 0].max() <= tw - 2 and uv[:, 1].max() <= th - 2


def test_small_caller_texture_is_stretched_and_reported() -> None:
    tex = np.random.default_rng(0).integers(0, 255, (120, 160), dtype=np.uint8)
    clip = SyntheticClip(SceneConfig.calm(width=320, height=180, n_frames=50, texture=tex))
    assert clip.texels_per_px < 0.5  # a 160-texel-wide texture for a 320-px-wide view
    assert clip.frame(10).shape == (180, 320, 3)


def test_presets_move_more_when_windy() -> None:
    def max_motion(cfg: SceneConfig) -> float:
        clip = SyntheticClip(cfg)
        c = _corners(cfg.width, cfg.height)
        return max(
            float(np.abs(_apply(clip.homography(i), c) - c[:, :2]).max()) for i in range(len(clip))
        )

    kw = {"width": 320, "height": 180, "n_frames": 1500, "seed": 0, "n_cars": 0}
    calm = max_motion(SceneConfig.calm(**kw))
    windy = max_motion(SceneConfig.windy(**kw))
    assert 0.5 < calm < windy
    assert windy > 10.0  # yaw turns and an altitude change move the corners by many px


def test_exposure_events_change_brightness_smoothly() -> None:
    kw = {"width": 160, "height": 90, "n_frames": 500, "seed": 0, "n_cars": 0, "noise": 0.0}
    steady = SyntheticClip(SceneConfig.calm(**kw))
    swings = SyntheticClip(SceneConfig.low_altitude(**kw, exposure_event_gain=0.4))
    means = np.array([swings.frame(i).mean() / steady.frame(i).mean() for i in range(0, 500, 5)])
    assert swings.config.exposure_events == 3
    assert np.abs(means - 1.0).max() > 0.15  # at least one swing of > 15%
    assert np.abs(np.diff(means)).max() < 0.1  # smooth: < 10% per 5 frames


def test_low_altitude_cars_are_large() -> None:
    clip = SyntheticClip(SceneConfig.low_altitude(width=320, height=180, n_frames=100, seed=1))
    share = max(clip.foreground_mask(i).mean() for i in range(0, 100, 10))
    assert share > 0.03  # a few cars cover several % of the view (vs ~1.5% for calm)


def test_cars_move_and_noise_is_fresh(small_clip: SyntheticClip) -> None:
    a = small_clip.frame(0).astype(np.int16)
    b = small_clip.frame(1).astype(np.int16)
    diff = np.abs(a - b).max(axis=2)
    assert diff.mean() > 0.5  # noise changes everywhere
    assert (diff > 60).sum() > 10  # cars moved


def test_the_noise_of_one_frame_is_no_shifted_copy_of_another_s() -> None:
    """A sensor draws its noise afresh for every frame. Over flat ground, no shift of
    one frame's noise lines up with another's (phase correlation finds no peak), so KLT
    has nothing to track there; crops of a few fixed noise fields (the earlier way: four,
    so of any five frames two shared one) line up exactly, at their offsets."""
    flat = np.full((400, 600, 3), 128, np.uint8)
    cfg = SceneConfig.calm(
        width=320, height=180, n_frames=8, seed=3, n_cars=0, flicker=0.0, texture=flat
    )
    clip = SyntheticClip(cfg)
    noise = [clip.frame(i)[:, :, 1].astype(np.float64) - 128.0 for i in range(len(clip))]
    assert all(1.7 <= float(n.std()) <= 2.3 for n in noise)  # cfg.noise: 2 DN
    peaks = [cv2.phaseCorrelate(a, b)[1] for k, a in enumerate(noise) for b in noise[k + 1 :]]
    assert max(peaks) < 0.2, max(peaks)  # 0.065 here; a shifted copy: above 0.9
    assert cv2.phaseCorrelate(noise[0], np.roll(noise[0], (3, 5), (0, 1)))[1] > 0.5  # can fail


def test_background_and_foreground_mask_explain_the_frame(small_clip: SyntheticClip) -> None:
    i = 40
    frame = small_clip.frame(i).astype(np.int16)
    bg = small_clip.background(i).astype(np.int16)
    movers = small_clip.foreground_mask(i)
    assert movers.shape == (180, 320) and 0.001 < movers.mean() < 0.2
    diff = np.abs(frame - bg).max(axis=2)
    assert np.median(diff[~movers]) <= 4  # sensor noise only (std 2 DN)
    assert np.median(diff[movers]) > 10  # cars and shadows


@pytest.mark.parametrize(
    "bad",
    [
        {"width": 8},
        {"n_frames": 0},
        {"fps": 0.0},
        {"fov_deg": 170.0},
        {"n_cars": -1},
        {"noise": -1.0},
        {"exposure_event_gain": 0.95},
        {"exposure_events": -1},
        {"n_roads": 0, "n_loops": 0},
        {"texture": np.zeros((10, 10, 3), np.uint8)},
        {"texture": np.zeros((100, 100, 4), np.uint8)},
        {"texture": np.zeros((100, 100), np.float32)},
    ],
)
def test_invalid_config_is_rejected(bad: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        SceneConfig(**bad)  # type: ignore[arg-type]
