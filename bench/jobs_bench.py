"""Live-feed latency with a batch job running and without: ``python -m bench.jobs_bench``.

For each job isolation (``process``: a child whose threads all run at nice 19 and
``SCHED_IDLE``, one OpenCV thread, the default; ``thread``: a worker thread of the service
at the same priority), a real ``stillpoint serve`` runs one live feed (combi-per) fed by
``clients.publisher`` (synthetic 1280x720 clip at 25 frames/s over zenoh on loopback).
After a warm-up, ``--rounds`` pairs of phases of ``--phase`` seconds alternate (the load of
a shared machine drifts; alternating puts both conditions under the same drift):

- no job;
- a job running: the real cockatoo clip (1280x720, 279 frames) with completion, on the
  recordings folder ``../shared/media`` (read only), submitted at the start of the phase
  (measured once it has started) and cancelled at its end.

Per phase, from the feed's per-frame history (``GET /feeds/cam1/history``): frames
processed per second, the added latency (receive -> publish inside the service) p50 / p99
and the frames dropped (latest-frame-wins), plus the job's own progress in frames/s.
Numbers are printed; nothing is asserted. The machine is shared: compare phases within a
run.
"""

from __future__ import annotations

import argparse
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from service.media.shared import find_shared_dir

CLIP = "handheld_closeup_cockatoo_1280x720.mp4"
FEED = "cam1"


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(pred: Any, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            if pred():
                return True
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    return False


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


def _phase(c: httpx.Client, seconds: float, job: str | None) -> dict[str, float]:
    t0 = time.time()
    d0 = c.get(f"/feeds/{FEED}/stats").json()["frames_dropped"]
    p0 = c.get(f"/jobs/{job}").json() if job else None
    time.sleep(seconds)
    hist = c.get(f"/feeds/{FEED}/history", params={"since": t0}).json()
    d1 = c.get(f"/feeds/{FEED}/stats").json()["frames_dropped"]
    lat = np.asarray(hist["columns"]["latency_ms"], dtype=np.float64)
    out = {
        "fps": len(lat) / seconds,
        "p50": float(np.percentile(lat, 50)) if lat.size else float("nan"),
        "p99": float(np.percentile(lat, 99)) if lat.size else float("nan"),
        "dropped": float(d1 - d0),
        "job_fps": float("nan"),
    }
    if job and p0 is not None:
        p1 = c.get(f"/jobs/{job}").json()
        frames = 279 * 2  # two passes; progress is 0.45 per pass + 0.05 plan
        out["job_fps"] = (p1["progress"] - p0["progress"]) / 0.95 * frames / seconds
    return out


def run_isolation(
    isolation: str, media: Path, phase: float, warmup: float, rounds: int
) -> list[dict[str, Any]]:
    tmp = Path(tempfile.mkdtemp(prefix="jobs-bench-"))
    key = secrets.token_urlsafe(24)
    api, zport = _free_port(), _free_port()
    env = {
        **os.environ,
        "STILLPOINT_API_KEY": key,
        "STILLPOINT_ZENOH_MULTICAST_SCOUTING": "false",
        "STILLPOINT_LOG_LEVEL": "WARNING",
        "STILLPOINT_RECORDINGS_DIR": str(media),
        "STILLPOINT_RESULTS_DIR": str(tmp / "results"),
        "STILLPOINT_JOBS_ISOLATION": isolation,
    }
    exe = Path(sys.executable).with_name("stillpoint")
    serve = subprocess.Popen(
        [str(exe), "serve", "--host=127.0.0.1", f"--port={api}",
         f"--listen=tcp/127.0.0.1:{zport}", f"--state-file={tmp / 'state.json'}"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp,
    )  # fmt: skip
    pub: subprocess.Popen[bytes] | None = None
    url = f"http://127.0.0.1:{api}"
    rows: list[dict[str, Any]] = []
    try:
        with httpx.Client(base_url=url, headers={"X-API-Key": key}, timeout=10.0) as c:
            if not _wait(lambda: c.get("/health").status_code == 200, 60):
                raise RuntimeError("stillpoint serve did not start")
            c.post("/feeds", json={"id": FEED, "engine": {"method": "combi-per"}})
            pub = subprocess.Popen(
                [sys.executable, "-m", "clients.publisher", "synthetic:calm",
                 f"--key=stillpoint/{FEED}/raw", "--fps=25", "--loop", "--size=1280x720",
                 "--clip-frames=300", f"--connect=tcp/127.0.0.1:{zport}"],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            )  # fmt: skip
            _wait(lambda: c.get(f"/feeds/{FEED}/stats").json()["frames_processed"] > 50, 90)
            time.sleep(warmup)
            for _ in range(rounds):
                rows.append({"phase": "no job", **_phase(c, phase, None)})
                r = c.post("/jobs", json={"input": CLIP, "options": {"complete": True}})
                job = r.json()["id"]
                _wait(lambda j=job: c.get(f"/jobs/{j}").json()["progress"] > 0.005, 120)
                rows.append({"phase": "job running", **_phase(c, phase, job)})
                c.delete(f"/jobs/{job}")
                _wait(lambda j=job: c.get(f"/jobs/{j}").json()["state"] != "running", 60)
                time.sleep(1.0)
    finally:
        if pub is not None:
            _stop(pub)
        _stop(serve)
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--phase", type=float, default=20.0, help="seconds per phase")
    p.add_argument("--warmup", type=float, default=10.0, help="seconds before the first phase")
    p.add_argument("--rounds", type=int, default=3, help="pairs of phases")
    p.add_argument("--isolation", nargs="*", default=["process", "thread"])
    a = p.parse_args(argv)
    shared = find_shared_dir()
    if shared is None or not (shared / "media" / CLIP).is_file():
        print(f"../shared/media/{CLIP} not found", file=sys.stderr)
        return 2
    print("# live feed (1280x720 @ 25 fps, combi-per) with and without a batch job")
    print(f"load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs\n")
    print("| isolation | phase | feed fps | latency p50 ms | p99 ms | dropped | job frames/s |")
    print("|---|---|---|---|---|---|---|")
    summary: list[str] = []
    for iso in a.isolation:
        rows = run_isolation(iso, shared / "media", a.phase, a.warmup, a.rounds)
        for r in rows:
            print(
                f"| {iso} | {r['phase']} | {r['fps']:.1f} | {r['p50']:.1f} | {r['p99']:.1f} | "
                f"{r['dropped']:.0f} | {r['job_fps']:.1f} |",
                flush=True,
            )
        for phase in ("no job", "job running"):
            sel = [r for r in rows if r["phase"] == phase]
            med = {k: float(np.median([r[k] for r in sel])) for k in ("fps", "p50", "p99")}
            summary.append(
                f"| {iso} | {phase} (median of {len(sel)}) | {med['fps']:.1f} | "
                f"{med['p50']:.1f} | {med['p99']:.1f} | | |"
            )
    print("\n| isolation | phases | feed fps | latency p50 ms | p99 ms | | |")
    print("|---|---|---|---|---|---|---|")
    print("\n".join(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
