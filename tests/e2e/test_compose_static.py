"""Static checks of deploy/: no Docker engine here, so the compose file, the router config,
the Dockerfile and the lock file are checked against the code and docs/DEPLOY.md."""

from __future__ import annotations

import re
import tomllib
from importlib import metadata
from json import loads as json_loads
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from clients import publisher
from service.feeds.store import load_feeds_file
from service.settings import Settings
from tests.fixtures import API_KEY, ROOT

DEPLOY = ROOT / "deploy"
COMPOSE = DEPLOY / "docker-compose.yml"
DEPLOY_DOC = ROOT / "docs" / "DEPLOY.md"
INTERPOLATION = re.compile(r"\$\{(?P<name>[A-Z0-9_]+)(?::?[-?](?P<rest>[^}]*))?\}")


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    data = yaml.safe_load(COMPOSE.read_text())
    assert isinstance(data, dict)
    return data


def _interpolate(value: str, env: dict[str, str]) -> str:
    """Compose-style ``${VAR}``, ``${VAR:-default}``, ``${VAR:?error}`` substitution."""

    def sub(m: re.Match[str]) -> str:
        name = m.group("name")
        if name in env:
            return env[name]
        if ":-" in m.group(0):
            return m.group("rest") or ""
        raise AssertionError(f"compose requires {name}: {m.group('rest')}")

    return INTERPOLATION.sub(sub, value)


def _service_env(compose: dict[str, Any], name: str, env: dict[str, str]) -> dict[str, str]:
    raw = compose["services"][name].get("environment", {})
    assert isinstance(raw, dict), "environment is written as a mapping"
    return {k: _interpolate(str(v), env) for k, v in raw.items()}


def test_services_and_topology(compose: dict[str, Any]) -> None:
    services = compose["services"]
    assert set(services) == {"zenoh", "stillpoint", "publisher"}
    svc = services["stillpoint"]
    assert svc["depends_on"]["zenoh"]["condition"] in {"service_started", "service_healthy"}
    assert svc["restart"] in {"unless-stopped", "always"}
    assert svc["build"]["dockerfile"] == "deploy/Dockerfile"
    assert (DEPLOY / svc["build"]["context"]).resolve() == ROOT.resolve()
    pub = services["publisher"]
    assert pub["profiles"] == ["demo"], "the demo publisher only runs under --profile demo"
    assert pub["depends_on"]["stillpoint"]["condition"] == "service_healthy"
    assert pub["image"] == svc["image"]
    assert set(compose["volumes"]) == {"state"}


def test_zenoh_is_authenticated_and_access_controlled(compose: dict[str, Any]) -> None:
    """The router requires user/password (a docker secret written by `stillpoint keygen`)
    and denies by default; each client has its own credentials; no secret is committed.
    (The live behaviour is tested in tests/transport/test_zenoh_security.py.)"""
    config = zenoh.Config.from_file(str(DEPLOY / "zenoh-router.json5"))
    assert config.get_json("transport/auth/usrpwd/dictionary_file") == '"/run/secrets/zenoh_users"'
    assert config.get_json("access_control/enabled") == "true"
    assert config.get_json("access_control/default_permission") == '"deny"'
    services = compose["services"]
    assert services["zenoh"]["secrets"] == ["zenoh_users"]
    for name in compose["secrets"].values():
        assert name["file"].startswith("./secrets/"), "secrets come from keygen's directory"
    assert "deploy/secrets/" in (ROOT / ".gitignore").read_text().splitlines()
    env = _service_env(compose, "stillpoint", {"STILLPOINT_API_KEY": API_KEY})
    assert env["STILLPOINT_ZENOH_USER"] == "stillpoint"
    assert env["STILLPOINT_ZENOH_PASSWORD_FILE"] == "/run/secrets/zenoh_stillpoint_password"
    assert "zenoh_stillpoint_password" in services["stillpoint"]["secrets"]
    pub = services["publisher"]
    assert "--zenoh-user=camera" in pub["command"]
    assert "zenoh_camera_password" in pub["secrets"]


def test_router_image_matches_python_binding(compose: dict[str, Any]) -> None:
    binding = metadata.version("eclipse-zenoh")
    assert compose["services"]["zenoh"]["image"] == f"eclipse/zenoh:{binding}"
    lock = (DEPLOY / "requirements.lock").read_text()
    assert f"eclipse-zenoh=={binding}" in lock.splitlines()


