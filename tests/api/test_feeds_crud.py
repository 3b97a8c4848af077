"""Feed CRUD through the real app: create, list, read, update, delete, reference reset."""

from __future__ import annotations

from tests.fixtures import AUTH, AppService


def test_create_list_get_update_delete(app_service: AppService) -> None:
    c = app_service.client
    r = c.post("/feeds", json={"id": "crud", "engine": {"method": "stabkal-rig"}}, headers=AUTH)
    assert r.status_code == 201, r.text
    assert r.headers["location"] == "/feeds/crud"
    body = r.json()
    assert body["id"] == "crud"
    assert body["engine"]["method"] == "stabkal-rig"
    assert body["keys"] == {
        "input": "stillpoint/crud/raw",
        "imu": "stillpoint/crud/imu",
        "stabilized": "stillpoint/crud/stabilized",
        "meta": "stillpoint/crud/meta",
    }
    assert "crud" in [f["id"] for f in c.get("/feeds").json()]
    assert c.get("/feeds/crud").json() == body

    r = c.patch(
        "/feeds/crud",
        json={"engine": {"method": "combi-per", "tracker": {"max_corners": 300}}},
        headers=AUTH,
    )
    assert r.status_code == 200, r.text
    assert r.json()["engine"]["method"] == "combi-per"
    assert r.json()["engine"]["tracker"]["max_corners"] == 300
    # deep merge: the rest of the tracker config is kept
    assert r.json()["engine"]["tracker"]["lk_window"] == body["engine"]["tracker"]["lk_window"]
    assert app_service.manager.get("crud").engine.tracker.max_corners == 300

    assert c.delete("/feeds/crud", headers=AUTH).status_code == 204
    assert c.get("/feeds/crud").status_code == 404
    assert "crud" not in [f["id"] for f in c.get("/feeds").json()]


def test_custom_keys(app_service: AppService) -> None:
    c = app_service.client
    spec = {
        "id": "keyed",
        "input_key": "cams/front/jpeg",
        "imu_key": "cams/front/gyro",
        "output_prefix": "out/front",
    }
    r = c.post("/feeds", json=spec, headers=AUTH)
    assert r.status_code == 201, r.text
    assert r.json()["keys"] == {
        "input": "cams/front/jpeg",
        "imu": "cams/front/gyro",
        "stabilized": "out/front/stabilized",
        "meta": "out/front/meta",
    }
    r = c.patch("/feeds/keyed", json={"input_key": "cams/back/jpeg"}, headers=AUTH)
    assert r.json()["keys"]["input"] == "cams/back/jpeg"
    r = c.patch("/feeds/keyed", json={"imu_key": None}, headers=AUTH)
    assert r.json()["keys"]["imu"] == "stillpoint/keyed/imu"
    assert c.delete("/feeds/keyed", headers=AUTH).status_code == 204


def test_reset_reference_and_stats(app_service: AppService) -> None:
    c = app_service.client
    assert c.post("/feeds", json={"id": "ref"}, headers=AUTH).status_code == 201
    r = c.post("/feeds/ref/reference", headers=AUTH)
    assert r.status_code == 202
    assert r.json() == {"id": "ref", "status": "requested"}
    stats = c.get("/feeds/ref/stats").json()
    assert stats["id"] == "ref"
    assert stats["frames_processed"] == 0
    assert stats["lock"] is None  # no frame yet
    c.delete("/feeds/ref", headers=AUTH)


def test_health_reports_zenoh_and_feeds(app_service: AppService) -> None:
    c = app_service.client
    c.post("/feeds", json={"id": "healthy"}, headers=AUTH)
    r = c.get("/health")
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["status"] == "ok"
    assert body["zenoh"]["open"] is True
    assert body["zenoh"]["zid"] == str(app_service.transport.session.zid())
    assert "healthy" in [f["id"] for f in body["feeds"]]
    c.delete("/feeds/healthy", headers=AUTH)


def test_openapi_docs(app_service: AppService) -> None:
    c = app_service.client
    docs = c.get("/docs")
    assert docs.status_code == 200
    assert "swagger" in docs.text.lower()
    schema = c.get("/openapi.json").json()
    for path in (
        "/health",
        "/feeds",
        "/feeds/{feed_id}",
        "/feeds/{feed_id}/reference",
        "/feeds/{feed_id}/stats",
        "/feeds/{feed_id}/snapshot.jpg",
        "/metrics",
    ):
        assert path in schema["paths"], path
    schemes = schema["components"]["securitySchemes"]
    assert any(s.get("name") == "X-API-Key" and s.get("in") == "header" for s in schemes.values())
    # mutating operations declare the key; reads do not here (the API is on loopback)
    assert schema["paths"]["/feeds"]["post"].get("security")
    assert not schema["paths"]["/feeds"]["get"].get("security")
    for path, ops in schema["paths"].items():
        for method, op in ops.items():
            statuses = set(op["responses"])
            if method in ("post", "patch", "delete"):
                assert {"401", "403", "429"} <= statuses, (method, path)
            if "422" in statuses:
                assert op["responses"]["422"]["content"]["application/json"]["schema"] == {
                    "$ref": "#/components/schemas/ErrorOut"
                }, (method, path)
