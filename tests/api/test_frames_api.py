"""Routes that need frames: snapshot, runtime PATCH, reference reset and /metrics, with a
second zenoh session publishing a synthetic clip to the feed like a camera."""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
from prometheus_client.parser import text_string_to_metric_families

from service.transport import FrameMeta
from tests.fixtures import AUTH, AppService, FramePump, MetaLog, identity_like, wait_until


def _processed(app_service: AppService, feed_id: str) -> int:
    return int(app_service.client.get(f"/feeds/{feed_id}/stats").json()["frames_processed"])


def test_snapshot_before_and_after_frames(
    app_service: AppService, pump: Callable[[str], FramePump]
) -> None:
    c = app_service.client
    assert c.post("/feeds", json={"id": "snap"}, headers=AUTH).status_code == 201
    r = c.get("/feeds/snap/snapshot.jpg")
    assert r.status_code == 409
    assert "no stabilized frame yet" in r.json()["detail"]
    assert r.headers["retry-after"] == "1"
    with pump("snap"):
        assert wait_until(lambda: _processed(app_service, "snap") >= 3)
    # the answer is at most api_read_cache_ms x 4 old: "no frame yet" included
    assert wait_until(lambda: c.get("/feeds/snap/snapshot.jpg").status_code == 200)
    for which in ("stabilized", "raw"):
        r = c.get(f"/feeds/snap/snapshot.jpg?which={which}")
        assert r.status_code == 200, r.text
        assert r.headers["content-type"] == "image/jpeg"
        image = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
        assert image is not None and image.shape == (180, 320, 3)
    assert c.get("/feeds/snap/snapshot.jpg").content[:2] == b"\xff\xd8"
    c.delete("/feeds/snap", headers=AUTH)


def test_patch_applies_at_runtime(
    app_service: AppService,
    pump: Callable[[str], FramePump],
    subscribe_meta: Callable[[str], MetaLog],
) -> None:
    """Switching a running feed to method=raw makes the next frames' warp the identity,
    without recreating the feed (frame counters keep growing)."""
    c = app_service.client
    assert c.post("/feeds", json={"id": "live"}, headers=AUTH).status_code == 201
    metas = subscribe_meta("live")
    with pump("live"):
        assert wait_until(lambda: len(metas.snapshot()) >= 5)
        first = [FrameMeta.from_json_bytes(m.payload) for m in metas.snapshot()]
        assert all(m.feed == "live" for m in first)
        assert c.get("/feeds/live").json()["engine"]["method"] == "combi-per"

        r = c.patch("/feeds/live", json={"engine": {"method": "raw"}}, headers=AUTH)
        assert r.status_code == 200, r.text
        mark = len(metas.snapshot())
        processed_at_patch = _processed(app_service, "live")

        def raw_frames() -> list[FrameMeta]:
            recent = [FrameMeta.from_json_bytes(m.payload) for m in metas.snapshot()[mark:]]
            return [m for m in recent if identity_like(m.warp) and m.correction_px == 0.0]

        assert wait_until(lambda: len(raw_frames()) >= 3)
        # the feed was not recreated: its frame index keeps counting up
        assert raw_frames()[0].index > first[-1].index
        # REST stats are at most api_read_cache_ms old: wait for them to catch up
        assert wait_until(lambda: _processed(app_service, "live") > processed_at_patch)
    c.delete("/feeds/live", headers=AUTH)


def test_reference_reset_reaches_the_engine(
    app_service: AppService,
    pump: Callable[[str], FramePump],
    subscribe_meta: Callable[[str], MetaLog],
) -> None:
    c = app_service.client
    assert c.post("/feeds", json={"id": "reset"}, headers=AUTH).status_code == 201
    metas = subscribe_meta("reset")
    with pump("reset"):
        assert wait_until(lambda: len(metas.snapshot()) >= 5)
        resets_before = c.get("/feeds/reset/stats").json()["reference_resets"]
        mark = len(metas.snapshot())
        assert c.post("/feeds/reset/reference", headers=AUTH).status_code == 202

        def reset_seen() -> bool:
            recent = [FrameMeta.from_json_bytes(m.payload) for m in metas.snapshot()[mark:]]
            return any(m.reference_reset for m in recent)

        assert wait_until(reset_seen)
        assert wait_until(
            lambda: c.get("/feeds/reset/stats").json()["reference_resets"] > resets_before
        )
    c.delete("/feeds/reset", headers=AUTH)


