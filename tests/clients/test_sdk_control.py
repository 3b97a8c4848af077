"""The SDK and the control CLI against the real app served by uvicorn on loopback."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from clients import control
from clients.sdk import ApiError, ApiUnavailableError, StillpointClient
from service.feeds.models import FeedPatch, FeedSpec
from service.runtime.server import ApiServer
from tests.fixtures import API_KEY, AppService, FramePump, free_port, wait_until


@pytest.fixture(scope="module")
def api_url(app_service: AppService) -> Iterator[str]:
    server = ApiServer(app_service.client.app, "127.0.0.1", free_port(), log_level="warning")  # type: ignore[arg-type]
    server.start()
    yield server.url
    server.stop()


@pytest.fixture
def sdk(api_url: str) -> Iterator[StillpointClient]:
    with StillpointClient(api_url, API_KEY, timeout=10.0) as client:
        yield client


def test_sdk_round_trip(sdk: StillpointClient) -> None:
    created = sdk.create_feed(FeedSpec(id="sdk1", input_key="cams/sdk1"))
    assert created.id == "sdk1"
    assert created.keys.input == "cams/sdk1"
    assert "sdk1" in [f.id for f in sdk.list_feeds()]
    assert sdk.get_feed("sdk1") == created
    updated = sdk.update_feed("sdk1", FeedPatch(engine={"method": "stabkal-per"}))
    assert updated.engine.method.value == "stabkal-per"
    sdk.reset_reference("sdk1")
    assert sdk.stats("sdk1").id == "sdk1"
    with pytest.raises(ApiError) as err:
        sdk.snapshot("sdk1")
    assert err.value.status == 409
    assert sdk.health().status == "ok"
    assert sdk.wait_healthy(timeout_s=5.0).zenoh.open
    assert "stillpoint_feed_frames_processed_total" in sdk.metrics()
    sdk.delete_feed("sdk1")
    with pytest.raises(ApiError) as err:
        sdk.get_feed("sdk1")
    assert err.value.status == 404
    assert "sdk1" in err.value.detail


def test_sdk_errors_carry_the_server_message(api_url: str, sdk: StillpointClient) -> None:
    with pytest.raises(ApiError) as err:
        sdk.update_feed("nosuch", FeedPatch(engine={"method": "raw"}))
    assert err.value.status == 404
    sdk.create_feed(FeedSpec(id="sdk2"))
    with pytest.raises(ApiError) as err:
        sdk.create_feed(FeedSpec(id="sdk2"))
    assert err.value.status == 409
    with pytest.raises(ApiError) as err:
        sdk.update_feed("sdk2", {"engine": {"method": "bogus"}})
    assert err.value.status == 422
    assert "engine.method" in err.value.detail
    with StillpointClient(api_url, api_key=None) as anonymous:
        with pytest.raises(ApiError) as err:
            anonymous.delete_feed("sdk2")
        assert err.value.status == 401
        assert "missing API key" in err.value.detail
        assert anonymous.get_feed("sdk2").id == "sdk2"  # reads need no key
    sdk.delete_feed("sdk2")


def test_sdk_unreachable_server() -> None:
    with StillpointClient(f"http://127.0.0.1:{free_port()}", timeout=2.0) as client:
        with pytest.raises(ApiUnavailableError, match="cannot reach"):
            client.list_feeds()
        with pytest.raises(ApiUnavailableError):
            client.wait_healthy(timeout_s=0.3, interval_s=0.1)


def _run(
    capsys: pytest.CaptureFixture[str], api_url: str, *argv: str, key: str | None = API_KEY
) -> tuple[int, str, str]:
    args = ["--url", api_url, *(["--api-key", key] if key else []), *argv]
    code = control.main(args)
    out, err = capsys.readouterr()
    return code, out, err


def test_control_cli_lifecycle(
    capsys: pytest.CaptureFixture[str],
    api_url: str,
    pump: Callable[[str], FramePump],
    tmp_path: Path,
) -> None:
    code, out, err = _run(
        capsys, api_url, "feeds", "create", "cli1", "--method", "stabkal-per",
        "--set", "engine.tracker.max_corners=300", "--set", "output.jpeg_quality=70",
    )  # fmt: skip
    assert code == 0, err
    feed = json.loads(out)
    assert feed["engine"]["method"] == "stabkal-per"
    assert feed["engine"]["tracker"]["max_corners"] == 300
    assert feed["output"]["jpeg_quality"] == 70

    code, out, _ = _run(capsys, api_url, "feeds", "list")
    assert code == 0 and "cli1" in [f["id"] for f in json.loads(out)]
    code, out, _ = _run(capsys, api_url, "feeds", "update", "cli1", "--border", "replicate")
    assert code == 0 and json.loads(out)["engine"]["border"] == "replicate"
    assert json.loads(out)["engine"]["tracker"]["max_corners"] == 300
    code, out, _ = _run(capsys, api_url, "feeds", "get", "cli1")
    assert code == 0 and json.loads(out)["engine"]["border"] == "replicate"
    code, out, _ = _run(capsys, api_url, "feeds", "reset", "cli1")
    assert code == 0
    # a feed without IMU has no calibration to adopt: the API's 409, exit status 1
    code, _, err = _run(capsys, api_url, "feeds", "calibrate", "cli1", "--freeze")
    assert code == 1 and "409" in err and "no calibration estimate" in err

    def processed() -> int:
        code, out, _ = _run(capsys, api_url, "feeds", "stats", "cli1")
        return int(json.loads(out)["frames_processed"]) if code == 0 else -1

    with pump("cli1"):
        assert wait_until(lambda: processed() >= 2)
    shot = tmp_path / "cli1.jpg"
    code, out, err = _run(capsys, api_url, "feeds", "snapshot", "cli1", "-o", str(shot), "--raw")
    assert code == 0, err
    image = cv2.imdecode(np.frombuffer(shot.read_bytes(), np.uint8), cv2.IMREAD_COLOR)
    assert image is not None and image.shape == (180, 320, 3)
    assert json.loads(out)["bytes"] == shot.stat().st_size

    code, out, _ = _run(capsys, api_url, "feeds", "delete", "cli1")
    assert code == 0 and json.loads(out) == {"id": "cli1", "deleted": True}


def test_control_cli_errors(
    capsys: pytest.CaptureFixture[str], api_url: str, tmp_path: Path
) -> None:
    code, _, err = _run(capsys, api_url, "feeds", "get", "nosuch")
    assert code == 1 and "404" in err and "nosuch" in err
    code, _, err = _run(capsys, api_url, "feeds", "create", "nokey", key=None)
    assert code == 1 and "401" in err and "API key" in err
    code, _, err = _run(capsys, api_url, "feeds", "create", "Bad!")
    assert code == 2 and "id" in err  # refused locally by FeedSpec
    code, _, err = _run(capsys, api_url, "feeds", "update", "nosuch")
    assert code == 2 and "nothing to update" in err
    code, _, err = _run(capsys, api_url, "feeds", "update", "x", "--set", "novalue")
    assert code == 2 and "KEY.PATH=VALUE" in err
    # a value the models refuse: one line naming the field and the rule
    code, _, err = _run(
        capsys, api_url, "feeds", "update", "x", "--set", "engine.tracker.proc_width=5"
    )
    assert code == 2 and err.count("\n") == 1, err
    assert "engine.tracker.proc_width" in err and "greater than or equal to 128" in err, err
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    code, _, err = _run(capsys, api_url, "feeds", "create", "fromfile", "--file", str(bad))
    assert code == 2 and "not valid JSON" in err
    code, _, err = _run(capsys, f"http://127.0.0.1:{free_port()}", "feeds", "list")
    assert code == 1 and "cannot reach" in err
    with pytest.raises(SystemExit):
        control.main(["feeds", "frobnicate"])


def test_control_create_from_file(
    capsys: pytest.CaptureFixture[str], api_url: str, tmp_path: Path
) -> None:
    spec = tmp_path / "spec.json"
    spec.write_text(
        json.dumps({"engine": {"method": "reglpos-rig"}, "output": {"encoding": "gray8"}})
    )
    code, out, err = _run(capsys, api_url, "feeds", "create", "filed", "--file", str(spec))
    assert code == 0, err
    assert json.loads(out)["output"]["encoding"] == "gray8"
    assert _run(capsys, api_url, "feeds", "delete", "filed")[0] == 0


def test_parse_assignments() -> None:
    tree = control.parse_assignments(
        ["engine.tracker.max_corners=300", "engine.method=raw", "output.publish_frames=false"]
    )
    assert tree == {
        "engine": {"tracker": {"max_corners": 300}, "method": "raw"},
        "output": {"publish_frames": False},
    }
    with pytest.raises(control.UsageError):
        control.parse_assignments(["engine=1", "engine.method=raw"])
