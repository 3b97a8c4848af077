"""The evaluation's outputs: ``results.json`` (every number) and ``report.md`` (tables).

The report's sections: the run, the methods, the two targets, then per clip a ground-truth
registration table (synthetic clips) and an image-based table, and the ECC validation.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

TARGET_REG_RATIO = 0.2  # CombiPer mean error <= 1/5 of the best peer's
TARGET_SPEED_RATIO = 4.0  # Stillpoint fps >= 4x vid.stab two-pass on the same 1080p clip
MAIN = "combi-per"


def _f(x: Any, nd: int = 2) -> str:
    if x is None:
        return "–"
    try:
        v = float(x)
    except (TypeError, ValueError):
        return str(x)
    if math.isnan(v):
        return "–"
    return f"{v:.{nd}f}"


def _num(x: Any) -> float:
    return math.nan if x is None else float(x)


def registration_targets(clips: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per synthetic clip: CombiPer's mean error against the best peer's."""
    rows = []
    for c in clips:
        ms = c["methods"]
        if not c["clip"]["ground_truth"] or MAIN not in ms:
            continue
        peers = {
            m: r["registration"]["mean_px"]
            for m, r in ms.items()
            if r.get("kind") == "peer" and "registration" in r
        }
        main = ms[MAIN].get("registration", {}).get("mean_px", math.nan)
        if not peers:
            rows.append({"clip": c["clip"]["name"], "combi_per": main, "best_peer": None})
            continue
        best = min(peers, key=lambda k: peers[k])
        ratio = main / peers[best] if peers[best] > 0 else math.inf
        # like for like: CombiPer measured by the same ECC estimator as the peers
        main_ecc = _num(ms[MAIN].get("registration_ecc", {}).get("mean_px"))
        ratio_ecc = main_ecc / peers[best] if peers[best] > 0 else math.inf
        rows.append(
            {
                "clip": c["clip"]["name"],
                "combi_per": main,
                "combi_per_ecc": main_ecc,
                "best_peer": best,
                "best_peer_mean": peers[best],
                "ratio": ratio,
                "ratio_ecc": ratio_ecc,
                "met": bool(ratio <= TARGET_REG_RATIO),
                "met_ecc": bool(ratio_ecc <= TARGET_REG_RATIO),
            }
        )
    return rows


def throughput_targets(clips: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per 1080p clip: Stillpoint settings' fps against vid.stab two-pass, same run."""
    rows = []
    for c in clips:
        ms = c["methods"]
        if c["clip"]["height"] < 1080 or "vidstab" not in ms:
            continue
        vs = ms["vidstab"]
        vs_fps = _num(vs.get("throughput_fps"))
        vs_filter = _num(vs.get("filter_throughput_fps"))
        vs_cpu = _num(vs.get("filter_cpu_fps"))
        if not math.isfinite(vs_cpu):
            vs_cpu = _num(vs.get("cpu_fps"))
        for m, r in ms.items():
            if r.get("kind") != "stillpoint":
                continue
            fps = _num(r.get("throughput_fps"))
            filt = fps / vs_filter if math.isfinite(vs_filter) else math.nan
            ratio_cpu = _num(r.get("cpu_fps")) / vs_cpu
            rows.append(
                {
                    "clip": c["clip"]["name"],
                    "method": m,
                    "fps": fps,
                    "vidstab_fps": vs_fps,
                    "vidstab_filter_fps": vs_filter,
                    "ratio": fps / vs_fps,
                    "ratio_filter_only": filt,
                    "judged_on": "CPU time, filter only",
                    "cpu_fps": _num(r.get("cpu_fps")),
                    "vidstab_cpu_fps": vs_cpu,
                    "ratio_cpu": ratio_cpu,
                    "met": bool(ratio_cpu >= TARGET_SPEED_RATIO),
                }
            )
    return rows


def write_json(path: Path, payload: dict[str, Any]) -> None:
    def clean(o: Any) -> Any:
        if isinstance(o, float) and not math.isfinite(o):
            return None
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items()}
        if isinstance(o, list | tuple):
            return [clean(v) for v in o]
        return o

    path.write_text(json.dumps(clean(payload), indent=1))


