"""``stillpoint worker``'s zenoh defaults: a client of the local router unless told
otherwise. As a peer (the service's default mode) it listened on serve's port, so it did
not start beside ``stillpoint serve`` ("Address already in use"), and with a connect
endpoint and a listener of its own it saw no other worker (a router does not forward
between its peers) and ran every feed beside them."""

from __future__ import annotations

import argparse
import json
import signal
import socket
from pathlib import Path

import pytest

from service.cluster import keys
from service.cluster.worker import add_arguments, client_defaults
from service.runtime.serve import settings_from
from service.transport import DEFAULT_ENDPOINT, Transport, ZenohOptions
from service.transport.cluster import live_tokens
from service.transport.config import build_config
from tests.fixtures import Proc, free_port, processes, wait_until


def _settings(argv: list[str]) -> dict[str, object]:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(argv)
    settings = settings_from(args, api_host="127.0.0.1", dev_mode=True)
    extra = client_defaults(settings)
    if extra:
        settings = settings_from(args, api_host="127.0.0.1", dev_mode=True, **extra)
    options = settings.zenoh_options()
    return {"mode": options.mode, "connect": options.connect, "listen": options.listen}


@pytest.fixture(autouse=True)
def _no_zenoh_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("MODE", "CONNECT", "LISTEN", "CONFIG_FILE"):
        monkeypatch.delenv(f"STILLPOINT_ZENOH_{name}", raising=False)


def test_a_worker_told_nothing_is_a_client_of_the_local_router() -> None:
    assert _settings([]) == {"mode": "client", "connect": (DEFAULT_ENDPOINT,), "listen": ()}


def test_a_worker_told_where_connects_there_as_a_client() -> None:
    got = _settings(["--connect", "tcp/r1:7447", "--connect", "tcp/r2:7447"])
    assert got == {"mode": "client", "connect": ("tcp/r1:7447", "tcp/r2:7447"), "listen": ()}


def test_a_worker_keeps_the_mode_it_is_told(monkeypatch: pytest.MonkeyPatch) -> None:
    got = _settings(["--zenoh-mode", "peer", "--listen", "tcp/127.0.0.1:0"])
    assert got == {"mode": "peer", "connect": (), "listen": ("tcp/127.0.0.1:0",)}
    monkeypatch.setenv("STILLPOINT_ZENOH_MODE", "router")
    assert _settings([])["mode"] == "router"


def test_a_zenoh_config_file_gives_the_endpoints(tmp_path: Path) -> None:
    """The mode is always the settings' (it overrides a config file's); the endpoints of
    a config file apply when no flag or variable gives any (none put over them)."""
    config = tmp_path / "zenoh.json5"
    config.write_text('{connect: {endpoints: ["tcp/r1:7447"]}}')
    assert _settings(["--zenoh-config", str(config)]) == {
        "mode": "client",
        "connect": (),
        "listen": (),
    }
    built = build_config(ZenohOptions(mode="client", config_file=config))
    assert json.loads(built.get_json("connect/endpoints")) == ["tcp/r1:7447"]


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


@pytest.mark.e2e
def test_a_worker_with_no_flags_joins_the_local_serve(tmp_path: Path) -> None:
    port = int(DEFAULT_ENDPOINT.rsplit(":", 1)[1])
    if not _port_free(port):
        pytest.skip(f"{DEFAULT_ENDPOINT} is in use (a running demo or service)")
    serve_env = {
        "STILLPOINT_API_KEY": "worker-test-key-0123456789",
        "STILLPOINT_API_PORT": str(free_port()),
        "STILLPOINT_STATE_FILE": str(tmp_path / "state.json"),
        "STILLPOINT_WORKERS": "1",
    }
    with processes() as procs:
        serve = Proc("serve", ["-m", "service.cli", "serve"], serve_env)
        procs.append(serve)
        serve.wait_for("control plane started", timeout_s=60.0)
        extra = Proc("worker", ["-m", "service.cli", "worker", "--id", "extra"])
        procs.append(extra)
        extra.wait_for("stillpoint worker extra running", timeout_s=60.0)
        with Transport(ZenohOptions(mode="client", connect=(DEFAULT_ENDPOINT,))) as t:

            def workers() -> set[str]:
                return {keys.worker_of(k) for k in live_tokens(t, f"{keys.WORKERS}/*")}

            # the local worker and the extra one, each seen by the cluster
            assert wait_until(lambda: len(workers()) == 2 and "extra" in workers(), 30.0)
        assert "peer mode" not in extra.output
        extra.signal(signal.SIGTERM)
        assert extra.wait(20.0) == 0, extra.output
        serve.signal(signal.SIGTERM)
        assert serve.wait(30.0) == 0, serve.output
