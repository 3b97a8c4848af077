"""The control plane's registry start-up, and a worker without a control plane, over real
zenoh sessions on loopback: a control plane asks the others what they know, and only the
others; a worker says when no control plane answers."""

from __future__ import annotations

import logging
import time
from pathlib import Path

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


def _router_and_sessions(
    mode: str,
) -> tuple[Transport, list[Transport]]:
    """A control plane's router on a free loopback port, and two sessions of ``mode``
    connected to it (workers or control planes; not opened)."""
    from service.transport.config import loopback_options
    from tests.fixtures import free_port

    port = free_port()
    router = Transport(loopback_options(port, listen=True).model_copy(update={"mode": "router"}))
    workers = [
        Transport(loopback_options(port, listen=False).model_copy(update={"mode": mode}))
        for _ in range(2)
    ]
    return router, workers


@pytest.mark.parametrize("mode", ["peer", "client"])
def test_health_names_a_feed_that_two_workers_run_at_once(
    mode: str, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """Two peer workers of one router do not see each other's liveliness (a router does
    not forward between its peers; a peer that listens nowhere cannot be reached), so
    each owns every feed, for ever. Nothing said so. The control plane sees both answer
    for the feed, and /health names the feed and both workers; clients of the router see
    each other and split the feeds, and nothing is said."""
    from service.cluster import control
    from service.cluster.worker import ClusterWorker
    from tests.fixtures import wait_until

    monkeypatch.setattr(control, "DOUBLED_S", 0.0)
    specs = [
        FeedSpec.model_validate({"id": f"mast{i}", "engine": {"method": "raw"}}) for i in range(4)
    ]
    router, sessions = _router_and_sessions(mode)
    with (
        router,
        sessions[0],
        sessions[1],
        caplog.at_level(logging.INFO, logger="service.cluster.control"),
        ClusterFeedService(router, MemoryStore(specs)) as cp,
        ClusterWorker(sessions[0], "w0") as w0,
        ClusterWorker(sessions[1], "w1") as w1,
    ):
        ids = [s.id for s in specs]
        if mode == "peer":
            assert wait_until(lambda: w0.owned() == w1.owned() == ids, 20.0)
            assert w0.live() == {"w0"} and w1.live() == {"w1"}  # the cause
            # both answer for every feed once their control keys are routed to the router
            problems: list[str] = []

            def named_on_every_feed() -> bool:
                cp.workers_alive()
                problems[:] = cp.problems()
                return len(problems) == 4 and all("(w0, w1)" in p for p in problems)

            assert wait_until(named_on_every_feed), problems
            assert "feed 'mast0' runs on 2 workers at once (w0, w1)" in problems[0]
            said = caplog.text.count("runs on 2 workers at once")
            assert said >= 4
            cp.problems()  # said once, not per health call
            assert caplog.text.count("runs on 2 workers at once") == said
        else:
            assert wait_until(
                lambda: sorted(w0.owned() + w1.owned()) == ids and w0.live() == w1.live(),
                20.0,
            )
            assert wait_until(lambda: all(cp.workers_alive().values()), 20.0)
            assert cp.problems() == []
            assert "at once" not in caplog.text


def test_control_planes_whose_files_disagree_on_a_feed_serve_one_definition(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """Two control planes whose feeds files define one feed differently: both versions
    were 0 with one empty origin, so each kept its own, and the workers, which read the
    union of the answers, got either in turn (28 and 12 of 40 reads): the feed switched
    its method every second or so. The definition's digest breaks the tie, so all
    serve the same one and say that the files differ; a change at run time still wins."""
    from service.cluster.registry import read_registry
    from service.feeds.models import FeedPatch
    from tests.fixtures import wait_until

    a = FeedSpec.model_validate({"id": "mast1", "engine": {"method": "combi-per"}})
    b = FeedSpec.model_validate({"id": "mast1", "engine": {"method": "reglpos-per"}})
    router, (second, reader) = _router_and_sessions("client")
    with (
        router,
        second,
        reader,
        caplog.at_level(logging.WARNING, logger="service.cluster.control"),
        ClusterFeedService(router, MemoryStore(), predefined=[a]) as cp1,
        ClusterFeedService(second, MemoryStore(), predefined=[b]) as cp2,
    ):
        # the second asked the first at its start, and the first hears the second's entry
        assert wait_until(lambda: cp1.get("mast1") == cp2.get("mast1"), 10.0)
        served = cp1.get("mast1")
        reads = [read_registry(reader) for _ in range(20)]
        assert all(r is not None and r["mast1"] == served for r in reads)
        assert "defined differently in another control plane's files" in caplog.text
        patched = cp2.update("mast1", FeedPatch.model_validate({"engine": {"method": "raw"}}))
        assert wait_until(lambda: cp1.get("mast1") == patched, 10.0)


def test_a_registry_entry_one_control_plane_missed_reaches_it_by_the_next_sync(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """An entry is put once, on the change: a control plane cut off at that moment (its
    router died, it was reconnecting) missed it and served the older definition until the
    next change, while the workers read both in turn. The control planes ask each other
    every ``sync_period_s``, so the registries meet."""
    from service.feeds.models import FeedPatch
    from tests.fixtures import wait_until

    spec = FeedSpec.model_validate({"id": "mast1", "engine": {"method": "combi-per"}})
    router, (second, _) = _router_and_sessions("client")
    with (
        router,
        second,
        ClusterFeedService(router, MemoryStore([spec]), sync_period_s=0.2) as cp1,
        ClusterFeedService(second, MemoryStore(), sync_period_s=0.2) as cp2,
    ):
        assert wait_until(lambda: cp2.get("mast1") == spec, 10.0)
        with monkeypatch.context() as lost:  # the put of this change never reaches cp2
            lost.setattr(cp1, "_announce", lambda feed_id: None)
            patched = cp1.update("mast1", FeedPatch.model_validate({"engine": {"method": "raw"}}))
        assert wait_until(lambda: cp2.get("mast1") == patched, 10.0)
        with monkeypatch.context() as lost:  # nor that of a deletion
            lost.setattr(cp1, "_announce", lambda feed_id: None)
            cp1.delete("mast1")
        assert wait_until(lambda: cp2.list() == [], 10.0)


@pytest.mark.parametrize("change", ["update", "delete"])
def test_a_change_made_while_another_control_plane_was_down_survives_both_restarts(
    tmp_path: Path, change: str
) -> None:
    """cp1 changes a feed while cp2 is down, then restarts before cp2 comes back. The
    versions were not saved: every definition of a state file came back as version 0, so
    the older definition of cp2's file was as likely to win as cp1's newer one, and a
    deletion was forgotten, so cp2 made the feed again. They are saved beside the state
    file now."""
    from service.cluster.control import file_version
    from service.feeds.models import FeedPatch, apply_patch
    from service.feeds.store import JsonFileStore
    from tests.fixtures import wait_until

    spec = FeedSpec.model_validate({"id": "mast1", "engine": {"method": "combi-per"}})
    other = FeedSpec.model_validate({"id": "mast2", "engine": {"method": "combi-per"}})
    store1, store2 = tmp_path / "cp1.json", tmp_path / "cp2.json"
    router, (second, _) = _router_and_sessions("client")
    with router, second:
        with (
            ClusterFeedService(router, JsonFileStore(store1), predefined=[spec, other]),
            ClusterFeedService(second, JsonFileStore(store2)) as cp2,
        ):
            assert wait_until(lambda: len(cp2.list()) == 2, 10.0)
        # cp2 is down; cp1 changes mast1 and goes down too
        with ClusterFeedService(router, JsonFileStore(store1)) as cp1:
            if change == "update":
                # a change whose definition's digest is below the old one's: by the digests
                # alone, the older definition wins (one of 300 candidates: the digests change
                # with every new setting a definition carries)
                patch = next(
                    p
                    for n in range(100, 400)
                    if file_version(
                        apply_patch(
                            spec,
                            p := FeedPatch.model_validate(
                                {"engine": {"tracker": {"max_corners": n}}}
                            ),
                        )
                    )
                    < file_version(spec)
                )
                expected: list[FeedSpec] = [cp1.update("mast1", patch), other]
            else:
                cp1.delete("mast1")
                expected = [other]
        # both come back, cp2 first with its older state file
        with (
            ClusterFeedService(second, JsonFileStore(store2)) as cp2,
            ClusterFeedService(router, JsonFileStore(store1)) as cp1,
        ):
            for cp in (cp1, cp2):

                def ids(cp: ClusterFeedService = cp) -> list[FeedSpec]:
                    return sorted(cp.list(), key=lambda s: s.id)

                assert wait_until(lambda: ids() == expected, 10.0), ids()
