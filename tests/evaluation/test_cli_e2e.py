"""``stillpoint evaluate --quick`` end to end on a tiny clip, with real peers."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from service.cli import main

pytestmark = [pytest.mark.e2e, pytest.mark.media]


def test_quick_mode_tiny_clip_with_peers(tmp_path: Path, shared_dir: Path) -> None:
    if shutil.which("ffmpeg") is None:
        pytest.skip("ffmpeg not installed (the CI installs it)")
    out = tmp_path / "eval"
    argv = ["evaluate", "--quick", "--clips", "syn-windy", "--max-frames", "30"]
    argv += ["--methods", "combi-per,stabkal-per,emd-complete,raw,deshake,vidstab"]
    argv += ["--out", str(out)]
    argv += ["--shared", str(shared_dir), "--no-progress", "--workdir", str(tmp_path / "w")]
    assert main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    (c,) = res["clips"]
    assert c["clip"]["frames"] == 30
    ms = c["methods"]
    assert set(ms) == {"combi-per", "stabkal-per", "emd-complete", "raw", "deshake", "vidstab"}
    assert ms["combi-per"]["registration"]["source"] == "exact"
    assert ms["deshake"]["registration"]["source"] == "ecc"
    # a registration mode stays registered; the raw input of the windy profile does not
    assert ms["combi-per"]["registration"]["mean_px"] < 0.5 * ms["raw"]["registration"]["mean_px"]
    assert ms["combi-per"]["ecc_disagreement"]["mean_px"] < 0.5
    assert ms["vidstab"]["lookahead_frames"] == 30 and ms["deshake"]["lookahead_frames"] == 0
    assert ms["combi-per"]["throughput_fps"] > 0 and ms["vidstab"]["throughput_fps"] > 0
    # the offline stabilizer sees the whole clip; the paper's measures beside Liu's
    emd = ms["emd-complete"]
    assert emd["kind"] == "offline" and emd["lookahead_frames"] == 30 and emd["two_pass"]
    assert emd["throughput_fps"] > 0 and emd["valid_area"] > 0.99  # completed borders
    for r in ms.values():
        assert 0.0 < r["cropping_rate"] <= 1.0 and 0.0 < r["stability_rate"] <= 1.0
    md = (out / "report.md").read_text()
    assert "## Targets" in md and "## syn-windy" in md and "Stability Rate" in md
    assert (out / "plots" / "syn-windy_registration.png").stat().st_size > 1000
    assert (out / "plots" / "bars_fd.png").exists()
    assert not list((tmp_path / "w").glob("*.mkv"))  # intermediate videos cleaned up


def test_missing_ffmpeg_skips_peers_cleanly(
    tmp_path: Path, shared_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("PATH", "/nonexistent")
    out = tmp_path / "eval"
    argv = ["evaluate", "--quick", "--clips", "real-mav-euroc", "--max-frames", "15"]
    argv += ["--methods", "combi-per,raw,deshake,vidstab-tripod", "--out", str(out)]
    argv += ["--shared", str(shared_dir), "--no-progress"]
    assert main(argv) == 0
    c = json.loads((out / "results.json").read_text())["clips"][0]
    assert set(c["methods"]) == {"combi-per", "raw"}
    assert "ffmpeg not found" in c["skipped"]["deshake"]
    assert "skipped" in (out / "report.md").read_text()


def test_bad_arguments_are_reported(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", "--quick", "--methods", "combi-per,nonsense"]) == 2
    assert "unknown method" in capsys.readouterr().err


def test_an_evaluation_of_no_readable_clip_fails(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A shared folder without the materials (another folder given by mistake): no clip
    opens (the synthetic ones render over the orthophotos), an error naming where they
    were looked for, not an empty report."""
    (tmp_path / "other").mkdir()
    argv = ["evaluate", "--quick", "--methods", "raw", "--max-frames", "5", "--no-progress"]
    argv += ["--shared", str(tmp_path / "other"), "--out", str(tmp_path / "eval")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "none of the 8 clip(s) could be read" in err and str(tmp_path / "other") in err
    assert not (tmp_path / "eval" / "report.md").exists()
    missing = json.loads((tmp_path / "eval" / "results.json").read_text())["missing_clips"]
    assert len(missing) == 8
