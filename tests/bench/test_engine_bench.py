"""Smoke test of the engine benchmark CLI on a tiny clip (numbers printed, none timed)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from tests.fixtures import ROOT as REPO


def _run_bench(tmp_path: Path, *extra: str) -> dict[str, Any]:
    out = tmp_path / "bench.json"
    cmd = [
        sys.executable,
        "-m",
        "bench.engine_bench",
        "--quick",
        "--frames",
        "40",
        "--width",
        "320",
        "--height",
        "180",
        "--settings",
        "raw,stabkal-per,combi-per",
        "--texture",
        "procedural",
        "--no-progress",
        "--json",
        str(out),
        *extra,
    ]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    assert "combi-per" in proc.stdout and "baseline" in proc.stdout
    data: dict[str, Any] = json.loads(out.read_text())
    return data


def test_bench_quick_synthetic(tmp_path: Path) -> None:
    data = _run_bench(tmp_path, "--real", "none", "--low-altitude-frames", "20")
    syn, low = data["sequences"]
    assert low["frames"] == 20 and low["size"] == [768, 432]
    assert all(m["registration"] is not None for m in low["methods"])
    assert syn["frames"] == 40 and syn["size"] == [320, 180]
    by_name = {m["method"]: m for m in syn["methods"]}
    assert set(by_name) == {"raw", "stabkal-per", "combi-per"}
    for m in by_name.values():
        assert m["frames"] == 40 and m["fps"] > 0
        assert all(math.isfinite(m[k]) for k in ("fd", "mpvd", "fgr"))
        assert m["registration"]["mean_px"] >= 0.0
    # the ideal registration setting must beat the untouched input on ground truth
    assert (
        by_name["combi-per"]["registration"]["mean_px"] < by_name["raw"]["registration"]["mean_px"]
    )
    assert syn["baseline_fps"] > 0
    # the look-away pass: the reference view, another scene (the engine stops locking:
    # nothing there is the reference), the reference view again
    away = data["look_away"]
    phases = {key.split(",")[0] for key in away["ms"]}
    assert phases == {"reference view", "elsewhere", "back"}, away["ms"].keys()
    assert not any(key == "elsewhere, locked" for key in away["ms"]), away["ms"].keys()
    assert sum(len(v) for key, v in away["ms"].items() if key.startswith("elsewhere")) == 30


@pytest.mark.media
def test_bench_quick_with_the_real_clip(tmp_path: Path, media_dir: Path) -> None:
    clip = media_dir / "topdown_parkinglot_intel_768x432.mp4"
    if not clip.is_file():
        pytest.skip(f"{clip} not found")
    data = _run_bench(
        tmp_path, "--real", str(clip), "--real-frames", "15", "--low-altitude-frames", "0"
    )
    syn, real = data["sequences"]
    assert syn["frames"] == 40
    assert real["frames"] == 15 and real["size"] == [768, 432]
    assert all(m["registration"] is None for m in real["methods"])
    assert all(math.isfinite(m["mpvd"]) for m in real["methods"])
