"""``stillpoint stabilize``: a real video file in, a stabilized video and a report out."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.cli import main
from service.quality import registration_error
from service.sim.synthetic import SceneConfig, SyntheticClip

W, H, N = 320, 180, 60


@pytest.fixture(scope="module")
def clip() -> SyntheticClip:
    return SyntheticClip(SceneConfig.windy(width=W, height=H, n_frames=N, seed=4, n_cars=10))


@pytest.fixture(scope="module")
def video(clip: SyntheticClip, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("offline") / "in.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 25.0, (W, H))
    assert writer.isOpened()
    for i in range(N):
        writer.write(clip.frame(i))
    writer.release()
    return path


def read_all(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    return frames


def test_csv_report_and_video(clip: SyntheticClip, video: Path, tmp_path: Path) -> None:
    out, report = tmp_path / "out.avi", tmp_path / "report.csv"
    rc = main(["stabilize", str(video), str(out), "--report", str(report), "--no-progress"])
    assert rc == 0
    frames = read_all(out)
    assert len(frames) == N and frames[0].shape == (H, W, 3)
    with report.open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == N
    assert {"lock", "reg_inliers", "h00", "c3y", "total_ms", "fd", "mpvd"} <= set(rows[0])
    assert all(r["lock"] in ("locked", "coasting", "lost") for r in rows)
    warps = [np.array([float(r[f"h{i}{j}"]) for i in range(3) for j in range(3)]) for r in rows]
    truths = [clip.homography(i) for i in range(N)]
    # MJPG re-encoding adds blocky noise on top of the sensor noise: 3x the 0.1 px
    # tolerance of the lossless tests, at half the resolution.
    err = registration_error([w.reshape(3, 3) for w in warps], truths, (W, H), 25.0)
    assert err.mean_px <= 0.3, err


def test_json_report_with_fgr(video: Path, tmp_path: Path) -> None:
    out, report = tmp_path / "out.mp4", tmp_path / "report.json"
    args = ["stabilize", str(video), str(out), "--report", str(report), "--no-progress"]
    rc = main([*args, "--fgr", "--method", "reglpos-per", "--border", "keep", "--max-frames", "30"])
    assert rc == 0
    doc = json.loads(report.read_text())
    assert doc["method"] == "reglpos-per" and doc["config"]["border"] == "keep"
    assert doc["frames_processed"] == 30 and len(doc["frames"]) == 30
    assert doc["counters"]["frames"] == 30
    assert doc["frames"][0]["mpvd"] is None  # undefined on the first frame
    assert 0.0 <= doc["means"]["fgr"] <= 1.0 and doc["means"]["fd"] >= 0.0
    assert len(read_all(out)) == 30


def test_bad_arguments(video: Path, tmp_path: Path) -> None:
    assert main(["stabilize", str(tmp_path / "missing.mp4"), str(tmp_path / "o.mp4")]) == 2
    rc = main(["stabilize", str(video), str(tmp_path / "o.mp4"), "--report", "r.txt"])
    assert rc == 2
    bad_cfg = tmp_path / "cfg.json"
    bad_cfg.write_text(json.dumps({"tracker": {"proc_width": 5}}))
    assert main(["stabilize", str(video), str(tmp_path / "o.mp4"), "--config", str(bad_cfg)]) == 2


def test_console_script_process(video: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.avi"
    proc = subprocess.run(
        [sys.executable, "-m", "service.cli", "stabilize", str(video), str(out), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert f"{N} frames" in proc.stderr
    assert len(read_all(out)) == N


def test_emd_method_with_completion_writes_h264_and_a_report(
    video: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, rep = tmp_path / "emd.mp4", tmp_path / "emd.json"
    argv = ["stabilize", str(video), str(out), "--method", "emd", "--complete"]
    code = main([*argv, "--report", str(rep), "--max-frames", "40", "--no-progress"])
    assert code == 0, capsys.readouterr().err
    assert "emd with completion" in capsys.readouterr().err
    frames = read_all(out)
    assert len(frames) == 40 and frames[0].shape == (H, W, 3)
    cap = cv2.VideoCapture(str(out))
    fourcc = int(cap.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little").decode()
    cap.release()
    assert fourcc in ("avc1", "h264")  # browser-playable H.264
    doc = json.loads(rep.read_text())
    assert doc["method"] == "emd" and doc["complete"] is True and doc["frames_processed"] == 40
    assert doc["cpu_s_per_frame"] > 0 and 0 < doc["measures"]["liu_cropping"] <= 1.2
    row = doc["frames"][5]
    assert {"missing", "filled", "extrapolated", "h00", "c0x", "inliers"} <= set(row)
    # the lost border is filled: no pure-black border pixels left in the output
    black = [float(np.mean(~f[:2].any(axis=2))) for f in frames]
    assert max(black) < 0.05


def test_emd_method_refuses_an_unreadable_input(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"not a video")
    assert main(["stabilize", str(bad), str(tmp_path / "o.mp4"), "--method", "emd"]) == 2
