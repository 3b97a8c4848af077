"""``stillpoint evaluate`` runs the gyro settings on a rolling-shutter synthetic clip next to
the 2D settings (the clip's camera model and IMU log), and skips them on a clip without
IMU with the reason."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from service.evaluation.clips import SyntheticSpec, open_source, quick_suite, video_source
from service.evaluation.runner import DEFAULT_METHODS, STILLPOINT, RunOptions, evaluate_clip

METHODS = ["combi-per", "combi-per-gyro", "gyro-slerp", "raw"]


def test_quick_suite_has_a_rolling_shutter_clip_and_the_defaults_the_gyro_settings() -> None:
    specs = {s.name: s for s in quick_suite()}
    rs = specs["syn-rolling-shutter"]
    assert isinstance(rs, SyntheticSpec) and rs.profile == "rolling_shutter"
    assert {"combi-per-gyro", "gyro-slerp", "gyro-ukf"} <= set(DEFAULT_METHODS)
    assert "gyro-regression" not in STILLPOINT  # offline only


def test_gyro_settings_run_on_a_rolling_shutter_clip(tmp_path: Path) -> None:
    spec = SyntheticSpec("rs", "rolling_shutter", 320, 180, 16, None, seed=6)
    res = evaluate_clip(
        open_source(spec, None), {}, RunOptions(methods=METHODS, workdir=tmp_path, progress=False)
    )
    ms = res["methods"]
    assert set(ms) == set(METHODS) and res["skipped"] == {}
    for name in METHODS:
        assert ms[name]["registration"]["source"] == "exact"
    # the gyro's short-term motion registers this clip better than the image alone
    gyro, image = ms["combi-per-gyro"]["registration"], ms["combi-per"]["registration"]
    assert gyro["mean_px"] < image["mean_px"]
    assert ms["gyro-slerp"]["engine_counters"]["coasting"] == 16  # registers nothing


def test_gyro_settings_are_skipped_without_an_imu(tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 25.0, (96, 64))
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 256, (80, 120, 3), dtype=np.uint8), (5, 5), 0)
    for i in range(6):
        writer.write(np.ascontiguousarray(base[i : i + 64, i : i + 96]))
    writer.release()
    res = evaluate_clip(
        video_source("real", path),
        {},
        RunOptions(methods=METHODS, workdir=tmp_path, progress=False),
    )
    assert set(res["methods"]) == {"combi-per", "raw"}
    assert set(res["skipped"]) == {"combi-per-gyro", "gyro-slerp"}
    assert all("needs an IMU" in why for why in res["skipped"].values())
