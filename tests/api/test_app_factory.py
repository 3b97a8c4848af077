"""The factory's wiring: the dashboard is optional, apps are independent, and a service
without an API key (dev mode) refuses every mutating call."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from service.api import app as app_module
from service.api import create_app
from service.settings import Settings
from tests.fixtures import API_KEY, AUTH, AppService


def test_dashboard_is_mounted_at_root(app_service: AppService) -> None:
    r = app_service.client.get("/")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/html")


def test_app_without_dashboard_serves_an_index(
    app_service: AppService, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(app_module, "DASHBOARD_MODULE", "service.api.no_such_dashboard")
    settings = Settings(api_key=API_KEY, state_file=None)
    with TestClient(create_app(settings, app_service.manager)) as client:
        assert client.get("/").json()["docs"] == "/docs"
        assert client.get("/feeds").status_code == 200
        # no transport given: health says zenoh is not open
        r = client.get("/health")
        assert r.status_code == 503 and r.json()["status"] == "degraded"


def test_dev_mode_without_key_refuses_mutations(app_service: AppService) -> None:
    settings = Settings(api_key=None, dev_mode=True, state_file=None)
    with TestClient(create_app(settings, app_service.manager)) as client:
        r = client.post("/feeds", json={"id": "nokey"}, headers=AUTH)
        assert r.status_code == 401
        assert "no API key is configured" in r.json()["detail"]
        assert client.get("/feeds/nokey").status_code == 404


def test_two_apps_have_separate_metric_registries(app_service: AppService) -> None:
    settings = Settings(api_key=API_KEY, state_file=None)
    a = create_app(settings, app_service.manager)
    b = create_app(settings, app_service.manager)
    assert a.state.metrics_registry is not b.state.metrics_registry
    with TestClient(a) as ca, TestClient(b) as cb:
        assert "stillpoint_feeds" in ca.get("/metrics").text
        assert "stillpoint_feeds" in cb.get("/metrics").text