def render_markdown(payload: dict[str, Any], plots: list[str]) -> str:
    """The Markdown report of a finished run."""
    run, clips = payload["run"], payload["clips"]
    out: list[str] = ["# Stillpoint evaluation", ""]
    out.append(
        f"Mode **{run['mode']}**, {run['started']} UTC, {run['seconds']:.0f} s wall clock on "
        f"{run['cpus']} CPU(s). Tools: {', '.join(f'{k} {v}' for k, v in run['versions'].items())}."
    )
    out.append(
        "Synthetic clips are the simulator's (service.sim) over real orthophotos (exact ground "
        "truth); real clips have no ground truth (image-based measures only). Definitions: "
        "`service/evaluation/METRICS.md`. Throughputs are from this run on a shared machine."
    )
    out += [
        "",
        "## Methods",
        "",
        "| method | kind | what | look-ahead (frames) |",
        "|---|---|---|---|",
    ]
    seen: dict[str, dict[str, Any]] = {}
    for c in clips:
        for m, r in c["methods"].items():
            seen.setdefault(m, {**r, "_n": c["clip"]["frames"]})
    for m, r in seen.items():
        la = r.get("lookahead_frames", 0)
        la_s = "whole clip" if r.get("two_pass") else str(la)
        out.append(f"| {m} | {r['kind']} | {r['description']} | {la_s} |")
    skipped = {m: why for c in clips for m, why in c["skipped"].items()}
    for m, why in skipped.items():
        out.append(f"| {m} | skipped | {why} | – |")

    out += ["", "## Targets", ""]
    reg = payload["targets"]["registration"]
    out += [
        "CombiPer's mean registration error <= 1/5 of the best peer's, on every synthetic clip. "
        "Peers are measured by the ECC estimator; CombiPer exactly and, like for like, by the "
        "same ECC estimator (its floor is in the ECC validation table below):",
        "",
        "| clip | CombiPer exact (px) | CombiPer ECC (px) | best peer | its mean, ECC (px) "
        "| ratio exact | ratio ECC | met (exact / ECC) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for t in reg:
        if t.get("best_peer") is None:
            met = "–"
        else:
            met = " / ".join("yes" if t[k] else "**no**" for k in ("met", "met_ecc"))
        out.append(
            f"| {t['clip']} | {_f(t['combi_per'], 3)} | {_f(t.get('combi_per_ecc'), 3)} | "
            f"{t.get('best_peer') or 'none ran'} | {_f(t.get('best_peer_mean'), 3)} | "
            f"{_f(t.get('ratio'), 3)} | {_f(t.get('ratio_ecc'), 3)} | {met} |"
        )
    thr = payload["targets"]["throughput"]
    out += [
        "",
        "Stillpoint's throughput >= 4x vid.stab two-pass on the same 1080p clip. Stillpoint: "
        "`process()` with rendering, frames in memory. vid.stab: both FFmpeg passes end to "
        "end, and filter only (minus the decode/encode time of identical FFmpeg calls without "
        "the filter). Judged on the CPU-time ratio, filter only (frames per CPU-second, all "
        "threads, vid.stab's decode/encode CPU removed): it is robust to a busy machine, where "
        "wall-clock slices of different methods run under different loads, and to the codec. "
        "Wall-clock ratios are listed too; re-measure them on a quiet machine:",
        "",
        "| clip | method | fps | vid.stab fps end to end / filter only | ratio end to end "
        "| ratio filter only | ratio CPU time | met (judged on) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for t in thr:
        met = "yes" if t["met"] else "**no**"
        out.append(
            f"| {t['clip']} | {t['method']} | {_f(t['fps'], 1)} | {_f(t['vidstab_fps'], 1)} / "
            f"{_f(t['vidstab_filter_fps'], 1)} | {_f(t['ratio'], 1)} | "
            f"{_f(t['ratio_filter_only'], 1)} | {_f(t['ratio_cpu'], 1)} | "
            f"{met} ({t['judged_on']}) |"
        )
    if not thr:
        out.append("| (no 1080p clip with vid.stab in this run) |||||||| ")

    for c in clips:
        out += _clip_section(c)
    out += _ecc_section(clips)
    if plots:
        out += ["", "## Plots", ""]
        out += [f"![{p}]({p})" for p in plots]
    return "\n".join(out) + "\n"


def _clip_section(c: dict[str, Any]) -> list[str]:
    meta = c["clip"]
    out = [
        "",
        f"## {meta['name']} ({meta['kind']}, {meta['width']}x{meta['height']}, "
        f"{meta['frames']} frames at {_f(meta['fps'], 1)} fps)",
    ]
    ms = c["methods"]
    if meta["ground_truth"]:
        out += [
            "",
            "Registration error against ground truth (px, full resolution). Source `exact`: "
            "applied warps known; `ecc`: residual estimated from the output images "
            f"(every {meta.get('ecc_stride')} frames).",
            "",
            "| method | source | mean | p95 | max | drift (px/min) | jitter RMS | "
            "ECC low-corr. frames |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for m, r in ms.items():
            g = r.get("registration")
            if not g:
                continue
            low = r.get("registration_ecc", {}).get("ecc_low_correlation_frames", "–")
            out.append(
                f"| {m} | {g['source']} | {_f(g['mean_px'], 3)} | {_f(g['p95_px'], 3)} | "
                f"{_f(g['max_px'], 3)} | {_f(g['drift_px_per_min'], 3)} | "
                f"{_f(g['jitter_rms_px'], 3)} | {low} |"
            )
    out += [
        "",
        "| method | fd (px) | mpvd | fgr (%) | ITF (dB) | stability (trans / rot) | cropping "
        "| distortion | valid area | Cropping Rate | Stability Rate | fps | fps per CPU-s "
        "| look-ahead |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m, r in ms.items():
        fps = r.get("throughput_fps")
        if r.get("filter_throughput_fps") is not None:
            fps_s = f"{_f(fps, 1)} ({_f(r['filter_throughput_fps'], 1)} filter)"
        else:
            fps_s = _f(fps, 1)
        la = "clip" if r.get("two_pass") else str(r.get("lookahead_frames", 0))
        out.append(
            f"| {m} | {_f(r['fd'])} | {_f(r['mpvd'])} | {_f(100 * (r['fgr'] or math.nan))} | "
            f"{_f(r['itf_db'], 1)} | {_f(r['stability'])} ({_f(r['stability_translation'])} / "
            f"{_f(r['stability_rotation'])}) | {_f(r['cropping_ratio'], 3)} | "
            f"{_f(r['distortion'], 3)} | {_f(r['valid_area'], 3)} | "
            f"{_f(r.get('cropping_rate'), 3)} | {_f(r.get('stability_rate'), 3)} | {fps_s} | "
            f"{_f(r.get('cpu_fps'), 1)} | {la} |"
        )
        if r.get("short_output"):
            out.append(f"| ↳ {m} wrote {r['short_output']} | |||||||||")
    for m, why in c["skipped"].items():
        out.append(f"| {m}: skipped ({why}) | |||||||||")
    return out


def _ecc_section(clips: list[dict[str, Any]]) -> list[str]:
    out = [
        "",
        "## ECC residual estimator against known warps",
        "",
        "The image-based residual (used for the peers) run on the outputs of the methods whose "
        "warps are known; distance between estimated and true residual (mean grid distance, px):",
        "",
        "| clip | method | mean | p95 | max | frames | error mean exact vs ECC |",
        "|---|---|---|---|---|---|---|",
    ]
    pooled: list[float] = []
    for c in clips:
        for m, r in c["methods"].items():
            d = r.get("ecc_disagreement")
            if not d:
                continue
            pooled += [float(v) for v in r.get("series", {}).get("ecc_disagreement_px", [])]
            ex = r.get("registration", {}).get("mean_px")
            ec = r.get("registration_ecc", {}).get("mean_px")
            out.append(
                f"| {c['clip']['name']} | {m} | {_f(d['mean_px'], 3)} | {_f(d['p95_px'], 3)} | "
                f"{_f(d['max_px'], 3)} | {d['n']} | {_f(ex, 3)} vs {_f(ec, 3)} |"
            )
    if pooled:
        p = np.asarray(pooled)
        out.append(
            f"| **all** | pooled | {_f(p.mean(), 3)} | {_f(np.percentile(p, 95), 3)} | "
            f"{_f(p.max(), 3)} | {p.size} | |"
        )
    return out
