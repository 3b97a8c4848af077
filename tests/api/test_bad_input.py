"""Bad REST input: each gets a 4xx JSON ``{"detail": ...}`` with a clear message, and no
feed is changed by it (the issue's list: unknown feed, invalid parameter values,
duplicate ids, missing/wrong API key, oversized and garbage bodies)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

from tests.fixtures import API_KEY, AUTH, AppService

FEED = "steady"


@pytest.fixture
def steady(app_service: AppService) -> Iterator[dict[str, Any]]:
    """A feed whose definition must survive every bad request unchanged."""
    r = app_service.client.post(
        "/feeds", json={"id": FEED, "engine": {"method": "regkal-per"}}, headers=AUTH
    )
    assert r.status_code == 201, r.text
    before = app_service.client.get(f"/feeds/{FEED}").json()
    yield before
    after = app_service.client.get(f"/feeds/{FEED}").json()
    assert after == before, "a bad request changed the feed"
    assert [s.id for s in app_service.manager.list()].count(FEED) == 1
    app_service.client.delete(f"/feeds/{FEED}", headers=AUTH)


def _assert_error(r: Any, status: int, *needles: str) -> str:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/json")
    detail = r.json()["detail"]
    assert isinstance(detail, str) and detail
    for needle in needles:
        assert needle in detail, f"{needle!r} not in {detail!r}"
    return detail


@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("GET", "/feeds/nosuch"),
        ("PATCH", "/feeds/nosuch"),
        ("DELETE", "/feeds/nosuch"),
        ("POST", "/feeds/nosuch/reference"),
        ("GET", "/feeds/nosuch/stats"),
        ("GET", "/feeds/nosuch/snapshot.jpg"),
    ],
)
def test_unknown_feed_is_404(
    app_service: AppService, steady: dict[str, Any], method: str, path: str
) -> None:
    kwargs: dict[str, Any] = {"headers": AUTH}
    if method == "PATCH":
        kwargs["json"] = {"engine": {"method": "raw"}}
    _assert_error(app_service.client.request(method, path, **kwargs), 404, "nosuch")


def test_duplicate_id_is_409(app_service: AppService, steady: dict[str, Any]) -> None:
    r = app_service.client.post(
        "/feeds", json={"id": FEED, "engine": {"method": "raw"}}, headers=AUTH
    )
    _assert_error(r, 409, FEED, "exists")


def test_duplicate_output_prefix_is_409(app_service: AppService, steady: dict[str, Any]) -> None:
    r = app_service.client.post(
        "/feeds", json={"id": "other", "output_prefix": f"stillpoint/{FEED}"}, headers=AUTH
    )
    _assert_error(r, 409, "output prefix")
    assert app_service.client.get("/feeds/other").status_code == 404


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"id": "Bad Id!"}, "id"),
        ({"id": ""}, "id"),
        ({"id": "x" * 80}, "id"),
        ({"id": "ok1", "engine": {"method": "warp-speed"}}, "engine.method"),
        ({"id": "ok1", "engine": {"tracker": {"max_corners": 1}}}, "engine.tracker.max_corners"),
        ({"id": "ok1", "engine": {"filter": {"decay": 2.0}}}, "engine.filter.decay"),
        ({"id": "ok1", "engine": {"tracker": {"proc_width": "wide"}}}, "proc_width"),
        ({"id": "ok1", "output": {"jpeg_quality": 500}}, "output.jpeg_quality"),
        ({"id": "ok1", "output": {"encoding": "png"}}, "output.encoding"),
        ({"id": "ok1", "input_key": "bad key#"}, "input_key"),
        ({"id": "ok1", "output_prefix": "out/*"}, "output_prefix"),
        ({"id": "ok1", "colour": "red"}, "colour"),
        ({"id": "ok1", "engine": "combi-per"}, "engine"),
        ({}, "id"),
    ],
)
def test_invalid_create_is_422(
    app_service: AppService, steady: dict[str, Any], body: dict[str, Any], field: str
) -> None:
    before = {f["id"] for f in app_service.client.get("/feeds").json()}
    r = app_service.client.post("/feeds", json=body, headers=AUTH)
    detail = _assert_error(r, 422, field)
    assert detail.startswith("invalid request:")
    assert r.json()["errors"], "field errors are listed"
    assert {f["id"] for f in app_service.client.get("/feeds").json()} == before


@pytest.mark.parametrize(
    ("patch", "field"),
    [
        ({"engine": {"method": "warp-speed"}}, "engine.method"),
        ({"engine": {"loss": {"min_inliers": 0}}}, "engine.loss.min_inliers"),
        ({"engine": {"tracker": {"unknown_knob": 3}}}, "unknown_knob"),
        ({"output": {"jpeg_quality": 5}}, "output.jpeg_quality"),
        ({"id": "renamed"}, "id"),
        ({"input_key": "has space"}, "input_key"),
        ({"engine": ["not", "an", "object"]}, "engine"),
    ],
)
def test_invalid_patch_is_422_and_changes_nothing(
    app_service: AppService, steady: dict[str, Any], patch: dict[str, Any], field: str
) -> None:
    r = app_service.client.patch(f"/feeds/{FEED}", json=patch, headers=AUTH)
    _assert_error(r, 422, field)
    assert app_service.manager.get(FEED).engine.method.value == "regkal-per"


@pytest.mark.parametrize(
    ("method", "path", "body"),
    [
        ("POST", "/feeds", {"id": "sneaky"}),
        ("PATCH", f"/feeds/{FEED}", {"engine": {"method": "raw"}}),
        ("DELETE", f"/feeds/{FEED}", None),
        ("POST", f"/feeds/{FEED}/reference", None),
    ],
)
@pytest.mark.parametrize(
    ("headers", "needle"),
    [
        ({}, "missing API key"),
        ({"X-API-Key": "wrong-key"}, "wrong API key"),
        ({"X-API-Key": ""}, "missing API key"),
        ({"X-API-Key": API_KEY + "x"}, "wrong API key"),
        ({"X-Api-Key": API_KEY[:-1]}, "wrong API key"),  # header names are case-insensitive
    ],
)
def test_mutations_need_the_api_key(
    app_service: AppService,
    steady: dict[str, Any],
    method: str,
    path: str,
    body: dict[str, Any] | None,
    headers: dict[str, str],
    needle: str,
) -> None:
    r = app_service.client.request(method, path, json=body, headers=headers)
    _assert_error(r, 401, needle)
    assert r.headers["www-authenticate"] == "X-API-Key"
    assert app_service.client.get("/feeds/sneaky").status_code == 404


def test_reads_need_no_key(app_service: AppService, steady: dict[str, Any]) -> None:
    for path in ("/health", "/feeds", f"/feeds/{FEED}", f"/feeds/{FEED}/stats", "/metrics"):
        assert app_service.client.get(path).status_code == 200, path


def test_oversized_body_is_413(app_service: AppService, steady: dict[str, Any]) -> None:
    big = b'{"id": "big", "pad": "' + b"x" * 200_000 + b'"}'
    r = app_service.client.post(
        "/feeds", content=big, headers={**AUTH, "content-type": "application/json"}
    )
    _assert_error(r, 413, "too large")
    assert app_service.client.get("/feeds/big").status_code == 404


def test_oversized_chunked_body_is_413(app_service: AppService, steady: dict[str, Any]) -> None:
    def chunks() -> Any:
        yield b'{"engine": {"method": "raw", "pad": "'
        for _ in range(40):
            yield b"y" * 4096
        yield b'"}}'

    r = app_service.client.patch(
        f"/feeds/{FEED}", content=chunks(), headers={**AUTH, "content-type": "application/json"}
    )
    _assert_error(r, 413, "too large")


@pytest.mark.parametrize(
    ("content", "content_type", "needle"),
    [
        (b'{"id": "half', "application/json", "not valid JSON"),
        (b"\x00\xff\xfe garbage \x89PNG", "application/json", "not valid JSON"),
        (b"", "application/json", "body"),
        (b"[1, 2, 3]", "application/json", "body"),
        (b'"just a string"', "application/json", "body"),
        (b"id=form", "application/x-www-form-urlencoded", "body"),
        (b'{"id": "notype"}', "", "body"),
    ],
)
def test_garbage_body_is_422(
    app_service: AppService, steady: dict[str, Any], content: bytes, content_type: str, needle: str
) -> None:
    headers = {**AUTH, "content-type": content_type} if content_type else dict(AUTH)
    r = app_service.client.post("/feeds", content=content, headers=headers)
    _assert_error(r, 422, needle)
    r = app_service.client.patch(f"/feeds/{FEED}", content=content, headers=headers)
    assert r.status_code == 422, r.text


@pytest.mark.parametrize("which", ["both", "RAW", ""])
def test_invalid_snapshot_choice_is_422(
    app_service: AppService, steady: dict[str, Any], which: str
) -> None:
    _assert_error(app_service.client.get(f"/feeds/{FEED}/snapshot.jpg?which={which}"), 422, "which")


def test_too_long_feed_id_in_path_is_422(app_service: AppService, steady: dict[str, Any]) -> None:
    _assert_error(app_service.client.get("/feeds/" + "a" * 100), 422, "feed_id")


@pytest.mark.parametrize(
    ("body", "status", "needle"),
    [
        ({"id": "kx", "input_key": "a/**/**"}, 422, "input_key"),  # zenoh refuses it: not 500
        ({"id": "kx", "input_key": "a*"}, 422, "input_key"),
        ({"id": "kx", "output_prefix": "@a"}, 422, "output_prefix"),
        ({"id": "kx", "input_key": "stillpoint/**"}, 409, "overlaps its own output"),
        ({"id": "kx", "input_key": "stillpoint/steady/*"}, 409, "feed 'steady'"),
        ({"id": "kx", "output_prefix": "cams/kx", "input_key": "cams/**"}, 409, "overlaps"),
        ({"id": "kx", "imu_key": "a/**/**"}, 422, "imu_key"),
        ({"id": "kx", "imu_key": "stillpoint/kx/*"}, 409, "IMU key 'stillpoint/kx/*' overlaps"),
        ({"id": "kx", "imu_key": "stillpoint/steady/meta"}, 409, "feed 'steady'"),
        ({"id": "kx", "input_key": "cams/kx/*", "imu_key": "cams/kx/imu"}, 409, "its input key"),
    ],
)
def test_key_expressions_are_checked(
    app_service: AppService, steady: dict[str, Any], body: dict[str, Any], status: int, needle: str
) -> None:
    r = app_service.client.post("/feeds", json=body, headers=AUTH)
    _assert_error(r, status, needle)
    assert app_service.client.get("/feeds/kx").status_code == 404


def test_options_and_405_list_every_method_of_the_path(
    app_service: AppService, steady: dict[str, Any]
) -> None:
    r = app_service.client.options(f"/feeds/{FEED}")
    assert r.status_code == 204
    assert r.headers["allow"] == "DELETE, GET, OPTIONS, PATCH"
    r = app_service.client.put(f"/feeds/{FEED}", json={}, headers=AUTH)
    _assert_error(r, 405, "not allowed")
    assert r.headers["allow"] == "DELETE, GET, OPTIONS, PATCH"
    assert app_service.client.options("/feeds").headers["allow"] == "GET, OPTIONS, POST"


@pytest.mark.parametrize(
    "patch",
    [
        {"output": {"publish_frames": 0}},  # lax pydantic would take 0 for false
        {"engine": {"tracker": {"max_corners": "300"}}},
        {"engine": {"tracker": {"max_corners": None}}},
        {"engine": {"bogus": 1}},
    ],
)
def test_bodies_are_as_strict_as_their_schema(
    app_service: AppService, steady: dict[str, Any], patch: dict[str, Any]
) -> None:
    _assert_error(app_service.client.patch(f"/feeds/{FEED}", json=patch, headers=AUTH), 422)


def test_integral_numbers_are_integers_and_null_sections_unchanged(
    app_service: AppService, steady: dict[str, Any]
) -> None:
    c = app_service.client
    r = c.patch(f"/feeds/{FEED}", json={"engine": None, "input": {"size_change_frames": 30.0}},
                headers=AUTH)  # fmt: skip
    assert r.status_code == 200, r.text
    assert r.json()["input"]["size_change_frames"] == 30
    assert r.json()["engine"] == steady["engine"]
    r = c.patch(f"/feeds/{FEED}", json={"input": {"size_change_frames": 25}}, headers=AUTH)
    assert r.status_code == 200
