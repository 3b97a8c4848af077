"""The control plane's registry start-up, and a worker without a control plane, over real
zenoh sessions on loopback: a control plane asks the others what they know, and only the
others; a worker says when no control plane answers."""

from __future__ import annotations

import logging
import time

import pytest

from service.cluster.control import ClusterFeedService
from service.feeds.models import FeedSpec
from service.feeds.store import MemoryStore
from service.transport import Transport


def test_a_control_plane_learns_the_others_feeds_at_start_and_never_waits_for_itself(
    service_transport: Transport, client_transport: Transport, caplog: pytest.LogCaptureFixture
) -> None:
    spec = FeedSpec.model_validate({"id": "mast1", "engine": {"method": "raw"}})
    with (
        caplog.at_level(logging.WARNING, logger="service.cluster.control"),
        ClusterFeedService(service_transport, MemoryStore([spec])) as first,
    ):
        # its own entry queryable waits for the lock the start holds: asking it timed out
        # (2 s, and a warning on every start of a lone control plane)
        assert not [r for r in caplog.records if "not asked" in r.getMessage()]
        t0 = time.monotonic()
        with ClusterFeedService(client_transport) as second:
            started_s = time.monotonic() - t0
            assert [s.id for s in second.list()] == ["mast1"]
        assert [s.id for s in first.list()] == ["mast1"]
    assert not [r for r in caplog.records if "not asked" in r.getMessage()], caplog.text
    print(f"second control plane started in {started_s * 1000:.0f} ms")


def test_a_worker_says_when_no_control_plane_answers_and_when_one_does(
    service_transport: Transport, client_transport: Transport, caplog: pytest.LogCaptureFixture
) -> None:
    """A worker that reads no registry runs nothing: from outside that looks like a wrong
    endpoint or a control plane that is down, so it says so (once), and says when a
    control plane answers again."""
    from service.cluster.worker import ClusterWorker
    from tests.fixtures import wait_until

    def said(text: str) -> int:
        return sum(text in r.getMessage() for r in caplog.records)

    with (
        caplog.at_level(logging.INFO, logger="service.cluster.worker"),
        ClusterWorker(client_transport, "w1", no_control_plane_s=0.3),
    ):
        assert wait_until(lambda: said("no control plane has answered") == 1, 10.0)
        assert said("so it runs no feed") == 1  # it never read a registry
        time.sleep(1.5)  # a registry read or two later: said once, not per read
        assert said("no control plane has answered") == 1
        with ClusterFeedService(service_transport):
            assert wait_until(lambda: said("a control plane answers again") == 1, 10.0)


def test_workers_started_before_any_control_plane_take_their_feeds_at_once(
    service_transport: Transport, client_transport: Transport, caplog: pytest.LogCaptureFixture
) -> None:
    """``stillpoint serve`` starts its workers before its control plane, so they know each
    other before any registry: the later one takes the cluster as it found it (the first
    worker) for the feeds' previous owners. The feed's owner must not wait for a hand-over
    from a worker that never ran the feed (it waited ``handover_wait_s``: 15 s on every
    start): no worker serves the feed's control key, so it waits the short release grace
    only."""
    from service.cluster.ownership import owner
    from service.cluster.worker import ClusterWorker
    from tests.fixtures import wait_until

    feed_id = next(f"mast{i}" for i in range(100) if owner(f"mast{i}", {"w0", "w1"}) == "w1")
    spec = FeedSpec.model_validate({"id": feed_id, "engine": {"method": "raw"}})
    with (
        caplog.at_level(logging.INFO, logger="service.cluster.worker"),
        ClusterWorker(client_transport, "w0", handover_wait_s=60.0) as w0,
    ):
        assert wait_until(lambda: w0.live() == {"w0"}, 10.0)
        with ClusterWorker(client_transport, "w1", handover_wait_s=60.0) as w1:
            assert wait_until(lambda: w0.live() == w1.live() == {"w0", "w1"}, 10.0)
            with ClusterFeedService(service_transport, MemoryStore([spec])):
                # 60 s without the fix: the bound only keeps it from hanging
                assert wait_until(lambda: w1.owned() == [feed_id], 30.0), caplog.text
                assert w0.owned() == []
    assert "runs nowhere" in caplog.text
    assert "no hand-over" not in caplog.text
