"""``stillpoint serve`` as a process: refuses bad settings with a clear message (exit 2),
reports an unusable port (exit 1), and stops cleanly on SIGTERM (exit 0)."""

from __future__ import annotations

import signal
import socket
from pathlib import Path

import pytest

from clients.sdk import StillpointClient
from service.feeds.models import FeedSpec
from tests.fixtures import Proc, free_port, processes

pytestmark = pytest.mark.e2e

KEY = "serve-test-key-0123456789"


def _env(tmp_path: Path, **extra: str) -> dict[str, str]:
    env = {
        "STILLPOINT_API_KEY": KEY,
        "STILLPOINT_API_PORT": str(free_port()),
        "STILLPOINT_ZENOH_LISTEN": f"tcp/127.0.0.1:{free_port()}",
        "STILLPOINT_STATE_FILE": str(tmp_path / "state.json"),
    }
    env.update(extra)
    return env


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ({"STILLPOINT_API_KEY": ""}, "STILLPOINT_API_KEY is required"),
        ({"STILLPOINT_API_KEY": "changeme"}, "STILLPOINT_API_KEY is too weak"),
        ({"STILLPOINT_API_PORT": "70000"}, "STILLPOINT_API_PORT"),
        ({"STILLPOINT_ZENOH_MODE": "satellite"}, "STILLPOINT_ZENOH_MODE"),
    ],
)
def test_invalid_settings_exit_2(tmp_path: Path, override: dict[str, str], needle: str) -> None:
    with processes() as procs:
        proc = Proc("serve", ["-m", "service.cli", "serve"], _env(tmp_path, **override))
        procs.append(proc)
        assert proc.wait(60.0) == 2, proc.output
        assert "invalid settings" in proc.output and needle in proc.output
        assert "Traceback" not in proc.output


def test_api_port_in_use_exits_1(tmp_path: Path) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy, processes() as procs:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = str(busy.getsockname()[1])
        proc = Proc(
            "serve", ["-m", "service.cli", "serve"], _env(tmp_path, STILLPOINT_API_PORT=port)
        )
        procs.append(proc)
        assert proc.wait(60.0) == 1, proc.output
        assert "could not start" in proc.output


def test_feeds_persist_across_a_sigterm_restart(tmp_path: Path) -> None:
    env = _env(tmp_path)
    url = f"http://127.0.0.1:{env['STILLPOINT_API_PORT']}"
    with processes() as procs:
        first = Proc("serve", ["-m", "service.cli", "serve"], env)
        procs.append(first)
        with StillpointClient(url, KEY) as api:
            api.wait_healthy(timeout_s=60.0)
            api.create_feed(FeedSpec.model_validate({"id": "kept", "engine": {"method": "raw"}}))
        first.signal(signal.SIGTERM)
        assert first.wait(30.0) == 0, first.output
        assert "stillpoint stopped" in first.output
        second = Proc("serve2", ["-m", "service.cli", "serve"], env)
        procs.append(second)
        with StillpointClient(url, KEY) as api:
            api.wait_healthy(timeout_s=60.0)
            assert api.get_feed("kept").engine.method.value == "raw"
        second.signal(signal.SIGINT)
        assert second.wait(30.0) == 0, second.output


@pytest.mark.parametrize(
    ("command", "sig", "stopped"),
    [
        ("serve", signal.SIGTERM, "stillpoint stopped"),
        ("serve", signal.SIGINT, "stillpoint stopped"),
        ("worker", signal.SIGINT, "stillpoint worker: stopped while waiting for zenoh"),
        ("worker", signal.SIGTERM, "stillpoint worker: stopped while waiting for zenoh"),
    ],
)
def test_a_stop_signal_ends_the_wait_for_the_router(
    tmp_path: Path, command: str, sig: signal.Signals, stopped: str
) -> None:
    """Compose's processes retry their router for ever (connect timeout -1). zenoh waits
    in native code, where Python runs no signal handler: serve ignored SIGTERM and Ctrl-C
    there, a worker Ctrl-C. Both must stop at once (exit 0), whatever they wait for."""
    env = _env(
        tmp_path,
        STILLPOINT_ZENOH_MODE="client",
        STILLPOINT_ZENOH_LISTEN="",
        STILLPOINT_ZENOH_CONNECT=f"tcp/127.0.0.1:{free_port()}",  # nothing listens there
        STILLPOINT_ZENOH_CONNECT_TIMEOUT_MS="-1",
        STILLPOINT_WORKERS="0",
    )
    with processes() as procs:
        proc = Proc(command, ["-m", "service.cli", command], env)
        procs.append(proc)
        proc.wait_for("zenoh session not open after", timeout_s=60.0)
        proc.signal(sig)
        assert proc.wait(10.0) == 0, proc.output
        assert stopped in proc.output
        assert "Traceback" not in proc.output
