"""The control plane's registry start-up over real zenoh sessions on loopback: a control
plane asks the others what they know, and only the others."""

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
