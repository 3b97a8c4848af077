"""Settings from the environment and the zenoh config they build."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from pydantic import ValidationError

from service.settings import Settings
from service.transport.config import ZenohOptions, build_config

KEY = "k3y-that-is-long-enough-000"


def test_reads_prefixed_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("STILLPOINT_API_KEY", KEY)
    monkeypatch.setenv("STILLPOINT_ZENOH_MODE", "client")
    monkeypatch.setenv("STILLPOINT_ZENOH_CONNECT", "tcp/zenoh:7447, tcp/backup:7447")
    monkeypatch.setenv("STILLPOINT_ZENOH_LISTEN", '["tcp/0.0.0.0:7448"]')
    monkeypatch.setenv("STILLPOINT_STATE_FILE", str(tmp_path / "state.json"))
    monkeypatch.setenv("STILLPOINT_API_PORT", "8123")
    monkeypatch.setenv("STILLPOINT_LOG_LEVEL", "debug")
    s = Settings()
    assert s.zenoh_connect == ("tcp/zenoh:7447", "tcp/backup:7447")
    assert s.zenoh_listen == ("tcp/0.0.0.0:7448",)
    assert (s.api_port, s.log_level, s.api_key_value) == (8123, "DEBUG", KEY)
    assert s.state_file == tmp_path / "state.json"
    opts = s.zenoh_options()
    assert opts.mode == "client" and opts.connect == s.zenoh_connect


def test_defaults_are_an_embedded_loopback_peer(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("STILLPOINT_API_KEY", KEY)
    s = Settings()
    assert (s.zenoh_mode, s.zenoh_listen, s.zenoh_connect) == ("peer", ("tcp/127.0.0.1:7447",), ())
    assert s.api_host == "127.0.0.1" and not s.zenoh_multicast_scouting


def test_a_client_listens_only_where_it_is_told(monkeypatch: pytest.MonkeyPatch) -> None:
    """The embedded peer's default listener would take a local router's port: a worker
    started as that router's client failed with "Address already in use"."""
    monkeypatch.setenv("STILLPOINT_API_KEY", KEY)
    monkeypatch.delenv("STILLPOINT_ZENOH_LISTEN", raising=False)
    assert Settings().zenoh_options().listen == ("tcp/127.0.0.1:7447",)  # a peer
    client = Settings(zenoh_mode="client", zenoh_connect=("tcp/127.0.0.1:7447",))
    assert client.zenoh_options().listen == ()
    told = Settings(zenoh_mode="client", zenoh_listen=("tcp/127.0.0.1:7500",))
    assert told.zenoh_options().listen == ("tcp/127.0.0.1:7500",)
    monkeypatch.setenv("STILLPOINT_ZENOH_LISTEN", "tcp/127.0.0.1:7501")
    assert Settings(zenoh_mode="client").zenoh_options().listen == ("tcp/127.0.0.1:7501",)


def test_feeds_run_in_one_worker_process_per_core_by_default(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("STILLPOINT_API_KEY", KEY)
    monkeypatch.delenv("STILLPOINT_WORKERS", raising=False)
    monkeypatch.setattr("os.cpu_count", lambda: 3)
    assert Settings().workers == 3
    monkeypatch.setenv("STILLPOINT_WORKERS", "0")  # the feeds as threads of the service
    assert Settings().workers == 0


@pytest.mark.parametrize("key", [None, "", "   ", "changeme", "short-key"])
def test_insecure_api_key_is_refused(monkeypatch: pytest.MonkeyPatch, key: str | None) -> None:
    monkeypatch.delenv("STILLPOINT_API_KEY", raising=False)
    monkeypatch.delenv("STILLPOINT_DEV_MODE", raising=False)
    with pytest.raises(ValidationError, match="STILLPOINT_API_KEY"):
        Settings() if key is None else Settings(api_key=key)


def test_dev_mode_allows_a_missing_key(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("STILLPOINT_API_KEY", raising=False)
    monkeypatch.setenv("STILLPOINT_DEV_MODE", "1")
    assert Settings().api_key_value is None


def test_empty_state_file_means_memory(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("STILLPOINT_STATE_FILE", "")
    assert Settings(api_key=KEY).state_file is None


def test_build_config_sets_explicit_endpoints_and_scouting() -> None:
    cfg = build_config(
        ZenohOptions(
            mode="client",
            connect=("tcp/127.0.0.1:7999",),
            shared_memory=False,
            connect_timeout_ms=-1,
            fragment_drop_wait_us=200_000,
            tx_queue_size=4,
        )
    )
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(cfg.get_json("listen/endpoints")) == []
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("transport/shared_memory/enabled")) is False
    assert json.loads(cfg.get_json("connect/timeout_ms")) == -1
    drop = json.loads(cfg.get_json("transport/link/tx/queue/congestion_control/drop"))
    assert drop["max_wait_before_drop_fragments"] == 200_000
    assert json.loads(cfg.get_json("transport/link/tx/queue/size"))["data_low"] == 4


def test_config_file_is_applied_first(tmp_path: Path) -> None:
    path = tmp_path / "zenoh.json5"
    path.write_text('{ mode: "router", listen: { endpoints: ["tcp/127.0.0.1:7990"] } }')
    cfg = build_config(ZenohOptions(mode="peer", config_file=path))
    assert json.loads(cfg.get_json("mode")) == "peer"  # explicit options win
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7990"]


@pytest.mark.parametrize("bad", ["nonsense", "udp", "127.0.0.1:7447"])
def test_a_malformed_zenoh_endpoint_is_refused_with_zenohs_reason(
    monkeypatch: pytest.MonkeyPatch, bad: str
) -> None:
    """A typo in an endpoint is an invalid setting (exit 2 with the reason), not a zenoh
    traceback at the session's start; only the form is checked (a host that does not
    resolve shows when the session opens)."""
    monkeypatch.setenv("STILLPOINT_API_KEY", KEY)
    monkeypatch.setenv("STILLPOINT_ZENOH_CONNECT", f"tcp/router:7447,{bad}")
    with pytest.raises(ValidationError, match=f"'{bad}' is not a zenoh endpoint") as err:
        Settings()
    assert "<protocol>/<address>" in str(err.value) and "/root/.cargo" not in str(err.value)
    monkeypatch.delenv("STILLPOINT_ZENOH_CONNECT")
    monkeypatch.setenv("STILLPOINT_ZENOH_LISTEN", bad)
    with pytest.raises(ValidationError, match="not a zenoh endpoint"):
        Settings()
    with pytest.raises(ValidationError, match="not a zenoh endpoint"):
        ZenohOptions(connect=(bad,))
    assert ZenohOptions(connect=("tcp/no-such-host:7447", "tls/[::1]:7447")).connect[0]


def test_a_config_file_value_zenoh_refuses_is_a_transport_error(tmp_path: Path) -> None:
    from service.transport import Transport, TransportError

    path = tmp_path / "zenoh.json5"
    path.write_text('{ connect: { endpoints: ["nonsense"] } }')
    with pytest.raises(TransportError, match="invalid zenoh options"):
        Transport(ZenohOptions(config_file=path)).open()
