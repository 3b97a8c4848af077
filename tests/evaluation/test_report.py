"""Target bookkeeping and report rendering on constructed results."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from service.evaluation.report import (
    registration_targets,
    render_markdown,
    throughput_targets,
    write_json,
)


def method(kind: str, reg: float | None = None, fps: float = math.nan, **kw: Any) -> dict[str, Any]:
    r: dict[str, Any] = {
        "kind": kind,
        "description": kind,
        "lookahead_frames": 0,
        "fd": 1.0,
        "mpvd": 2.0,
        "fgr": 0.01,
        "itf_db": 30.0,
        "stability": 0.5,
        "stability_translation": 0.5,
        "stability_rotation": 0.6,
        "cropping_ratio": 1.0,
        "distortion": 1.0,
        "valid_area": 0.99,
        "throughput_fps": fps,
        **kw,
    }
    if reg is not None:
        src = "exact" if kind != "peer" else "ecc"
        r["registration"] = {
            "source": src,
            "mean_px": reg,
            "p95_px": reg,
            "max_px": reg,
            "drift_px_per_min": 0.0,
            "jitter_rms_px": 0.0,
            "n": 10,
        }
    return r


def clip(name: str, height: int, methods: dict[str, Any], gt: bool = True) -> dict[str, Any]:
    meta = {"name": name, "kind": "synthetic", "width": 1920, "height": height, "fps": 25.0}
    meta |= {"frames": 10, "ground_truth": gt, "ecc_stride": 2}
    return {"clip": meta, "methods": methods, "skipped": {"pyvidstab": "not installed"}}


def test_registration_target_uses_the_best_peer() -> None:
    c = clip(
        "a",
        360,
        {
            "combi-per": method("stillpoint", 0.1),
            "vidstab": method("peer", 2.0),
            "vidstab-tripod": method("peer", 0.4),
        },
    )
    (row,) = registration_targets([c])
    assert row["best_peer"] == "vidstab-tripod"
    assert row["ratio"] == 0.25 and row["met"] is False


def test_throughput_target_on_1080p_only() -> None:
    fast = method("stillpoint", 0.1, fps=100.0, cpu_fps=90.0)
    vs = method("peer", 1.0, fps=30.0, filter_throughput_fps=20.0, two_pass=True)
    vs |= {"cpu_fps": 10.0, "filter_cpu_fps": 20.0}
    rows = throughput_targets([clip("hd", 1080, {"combi-per": fast, "vidstab": vs})])
    assert len(rows) == 1 and rows[0]["ratio_filter_only"] == 5.0
    assert rows[0]["ratio_cpu"] == 4.5 and rows[0]["met"]
    assert rows[0]["judged_on"] == "CPU time, filter only"
    assert throughput_targets([clip("sd", 360, {"combi-per": fast, "vidstab": vs})]) == []


def test_markdown_and_json(tmp_path: Path) -> None:
    c = clip("a", 1080, {"combi-per": method("stillpoint", 0.1, fps=90.0)})
    payload: dict[str, Any] = {
        "run": {"mode": "quick", "started": "now", "seconds": 1.0, "cpus": 2, "versions": {}},
        "clips": [c],
        "targets": {"registration": registration_targets([c]), "throughput": []},
    }
    md = render_markdown(payload, ["plots/x.png"])
    assert "## Targets" in md and "| combi-per | exact | 0.100 |" in md
    assert "pyvidstab | skipped | not installed" in md
    payload["clips"][0]["methods"]["combi-per"]["fd"] = math.nan
    write_json(tmp_path / "r.json", payload)
    back = json.loads((tmp_path / "r.json").read_text())
    assert back["clips"][0]["methods"]["combi-per"]["fd"] is None  # NaN -> null, valid JSON
