"""Nothing ends a feed's thread: the report's killer messages, stage crashes, dead threads,
the crash budget (failed, reported everywhere, control refused), stalls."""

from __future__ import annotations

import json
import queue
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from numpy.typing import NDArray

from service.api import create_app
from service.engine.config import EngineConfig, Method
from service.feeds import FeedManager, MemoryStore
from service.feeds.models import FeedPatch, FeedSpec, FeedState, FeedUnavailableError
from service.feeds.worker import CRASH_BUDGET, FeedWorker
from service.settings import Settings
from service.sim.synthetic import SyntheticClip
from service.transport import Transport, encode_frame
from tests.fixtures import API_KEY, AUTH, FeedClient, wait_until

RAW = EngineConfig(method=Method.RAW)


@pytest.fixture()
def image(small_clip: SyntheticClip) -> NDArray[np.uint8]:
    return small_clip.frame(0)


@pytest.fixture()
def manager(service_transport: Transport) -> Iterator[FeedManager]:
    with FeedManager(service_transport, MemoryStore(), watchdog_s=0.1) as mgr:
        yield mgr


def _worker(manager: FeedManager, feed_id: str) -> FeedWorker:
    return manager._worker(feed_id)


def test_killer_attachments_are_counted_and_the_feed_goes_on(
    manager: FeedManager, client_transport: Transport, image: NDArray[np.uint8]
) -> None:
    """The report's messages (1000-deep JSON, 400-digit ts and index) on every feed's key
    (stillpoint/*/raw): each feed rejects them by reason and processes the next frame."""
    specs = [manager.create(FeedSpec(id=f"k{i}", engine=RAW)) for i in range(2)]
    clients = [FeedClient(client_transport, s) for s in specs]
    for c in clients:
        c.connect(image, 0)
    jpeg = encode_frame(image).payload
    wildcard = client_transport.publisher("stillpoint/*/raw", clients[0].pub.channel)
    killers = [
        b"[" * 1000 + b"]" * 1000,
        json.dumps({"ts": 10**400}).encode(),
        json.dumps({"index": 10**400}).encode(),
    ]
    for n, attachment in enumerate(killers, start=1):
        wildcard.put(jpeg, encoding="image/jpeg", attachment=attachment)
        assert wait_until(lambda n=n: all(manager.stats(s.id).frames_rejected == n for s in specs))  # type: ignore[misc]
    for c in clients:
        before = len(c.metas)
        c.step(image, 99)
        assert len(c.metas) == before + 1
    for s in specs:
        stats = manager.stats(s.id)
        assert stats.counters["rejected_bad_attachment"] == 3
        assert stats.alive and stats.state is FeedState.RUNNING
        assert stats.counters["stage_crashes"] == 0
        assert "bad_attachment" in (stats.last_error or "")


class _Flaky:
    """Wraps a queue's ``get``: raises ``exc`` on the first ``times`` calls."""

    def __init__(self, q: queue.Queue[Any], exc: BaseException, times: int) -> None:
        self._get: Callable[..., Any] = q.get
        self.exc, self.left = exc, times

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if self.left > 0:
            self.left -= 1
            raise self.exc
        return self._get(*args, **kwargs)


def test_a_crashed_stage_is_restarted_and_counted(
    manager: FeedManager, client_transport: Transport, image: NDArray[np.uint8]
) -> None:
    spec = manager.create(FeedSpec(id="crash", engine=RAW))
    client = FeedClient(client_transport, spec)
    client.connect(image, 0)
    worker = _worker(manager, "crash")
    worker._handoff.get = _Flaky(worker._handoff, RuntimeError("bug in emit"), 2)  # type: ignore[method-assign]
    assert wait_until(lambda: manager.stats("crash").counters["stage_crashes"] == 2)
    client.step(image, 1)
    stats = manager.stats("crash")
    assert stats.alive and stats.state is FeedState.RUNNING
    assert "emit stage crashed" in (stats.last_error or "")


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_a_dead_stage_thread_is_restarted_by_the_watchdog(
    manager: FeedManager, client_transport: Transport, image: NDArray[np.uint8]
) -> None:
    spec = manager.create(FeedSpec(id="dead", engine=RAW))
    client = FeedClient(client_transport, spec)
    client.connect(image, 0)
    worker = _worker(manager, "dead")
    # SystemExit is no Exception: it ends the engine thread; the watchdog notices
    worker._decoded.get = _Flaky(worker._decoded, SystemExit(), 1)  # type: ignore[method-assign]
    assert wait_until(lambda: manager.stats("dead").counters["stage_restarts"] == 1)
    client.step(image, 1)
    assert manager.stats("dead").state is FeedState.RUNNING


