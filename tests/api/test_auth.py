"""Keys and roles: key strength at start, operator and viewer keys, reads that need a key
off loopback, the throttle on failed attempts (429), the dashboard cookie."""

from __future__ import annotations

import logging
from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

from service.api import create_app
from service.feeds import FeedManager, MemoryStore
from service.feeds.models import FeedSpec
from service.runtime.keygen import new_key
from service.settings import Settings
from service.transport import Transport
from service.transport.config import loopback_options
from tests.fixtures import free_port

OPERATOR = new_key()
VIEWER = new_key()


@pytest.mark.parametrize(
    ("key", "why"),
    [
        ("aaaaaaaaaaaaaaaa", "guessable"),
        ("password12345678", "guessable"),
        ("0123456789abcdef", "guessable"),
        ("short", "shorter than 16"),
        ("changeme", "shorter than 16"),
    ],
)
def test_weak_keys_are_refused_at_start(key: str, why: str) -> None:
    with pytest.raises(ValueError, match=why) as info:
        Settings(api_key=key, state_file=None)
    assert "stillpoint keygen" in str(info.value)
    with pytest.raises(ValueError, match="STILLPOINT_VIEWER_KEY is too weak"):
        Settings(api_key=OPERATOR, viewer_key=key, state_file=None)


def test_generated_keys_are_strong_and_distinct() -> None:
    assert len({new_key() for _ in range(20)}) == 20
    Settings(api_key=new_key(), viewer_key=new_key(), state_file=None)
    with pytest.raises(ValueError, match="must differ"):
        Settings(api_key=OPERATOR, viewer_key=OPERATOR, state_file=None)


def test_open_reads_only_on_loopback() -> None:
    assert not Settings(api_key=OPERATOR, state_file=None).reads_need_key
    assert Settings(api_key=OPERATOR, api_host="0.0.0.0", state_file=None).reads_need_key
    with pytest.raises(ValueError, match="needs the API on loopback"):
        Settings(api_key=OPERATOR, api_host="0.0.0.0", reads_open=True, state_file=None)
    # closing reads on loopback is allowed
    assert Settings(api_key=OPERATOR, reads_open=False, state_file=None).reads_need_key


@pytest.fixture(scope="module")
def public_api() -> Iterator[TestClient]:
    """The app as the compose file runs it: bound to every interface, both keys."""
    port = free_port()
    settings = Settings(
        api_key=OPERATOR,
        viewer_key=VIEWER,
        api_host="0.0.0.0",
        state_file=None,
        auth_max_failures=5,
        auth_window_s=60.0,
    )
    transport = Transport(loopback_options(port, listen=True))
    with FeedManager(transport, MemoryStore()) as manager:
        manager.create(FeedSpec(id="cam1"))
        with TestClient(create_app(settings, manager, transport=transport)) as client:
            yield client
    transport.close()


READS = [
    "/feeds",
    "/feeds/cam1",
    "/feeds/cam1/stats",
    "/feeds/cam1/snapshot.jpg",
    "/feeds/cam1/history",
    "/metrics",
]


@pytest.mark.parametrize("path", READS)
def test_reads_need_a_key_off_loopback(public_api: TestClient, path: str) -> None:
    r = public_api.get(path)
    assert r.status_code == 401, r.text
    assert r.headers["www-authenticate"] == "X-API-Key"
    for headers in ({"X-API-Key": VIEWER}, {"Authorization": f"Bearer {VIEWER}"}):
        r = public_api.get(path, headers=headers)
        assert r.status_code in (200, 409), (path, r.status_code, r.text)  # 409: no frame yet
    assert public_api.get(path, headers={"X-API-Key": OPERATOR}).status_code in (200, 409)


def test_health_and_docs_stay_open(public_api: TestClient) -> None:
    assert public_api.get("/health").status_code in (200, 503)
    assert public_api.get("/openapi.json").status_code == 200
    schema = public_api.get("/openapi.json").json()
    assert schema["paths"]["/feeds"]["get"]["security"], "reads declare the key here"


def test_the_viewer_key_cannot_change_anything(public_api: TestClient) -> None:
    viewer = {"X-API-Key": VIEWER}
    for method, path in (
        ("POST", "/feeds"),
        ("PATCH", "/feeds/cam1"),
        ("DELETE", "/feeds/cam1"),
        ("POST", "/feeds/cam1/reference"),
    ):
        body = {"id": "x"} if method == "POST" and path == "/feeds" else {}
        r = public_api.request(method, path, headers=viewer, json=body)
        assert r.status_code == 403, (method, path, r.text)
        assert "operator key" in r.json()["detail"]
    r = public_api.post("/feeds/cam1/reference", headers={"X-API-Key": OPERATOR})
    assert r.status_code == 202


def test_failed_attempts_are_logged_and_throttled(
    caplog: pytest.LogCaptureFixture,
) -> None:
    port = free_port()
    settings = Settings(api_key=OPERATOR, state_file=None, auth_max_failures=5)
    transport = Transport(loopback_options(port, listen=True))
    with (
        FeedManager(transport, MemoryStore()) as manager,
        TestClient(create_app(settings, manager, transport=transport)) as client,
        caplog.at_level(logging.WARNING, logger="service.api.auth"),
    ):
        wrong = {"X-API-Key": "wrong-" + new_key()}
        for _ in range(5):
            assert client.post("/feeds", json={"id": "g"}, headers=wrong).status_code == 401
        r = client.post("/feeds", json={"id": "g"}, headers=wrong)
        assert r.status_code == 429
        assert int(r.headers["retry-after"]) >= 1
        assert "too many failed API key attempts" in r.json()["detail"]
        # while throttled even the right key waits: guessing is bounded to 5 a minute
        ok = {"X-API-Key": OPERATOR}
        assert client.post("/feeds", json={"id": "g"}, headers=ok).status_code == 429
        assert client.get("/health").status_code == 200  # health is never throttled
    transport.close()
    records = [r for r in caplog.records if "authentication failed" in r.getMessage()]
    assert records and "testclient" in records[0].getMessage()
    assert all(OPERATOR not in r.getMessage() and "wrong-" not in r.getMessage() for r in records)


def test_dashboard_cookie_authorizes_reads_only(public_api: TestClient) -> None:
    r = public_api.get("/dashboard/auth", headers={"X-API-Key": VIEWER})
    assert r.status_code == 200 and r.json() == {"ok": True, "role": "viewer"}
    assert "httponly" in r.headers["set-cookie"].lower()
    cookies = {"stillpoint_key": VIEWER}
    fresh = TestClient(public_api.app, cookies=cookies)
    assert fresh.get("/feeds/cam1/stats").status_code == 200
    fresh.cookies.set("stillpoint_key", OPERATOR)
    assert fresh.post("/feeds/cam1/reference").status_code == 401, "a cookie never changes state"