def test_router_config_parses_and_hides_rest_plugin(compose: dict[str, Any]) -> None:
    router = compose["services"]["zenoh"]
    mounts = {m.split(":")[1]: m.split(":")[0] for m in router["volumes"]}
    config_path = router["command"][router["command"].index("-c") + 1]
    assert (DEPLOY / mounts[config_path]).resolve() == (DEPLOY / "zenoh-router.json5").resolve()
    config = zenoh.Config.from_file(str(DEPLOY / "zenoh-router.json5"))
    assert config.get_json("mode") == '"router"'
    assert config.get_json("plugins") == "{}", "no plugin (REST) is configured"
    assert config.get_json("scouting/multicast/enabled") == "false"
    assert "7447" in config.get_json("listen/endpoints")
    assert "--rest-http-port" not in router["command"] or "none" in router["command"]
    assert router["ports"] == ["7447:7447/tcp"], "only zenoh sessions are published"
    assert not any("8000" in p for p in router["ports"])


def test_service_environment_is_valid_settings(compose: dict[str, Any]) -> None:
    env = _service_env(compose, "stillpoint", {"STILLPOINT_API_KEY": API_KEY})
    fields = {f"STILLPOINT_{name.upper()}" for name in Settings.model_fields}
    unknown = set(env) - fields
    assert not unknown, f"compose sets variables Settings does not read: {unknown}"
    settings = Settings.model_validate(
        {k.removeprefix("STILLPOINT_").lower(): v for k, v in env.items()}
    )
    opts = settings.zenoh_options()
    assert opts.mode == "client"
    assert opts.connect == ("tcp/zenoh:7447",)
    assert opts.listen == ()
    assert opts.multicast_scouting is False
    assert opts.connect_timeout_ms == -1
    assert settings.api_host == "0.0.0.0"
    assert settings.api_key_value == API_KEY
    assert settings.dev_mode is False


def test_api_key_is_required_from_environment(compose: dict[str, Any]) -> None:
    raw = compose["services"]["stillpoint"]["environment"]["STILLPOINT_API_KEY"]
    assert raw.startswith("${STILLPOINT_API_KEY:?"), "no default key: compose refuses to start"
    with pytest.raises(AssertionError, match="compose requires STILLPOINT_API_KEY"):
        _service_env(compose, "stillpoint", {})


def test_ports_state_volume_and_healthcheck(compose: dict[str, Any]) -> None:
    svc = compose["services"]["stillpoint"]
    env = _service_env(compose, "stillpoint", {"STILLPOINT_API_KEY": API_KEY})
    port = env["STILLPOINT_API_PORT"]
    assert f"{port}:{port}" in svc["ports"]
    state_dir = str(Path(env["STILLPOINT_STATE_FILE"]).parent)
    assert f"state:{state_dir}" in svc["volumes"]
    feeds_mount = next(v for v in svc["volumes"] if v.endswith(":ro") and "feeds" in v)
    host, container, _ = feeds_mount.split(":")
    assert container == env["STILLPOINT_FEEDS_FILE"]
    assert [s.id for s in load_feeds_file(DEPLOY / host)] == ["demo"]
    check = svc["healthcheck"]
    assert check["test"][0] == "CMD"
    assert f"http://127.0.0.1:{port}/health" in " ".join(check["test"])
    for key in ("interval", "timeout", "retries", "start_period"):
        assert key in check


def test_demo_publisher_command_parses(compose: dict[str, Any]) -> None:
    """The publisher's compose command is valid for clients.publisher and targets the
    pre-defined demo feed through the router."""
    pub = compose["services"]["publisher"]
    assert pub["entrypoint"] == ["python", "-m", "clients.publisher"]
    config = publisher.config_from_args(publisher.build_parser().parse_args(pub["command"]))
    assert config.key == "stillpoint/demo/raw"
    assert config.source.startswith("synthetic")
    assert config.loop
    assert config.zenoh.mode == "client"
    assert config.zenoh.connect == ("tcp/zenoh:7447",)
    assert config.zenoh.connect_timeout_ms == -1, "retries until the router is up"
    assert not config.zenoh.multicast_scouting
    assert config.zenoh.user == "camera"
    assert str(config.zenoh.password_file) == "/run/secrets/zenoh_camera_password"