@pytest.fixture()
def api(manager: FeedManager, service_transport: Transport) -> Iterator[TestClient]:
    settings = Settings(api_key=API_KEY, state_file=None, feeds_file=None)
    with TestClient(create_app(settings, manager, transport=service_transport)) as client:
        yield client


def test_a_feed_over_its_crash_budget_is_failed_everywhere(
    manager: FeedManager, client_transport: Transport, image: NDArray[np.uint8], api: TestClient
) -> None:
    spec = manager.create(FeedSpec(id="doomed", engine=RAW))
    ok = manager.create(FeedSpec(id="healthy", engine=RAW))
    FeedClient(client_transport, ok).connect(image, 0)
    worker = _worker(manager, "doomed")
    worker._handoff.get = _Flaky(worker._handoff, RuntimeError("always"), 10**6)  # type: ignore[method-assign]
    assert wait_until(lambda: manager.stats("doomed").state is FeedState.FAILED, timeout_s=30.0)
    stats = manager.stats("doomed")
    assert not stats.alive and stats.counters["stage_crashes"] == CRASH_BUDGET + 1
    assert stats.failure and "emit stage crashed" in stats.failure
    with pytest.raises(FeedUnavailableError, match="has failed"):
        manager.update("doomed", FeedPatch(engine={"method": "stabkal-per"}))
    # REST: control calls say so, health is degraded with the reason, metrics show it
    r = api.patch("/feeds/doomed", json={"engine": {"method": "raw"}}, headers=AUTH)
    assert r.status_code == 503 and "has failed" in r.json()["detail"]
    r = api.post("/feeds/doomed/reference", headers=AUTH)
    assert r.status_code == 503 and "has failed" in r.json()["detail"]
    assert api.get("/feeds/doomed/snapshot.jpg").status_code == 503
    r = api.get("/feeds/doomed/stats")
    assert r.status_code == 200 and r.json()["state"] == "failed"
    health = api.get("/health")
    assert health.status_code == 503
    body = health.json()
    assert body["status"] == "degraded"
    assert any("'doomed' has failed" in reason for reason in body["reasons"])
    by_id = {f["id"]: f for f in body["feeds"]}
    assert by_id["doomed"]["alive"] is False and by_id["doomed"]["state"] == "failed"
    assert by_id["healthy"]["alive"] is True
    metrics = api.get("/metrics").text
    assert 'stillpoint_feed_up{feed="doomed"} 0.0' in metrics
    assert 'stillpoint_feed_up{feed="healthy"} 1.0' in metrics
    assert 'stillpoint_feed_state{feed="doomed",state="failed"} 1.0' in metrics
    # the other feed runs on, and a failed feed can still be deleted
    assert manager.stats("healthy").state is FeedState.RUNNING
    assert api.delete("/feeds/doomed", headers=AUTH).status_code == 204
    assert api.get("/health").status_code == 200
    del spec


def test_a_feed_without_input_is_stalled_not_locked(
    service_transport: Transport, client_transport: Transport, image: NDArray[np.uint8]
) -> None:
    with FeedManager(service_transport, MemoryStore()) as manager:
        spec = manager.create(FeedSpec(id="quiet", engine=RAW, input={"stall_after_s": 0.5}))
        client = FeedClient(client_transport, spec)
        assert manager.stats("quiet").state is FeedState.WAITING
        client.connect(image, 0)
        assert manager.stats("quiet").state in (FeedState.RUNNING, FeedState.STALLED)
        assert wait_until(lambda: manager.stats("quiet").state is FeedState.STALLED)
        stats = manager.stats("quiet")
        assert stats.lock == "stalled" and stats.engine_lock is not None
        assert stats.seconds_since_last_frame is not None and stats.seconds_since_last_frame > 0.5
        client.step(image, 1)
        stats = manager.stats("quiet")
        assert stats.state is FeedState.RUNNING and stats.lock != "stalled"
