"""The OpenAPI contract, checked by schemathesis (its CLI, every check it has) against the
real demo process: no 5xx, every status documented, responses matching their schemas,
schema-valid requests accepted and schema-invalid ones refused, 405 with a true
``Allow``, auth declared and enforced. Bounded here (``EXAMPLES`` per operation, about
3300 cases in all phases); ``python -m bench.reliability_bench contract --examples N`` runs more."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.fixtures import ROOT, Proc, free_port, processes

pytestmark = pytest.mark.e2e

EXAMPLES = 12
SEED = 20261215


def schemathesis_command(url: str, api_key: str, examples: int, seed: int) -> list[str]:
    """The schemathesis run of the contract test and of the benchmark."""
    exe = shutil.which("schemathesis", path=str(Path(sys.executable).parent))
    assert exe is not None, "schemathesis is in the dev extra"
    return [
        exe, "run", f"{url}/openapi.json",
        "--checks", "all",
        "--max-examples", str(examples),
        "--seed", str(seed),
        "--header", f"X-API-Key: {api_key}",
        "--continue-on-failure",
        "--request-timeout", "10",
        # an MJPEG stream never ends; tests/api/test_frames_api.py covers it
        "--exclude-path-regex", r"stream\.mjpg$",
        "--no-color",
    ]  # fmt: skip


def start_demo(procs: list[Proc]) -> tuple[str, str]:
    """A small, slow demo on free ports; (API URL, its generated API key)."""
    port, zport = free_port(), free_port()
    demo = Proc(
        "demo",
        ["-m", "service.cli", "demo", f"--port={port}", f"--zenoh-port={zport}",
         "--width=320", "--height=180", "--fps=5", "--stats-every=3600"],
    )  # fmt: skip
    procs.append(demo)
    line = demo.wait_for("API key", timeout_s=60.0)
    demo.wait_for("Ctrl-C to stop", timeout_s=30.0)
    return f"http://127.0.0.1:{port}", line.split()[2]


def parse_summary(output: str) -> tuple[int, int]:
    """(generated, passed) from schemathesis's summary line."""
    m = re.search(r"(\d+) generated, (\d+) passed", output)
    if m is None:
        m2 = re.search(r"(\d+) generated", output)
        return (int(m2.group(1)) if m2 else 0), 0
    return int(m.group(1)), int(m.group(2))


def test_openapi_contract_holds() -> None:
    with processes() as procs:
        url, key = start_demo(procs)
        run = subprocess.run(
            schemathesis_command(url, key, EXAMPLES, SEED),
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=300,
        )
    output = run.stdout + run.stderr
    generated, passed = parse_summary(output)
    print(f"schemathesis: {generated} generated, {passed} passed")
    assert run.returncode == 0, output[-6000:]
    assert "No issues found" in output or only_unreachable_job_results(output), output[-3000:]
    assert generated >= 500 and passed == generated, output[-2000:]


# A job's result exists only once a real clip has been stabilized (minutes of work, and the
# demo has no recordings folder): schemathesis can only reach their 404, and says so.
# tests/api/test_jobs_api.py covers those routes on a done job.
UNREACHABLE = {"GET /jobs/{job_id}/result", "GET /jobs/{job_id}/result/{name}"}


def only_unreachable_job_results(output: str) -> bool:
    """True when schemathesis's only warning is missing test data for the job results."""
    m = re.search(r"WARNINGS =+\n(.*?)\n=+ SUMMARY", output, re.S)
    if m is None or "Missing test data" not in m.group(1):
        return False
    listed = set(re.findall(r"^\s+- ([A-Z]+ \S+)$", m.group(1), re.M))
    others = re.sub(r"Missing test data.*?💡[^\n]*", "", m.group(1), flags=re.S).strip()
    return listed <= UNREACHABLE and not others