def test_dockerfile_slim_non_root_pinned_healthcheck() -> None:
    text = (DEPLOY / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim\b", text, re.M)
    user = re.findall(r"^USER (\S+)", text, re.M)
    assert user and user[-1] not in {"root", "0"}
    assert "pip install -r /app/requirements.lock" in text
    assert "pip install --no-deps" in text, "the project itself adds no unpinned dependency"
    assert "HEALTHCHECK" in text and "/health" in text
    assert re.search(r'^ENTRYPOINT \["stillpoint"\]', text, re.M)


def test_lock_pins_every_runtime_dependency() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    pins: dict[str, str] = {}
    for line in (DEPLOY / "requirements.lock").read_text().splitlines():
        if line and not line.startswith("#"):
            name, _, version = line.partition("==")
            assert version, f"unpinned line {line!r}"
            pins[canonicalize_name(name)] = version
    for raw in project["dependencies"]:
        req = Requirement(raw)
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} is missing from deploy/requirements.lock"
        assert req.specifier.contains(pins[name], prereleases=True), f"{name} pin vs {req}"


def test_deploy_doc_matches_compose(compose: dict[str, Any]) -> None:
    doc = DEPLOY_DOC.read_text()
    for name in compose["services"]:
        assert f"`{name}`" in doc, f"service {name} is not documented"
    for var in compose["services"]["stillpoint"]["environment"]:
        assert f"`{var}`" in doc, f"{var} is not documented"
    for name in Settings.model_fields:
        assert f"`STILLPOINT_{name.upper()}`" in doc, f"setting {name} is not documented"
    for port in ("7447", "8000"):
        assert port in doc
    assert "eclipse/zenoh:1.10.2" in doc


def test_cluster_routers_mesh_under_access_control() -> None:
    """deploy/docker-compose.cluster.yml: both routers run the cluster config (deny by
    default), authenticate to each other as user ``router``, link over mutual TLS with
    the certificates keygen issues (each mounted where the config reads it) and name each
    other by the certificates' common names; every Stillpoint process connects to both.
    (The live mesh is tested in tests/transport/test_zenoh_security.py.)"""
    from service.runtime.keygen import MESH_ROUTERS, secret_files

    cluster = yaml.safe_load((DEPLOY / "docker-compose.cluster.yml").read_text())
    config_file = DEPLOY / "zenoh-router-cluster.json5"
    config = zenoh.Config.from_file(str(config_file))
    assert config.get_json("access_control/enabled") == "true"
    assert config.get_json("access_control/default_permission") == '"deny"'
    subjects = {s["id"]: s for s in json_loads(config.get_json("access_control/subjects"))}
    routers = {k: v for k, v in subjects["routers"].items() if v is not None}
    assert routers == {"id": "routers", "cert_common_names": list(MESH_ROUTERS)}
    policies = json_loads(config.get_json("access_control/policies"))
    (mesh,) = [p for p in policies if "mesh" in p["rules"]]
    assert mesh["subjects"] == ["routers"], "only a router's certificate opens the mesh"
    tls = json_loads(config.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    assert json_loads(config.get_json("listen/endpoints")) == ["tcp/[::]:7447", "tls/[::]:7448"]
    services = cluster["services"]
    written = secret_files()
    for name in MESH_ROUTERS:
        command = [str(a) for a in services[name]["command"]]
        mounts = {m.split(":")[1]: m.split(":")[0] for m in services[name]["volumes"]}
        assert mounts[command[command.index("-c") + 1]] == "./zenoh-router-cluster.json5"
        assert '--cfg=transport/auth/usrpwd/user:"router"' in command
        assert any("STILLPOINT_ZENOH_ROUTER_PASSWORD" in a for a in command)
        assert not any(a.startswith("--id") for a in command), "an id proves nothing"
        # each router's own certificate and key, where the shared config reads them
        targets = {}
        for entry in services[name]["secrets"]:
            source, target = (entry, entry) if isinstance(entry, str) else entry.values()
            targets["/run/secrets/" + target] = cluster["secrets"][source]["file"]
        assert targets[tls["root_ca_certificate"]] == "./secrets/mesh_ca.pem"
        for key in ("listen_certificate", "connect_certificate"):
            assert targets[tls[key]] == f"./secrets/{name}.pem"
        for key in ("listen_private_key", "connect_private_key"):
            assert targets[tls[key]] == f"./secrets/{name}.key"
        for path in targets.values():
            assert path.removeprefix("./secrets/") in written, f"keygen writes {path}"
    assert services["zenoh2"]["command"][services["zenoh2"]["command"].index("-e") + 1] == (
        "tls/zenoh1:7448"
    )
    for name, svc in services.items():
        if name.startswith("zenoh"):
            continue
        env = svc["environment"]
        assert env["STILLPOINT_ZENOH_CONNECT"] == "tcp/zenoh1:7447,tcp/zenoh2:7447", name
        assert env["STILLPOINT_ZENOH_USER"] == "stillpoint", name