def test_metrics_exposition(app_service: AppService, pump: Callable[[str], FramePump]) -> None:
    c = app_service.client
    assert c.post("/feeds", json={"id": "metered"}, headers=AUTH).status_code == 201
    with pump("metered"):
        assert wait_until(lambda: _processed(app_service, "metered") >= 5)
    stats = c.get("/feeds/metered/stats").json()
    r = c.get("/metrics")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/plain")
    families = {f.name: f for f in text_string_to_metric_families(r.text)}

    def value(family: str, **labels: str) -> float:
        for s in families[family].samples:
            if all(s.labels.get(k) == v for k, v in labels.items()) and not s.name.endswith(
                "_created"
            ):
                return float(s.value)
        raise AssertionError(f"no sample {family}{labels}")

    assert families["stillpoint_feed_frames_processed"].type == "counter"
    assert value("stillpoint_feed_frames_processed", feed="metered") >= stats["frames_processed"]
    assert value("stillpoint_feed_frames_received", feed="metered") >= stats["frames_received"]
    for name in ("frames_dropped", "frames_rejected", "reference_resets"):
        assert value(f"stillpoint_feed_{name}", feed="metered") >= 0
    assert value("stillpoint_feeds") >= 1
    lock = {
        s.labels["state"]: s.value
        for s in families["stillpoint_feed_lock_state"].samples
        if s.labels["feed"] == "metered"
    }
    assert set(lock) == {"locked", "coasting", "lost", "stalled"}
    assert sum(lock.values()) == 1.0
    assert stats["lock"] is not None and lock[stats["lock"]] == 1.0
    p50 = value("stillpoint_feed_latency_seconds", feed="metered", quantile="0.5")
    p99 = value("stillpoint_feed_latency_seconds", feed="metered", quantile="0.99")
    assert 0.0 < p50 <= p99 < 10.0
    assert value("stillpoint_process_resident_memory_bytes") > 0
    assert families["stillpoint_build_info"].samples[0].labels["version"]
    c.delete("/feeds/metered", headers=AUTH)
    after = list(text_string_to_metric_families(c.get("/metrics").text))
    assert not any(s.labels.get("feed") == "metered" for f in after for s in f.samples)


def test_bad_requests_do_not_disturb_a_running_feed(
    app_service: AppService, pump: Callable[[str], FramePump]
) -> None:
    c = app_service.client
    assert c.post("/feeds", json={"id": "busy"}, headers=AUTH).status_code == 201
    spec = c.get("/feeds/busy").json()
    with pump("busy"):
        assert wait_until(lambda: _processed(app_service, "busy") >= 3)
        bad = [
            c.patch("/feeds/busy", json={"engine": {"method": "nope"}}, headers=AUTH),
            c.patch(
                "/feeds/busy", content=b"{{{", headers={**AUTH, "content-type": "application/json"}
            ),
            c.patch("/feeds/busy", json={"engine": {"method": "raw"}}),
            c.delete("/feeds/busy", headers={"X-API-Key": "wrong"}),
            c.post("/feeds", json={"id": "busy"}, headers=AUTH),
            c.post("/feeds/busy/reference", headers={}),
        ]
        assert [r.status_code for r in bad] == [422, 422, 401, 401, 409, 401]
        after_bad = _processed(app_service, "busy")
        assert wait_until(lambda: _processed(app_service, "busy") >= after_bad + 3)
    assert c.get("/feeds/busy").json() == spec
    assert c.get("/feeds/busy/stats").json()["last_error"] is None
    c.delete("/feeds/busy", headers=AUTH)
