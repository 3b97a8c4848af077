"""The sky-hard effects: determinism and random access per effect, masks, light, H.264."""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
import pytest

from service.sim.synthetic import SceneConfig, SyntheticClip

SMALL: dict[str, Any] = {"width": 320, "height": 180, "n_frames": 60, "seed": 7}

EFFECTS: dict[str, dict[str, Any]] = {
    "gust_px": {"gusts": 1, "gust_px": 20.0, "gust_tilt_px": 40.0, "gust_s": 0.4},
    "drift": {"heading_drift_deg": 20.0, "altitude_drift_frac": 0.08},
    "vibration": {"vibration_px": (2.0, 4.0)},
    "rolling_shutter": {"readout_s": 0.03, "vibration_px": (2.0, 4.0)},
    "distortion": {"distortion": (-0.12, 0.0, 0.0, 0.0, 0.0)},
    "motion_blur": {"exposure_s": 0.02, "vibration_px": (3.0, 4.0)},
    "roofs": {"roof_cover": 0.25},
    "blanks": {"blank_frames": 5},
    "occluder": {"occluder_frames": 12, "occluder_runs": 2},
    "low_light": {"light_gain": 0.35, "noise": 4.0, "shot_noise": 7.5},
    "illumination": {"illumination_swing": 0.25, "illumination_period_s": 1.0},
    "clouds": {"cloud_shadow": 0.3, "cloud_speed_mps": 20.0},
    "exposure_steps": {"exposure_steps": 2},
    "h264": {"h264_crf": 30.0, "h264_gop": 10},
}


@pytest.mark.parametrize("name", list(EFFECTS))
def test_each_effect_is_deterministic_and_randomly_accessible(name: str) -> None:
    cfg = SceneConfig.calm(**SMALL, **EFFECTS[name])
    a, b = SyntheticClip(cfg), SyntheticClip(cfg)
    order = [37, 3, 58, 37, 12]
    frames = [a.frame(i) for i in order]
    assert np.array_equal(frames[0], frames[3])
    seq = {i: f for i, f in enumerate(b) if i in order}  # iteration, another instance
    for i, f in zip(order, frames, strict=True):
        assert np.array_equal(f, seq[i][0])
        assert np.array_equal(a.homography(i), seq[i][1])
    plain = SyntheticClip(SceneConfig.calm(**SMALL))
    changed = [not np.array_equal(plain.frame(i), f) for i, (f, _) in enumerate(b)]
    assert any(changed)  # the effect does something


def test_defaults_take_the_legacy_path_and_new_fields_change_nothing_else() -> None:
    clip = SyntheticClip(SceneConfig.windy(**SMALL))
    assert not clip._effects.active and clip._effects.codec is None
    # an IMU-only change never touches the frames or the truth
    other = SyntheticClip(SceneConfig.windy(**SMALL, gyro_noise=0.01, imu_rate_hz=333.0))
    assert np.array_equal(clip.frame(20), other.frame(20))
    assert np.array_equal(clip.homography(20), other.homography(20))


def test_new_motion_components_are_the_stated_size() -> None:
    cfg = SceneConfig.calm(**SMALL, gusts=1, gust_tilt_px=40.0, gust_px=0.0, gust_m=0.0, gust_s=0.3)
    clip = SyntheticClip(cfg)
    calm = SyntheticClip(SceneConfig.calm(**SMALL))
    t = clip.middle_row_times()
    lean = np.linalg.norm(clip.path.angles(t)[0][:, :2] - calm.path.angles(t)[0][:, :2], axis=1)
    f = clip.intrinsics[0, 0]
    assert f * np.tan(lean.max()) == pytest.approx(40.0, rel=0.02)  # the lean, in px
    drift = SyntheticClip(SceneConfig.calm(**SMALL, heading_drift_deg=26.0, yaw_std_deg=0.0))
    _, _, yaw_end = drift.path.angles(drift.middle_row_times()[-1:])[0][0]
    _, _, yaw_0 = drift.path.angles(drift.middle_row_times()[:1])[0][0]
    assert abs(math.degrees(yaw_end - yaw_0)) == pytest.approx(26.0, abs=1.0)
    vib = SyntheticClip(SceneConfig.calm(**SMALL, vibration_px=(2.0, 4.0)))
    assert vib.path.vibration is not None
    t = np.linspace(0, 2.4, 2000)
    ang, _ = vib.path.vibration.angles(t)
    peak_px = np.abs(ang[:, :2]).max() * vib.intrinsics[0, 0]
    assert 1.0 < peak_px <= 4.0 + 1e-9


