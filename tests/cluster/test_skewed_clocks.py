"""Registration states across workers whose clocks disagree, over real zenoh sessions on
loopback (two workers, a control plane, frames). Machines without NTP drift by seconds:
every cache kept a feed's newest state by its owner's wall clock, so a new owner whose
clock was behind the old one's had its states refused by every cache (its own too) until
its clock caught up, and a failover meanwhile restored the old owner's state, reference
and all. A state is now ordered after every state of the feed its owner has seen, as the
registry's versions are; the move the other way (the new owner's clock ahead) is checked
too."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from contextlib import closing
from functools import partial

import pytest

from service.cluster.control import ClusterFeedService
from service.cluster.ownership import owner
from service.cluster.statestore import StateCache
from service.cluster.worker import ClusterWorker
from service.feeds.models import FeedSpec
from service.feeds.store import MemoryStore
from service.sim import SyntheticClip
from service.transport import Transport
from tests.fixtures import FeedClient, wait_until

SKEW_S = 60.0
HANDOVER_WAIT_S = 20.0  # a move that misses the hand-over waits this long; the test less


def _skewed(by: float) -> Callable[[], float]:
    return lambda: time.time() + by


def _feed_for(new: str, old: str) -> FeedSpec:
    """A feed that moves from ``old`` to ``new`` when ``new`` joins."""
    feed_id = next(f"mast{i}" for i in range(100) if owner(f"mast{i}", {old, new}) == new)
    return FeedSpec.model_validate({"id": feed_id})


def _newest_from(cache: StateCache, feed_id: str) -> str | None:
    """The worker of the newest state of the feed in the cluster: what a new owner
    restores at a failover (every cache asked, the newest kept)."""
    state = cache.fetch(feed_id)
    return None if state is None else state.worker


@pytest.mark.parametrize(
    ("old_skew", "new_skew"),
    [(+SKEW_S, 0.0), (-SKEW_S, 0.0)],
    ids=["new-owner-behind", "new-owner-ahead"],
)
def test_a_move_between_workers_whose_clocks_disagree_keeps_the_state(
    service_transport: Transport,
    client_transport: Transport,
    small_clip: SyntheticClip,
    caplog: pytest.LogCaptureFixture,
    old_skew: float,
    new_skew: float,
) -> None:
    spec = _feed_for("new", "old")
    worker = partial(
        ClusterWorker,
        client_transport,
        state_period_s=0.2,
        handover_wait_s=HANDOVER_WAIT_S,
        no_control_plane_s=60.0,
    )
    with (
        caplog.at_level(logging.INFO, logger="service.cluster.worker"),
        ClusterFeedService(service_transport, MemoryStore([spec])),
        closing(StateCache(service_transport)) as observer,
        worker("old", clock=_skewed(old_skew)) as old,
    ):
        assert wait_until(lambda: old.owned() == [spec.id], 20.0)
        client = FeedClient(client_transport, spec, watch_frames=False)
        client.connect(small_clip.frame(0), frames=False)
        for i in range(1, 6):
            client.step(small_clip.frame(i), i)
        assert wait_until(lambda: _newest_from(observer, spec.id) == "old", 10.0)
        reference = client.metas[-1].reference_index
        t_join = time.monotonic()
        with worker("new", clock=_skewed(new_skew)) as new:
            # the hand-over, not the bound: well under HANDOVER_WAIT_S
            assert wait_until(lambda: new.owned() == [spec.id], HANDOVER_WAIT_S - 5.0)
            moved_s = time.monotonic() - t_join
            assert old.owned() == []
            assert "no hand-over" not in caplog.text
            assert f"took feed {spec.id} (state of old" in caplog.text
            before = len(client.metas)
            for i in range(6, 11):
                client.step(small_clip.frame(i), i)
            taken = client.metas[before:]
            assert {m.worker for m in taken} == {"new"}
            assert {m.reference_index for m in taken} == {reference}  # the same reference
            # the new owner's states are the newest the cluster holds, whatever its clock
            assert wait_until(lambda: _newest_from(observer, spec.id) == "new", 10.0)
    print(f"moved in {moved_s:.2f} s")
