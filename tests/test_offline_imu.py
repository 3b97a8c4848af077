"""``stillpoint stabilize IN OUT --imu LOG``: the gyro settings on a recorded clip with its
IMU log (rolling-shutter simulator clip written to a file, the log as CSV)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.cli import main
from service.evaluation.stress import camera_config
from service.media.imu_log import ImuLogError, read_imu_log, read_timestamps
from service.sim.synthetic import SceneConfig, SyntheticClip

W, H, N = 320, 180, 30


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    clip = SyntheticClip(SceneConfig.rolling_shutter(width=W, height=H, n_frames=N, n_cars=6))
    root = tmp_path_factory.mktemp("imu")
    video = root / "in.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter.fourcc(*"MJPG"), 25.0, (W, H))
    for i in range(N):
        writer.write(clip.frame(i))
    writer.release()
    log = clip.imu()
    imu = root / "imu.csv"
    table = np.column_stack([log.t, log.gyro, log.accel])
    np.savetxt(imu, table, delimiter=",", header="t,gx,gy,gz,ax,ay,az")
    camera = root / "camera.json"
    camera.write_text(camera_config(clip.calibration, gyro=True).model_dump_json())
    return video, imu, camera


@pytest.mark.parametrize("method", ["combi-per-gyro", "gyro-ukf", "gyro-regression"])
def test_gyro_settings_offline(
    recording: tuple[Path, Path, Path], tmp_path: Path, method: str
) -> None:
    video, imu, camera = recording
    out, report = tmp_path / "out.avi", tmp_path / "report.json"
    args = ["stabilize", str(video), str(out), "--imu", str(imu), "--camera", str(camera)]
    args += ["--method", method, "--report", str(report), "--no-progress", "--no-metrics"]
    assert main(args) == 0
    cap = cv2.VideoCapture(str(out))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == N
    data = json.loads(report.read_text())
    rows = data["frames"]
    assert len(rows) == N
    assert data["counters"]["imu_frames"] == N
    assert data["calibration"]["updates"] >= 1  # calibrated alongside
    assert {"f_px", "delay_ms", "readout_ms", "sensor_ms"} <= set(rows[-1])
    if method.startswith("gyro-"):
        assert all(r["lock"] == "coasting" for r in rows)  # gyro-only: no registration
        assert max(abs(r["h02"]) for r in rows) > 0.0  # the crop moves the output


def test_gyro_setting_without_imu_fails_cleanly(
    recording: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    video, _, _ = recording
    rc = main(["stabilize", str(video), str(tmp_path / "o.avi"), "--method", "gyro-slerp"])
    assert rc == 2


def test_imu_log_parsing(tmp_path: Path) -> None:
    good = tmp_path / "ok.txt"
    good.write_text("# euroc-like\ntimestamp,wx,wy,wz\n1000000000 0.1 0.2 0.3\n2000000000 0 0 0\n")
    batch = read_imu_log(good, time_scale=1e-9)
    assert np.allclose(np.asarray(batch.t), [1.0, 2.0]) and batch.accel is None
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3 4\nx y z w\n")
    with pytest.raises(ImuLogError):
        read_imu_log(bad)
    binary = tmp_path / "clip.mp4"  # a video given as the log
    binary.write_bytes(b"\x00\x00\x00\x18ftypmp42\x98\xff" * 40)
    with pytest.raises(ImuLogError, match="not a text table"):
        read_imu_log(binary)
    with pytest.raises(ImuLogError, match="not a text table"):
        read_timestamps(binary)