def test_masks_blank_frames_and_occluders() -> None:
    cfg = SceneConfig.calm(**SMALL, blank_frames=5, occluder_frames=12, occluder_runs=2)
    clip = SyntheticClip(cfg)
    blank = [i for i in range(60) if clip.masks(i).blank]
    runs = np.flatnonzero(clip._effects.occ_run >= 0)
    occluded = [i for i in range(60) if clip.masks(i).occluder.any()]
    assert len(blank) == 5 and 0 not in blank
    assert len(runs) == 12 and 0 not in runs  # a blank frame may fall inside a run
    assert occluded == [i for i in runs if i not in blank]
    for i in blank:
        f = clip.frame(i)
        assert f.std() < 1.0 or f.std() > 60.0  # uniform, or noise
        assert not clip.ground_mask(i).any()
    i = occluded[len(occluded) // 2]
    share = clip.masks(i).occluder.mean()
    assert 0.03 < share < 0.8
    assert clip.ground_mask(i).mean() < 1.0 - share + 1e-9


def test_roofs_occlude_the_ground_with_parallax() -> None:
    clip = SyntheticClip(SceneConfig.rooftops(**SMALL, n_cars=0, noise=0.0))
    m = clip.masks(30)
    assert 0.1 < m.structures.mean() < 0.5
    # ground pixels agree with the ground-plane truth; roof pixels do not (parallax)
    ref = cv2.cvtColor(clip.reference_view(), cv2.COLOR_BGR2GRAY).astype(np.float32)
    u, v = np.meshgrid(np.arange(320.0), np.arange(180.0))
    dense = clip.true_points(30, np.column_stack([u.ravel(), v.ravel()])).reshape(180, 320, 2)
    pulled = cv2.remap(ref, dense.astype(np.float32), None, cv2.INTER_LINEAR)
    diff = np.abs(cv2.cvtColor(clip.frame(30), cv2.COLOR_BGR2GRAY).astype(np.float32) - pulled)
    inner = np.zeros_like(m.ground)
    inner[10:-10, 10:-10] = True
    ground = cv2.erode(m.ground.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert np.median(diff[ground & inner]) < 3.0  # interpolation only
    assert np.median(diff[m.structures & inner]) > 2 * np.median(diff[ground & inner]) + 3


def test_light_effects() -> None:
    kw = {**SMALL, "n_frames": 400, "n_cars": 0}
    swing = SyntheticClip(SceneConfig.calm(**kw, noise=0.0, illumination_swing=0.25))
    assert np.ptp(swing._effects.gain) == pytest.approx(0.25, abs=1e-9)
    steady = SyntheticClip(SceneConfig.calm(**kw, noise=0.0))
    ratio = [swing.frame(i).mean() / steady.frame(i).mean() for i in range(0, 400, 40)]
    assert np.ptp(ratio) > 0.15
    clouds = SyntheticClip(SceneConfig.calm(**kw, cloud_shadow=0.4, cloud_cover=0.5, noise=0.0))
    field = clouds._effects.light_field(10)
    assert field is not None and field.min() < 0.75 and field.max() > 0.99
    dark = SyntheticClip(SceneConfig.low_light(**kw, h264_crf=0.0, exposure_s=0.0))
    clean = SyntheticClip(
        SceneConfig.low_light(**kw, h264_crf=0.0, exposure_s=0.0, shot_noise=0.0, noise=0.0)
    )
    f, g = dark.frame(5).astype(np.float32), clean.frame(5).astype(np.float32)
    assert f.mean() == pytest.approx(0.35 * steady.frame(5).mean(), rel=0.05)
    assert 4.5 < (f - g).std() < 8.0  # sigma ~6 DN at these signal levels


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return 10.0 * math.log10(255.0**2 / mse)


def test_h264_lowers_psnr_to_a_realistic_range() -> None:
    kw = {"width": 640, "height": 360, "n_frames": 25, "seed": 3, "h264_gop": 25}
    out = {}
    for crf in (20.0, 30.0, 38.0):
        clip = SyntheticClip(SceneConfig.windy(**kw, h264_crf=crf))
        psnr = np.mean([_psnr(clip.frame(i), clip.raw_frame(i)) for i in (0, 12, 24)])
        kbps = sum(clip.packet_bytes(i) for i in range(25)) * 8 / 1000.0
        out[crf] = (psnr, kbps)
    assert out[20.0][0] > out[30.0][0] > out[38.0][0]
    assert out[20.0][1] > out[30.0][1] > out[38.0][1]
    assert 28.0 < out[30.0][0] < 40.0  # crf 30: visibly lossy, still a usable stream
    rate = SyntheticClip(SceneConfig.windy(**kw, h264_bitrate_kbps=1000.0))
    bits = sum(rate.packet_bytes(i) for i in range(25)) * 8 / 1000.0
    assert bits == pytest.approx(1000.0, rel=0.5)  # 1 s of video at ~1 Mbit/s
