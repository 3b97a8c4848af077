"""The state cache (a replicated storage of registration states) and the registry over
real zenoh sessions on loopback."""

from __future__ import annotations

import time

from service.cluster.registry import RegistryServer, read_registry
from service.cluster.statestore import FeedState, StateCache, publish_state
from service.feeds.models import FeedSpec
from service.transport import Transport
from tests.fixtures import wait_until


def test_state_round_trip() -> None:
    state = FeedState("cam1", "w1", 12.5, 3, {"version": 1, "attrs": {"x": [1, 2]}}, "handover")
    assert FeedState.from_bytes(state.to_bytes()) == state


def test_state_payload_header_is_read_alone_and_earlier_payloads_still_read() -> None:
    import json
    import zlib

    from service.cluster.statestore import _peek

    state = FeedState("cam1", "w1", 12.5, 3, {"version": 1, "attrs": {"x": [1, 2]}}, "handover")
    head, _, engine = state.to_bytes().partition(b"\n")
    assert json.loads(engine) == state.engine
    # every cache reads each put's header only: a broken engine part does not stop it
    assert _peek(head + b"\n{broken") == ("cam1", 12.5)
    assert _peek(b"not a state") is None
    earlier = zlib.compress(json.dumps({**json.loads(head), "engine": state.engine}).encode())
    assert FeedState.from_bytes(earlier) == state
    assert _peek(earlier) == ("cam1", 12.5)


def test_cache_keeps_the_newest_state_and_answers_queries(
    service_transport: Transport, client_transport: Transport
) -> None:
    holder = StateCache(service_transport)  # e.g. a control plane
    try:
        assert wait_until(lambda: _delivered(client_transport, holder), timeout_s=10.0)
        now = time.time()
        publish_state(client_transport, FeedState("cam1", "w1", now + 1, 1, {"a": 1}))
        publish_state(client_transport, FeedState("cam1", "w1", now, 0, {"a": 0}))  # older
        assert wait_until(lambda: (s := holder.latest("cam1")) is not None and s.seq == 1)
        # a process that was not listening finds it by a query
        asker = StateCache(client_transport)
        try:
            fetched = asker.fetch("cam1")
            assert fetched is not None and fetched.engine == {"a": 1}
            assert asker.fetch("nothing") is None
        finally:
            asker.close()
    finally:
        holder.close()


def _delivered(t: Transport, cache: StateCache) -> bool:
    publish_state(t, FeedState("probe", "w0", time.time(), 0, {}))
    time.sleep(0.05)
    return cache.latest("probe") is not None


def test_registry_query(service_transport: Transport, client_transport: Transport) -> None:
    specs = [FeedSpec(id="a"), FeedSpec(id="b", input_key="cams/b/jpeg")]
    server = RegistryServer(service_transport, lambda: specs)
    try:
        assert wait_until(lambda: read_registry(client_transport) is not None, timeout_s=10.0)
        got = read_registry(client_transport)
        assert got == {"a": specs[0], "b": specs[1]}
    finally:
        server.close()
    assert read_registry(client_transport, timeout=0.5) is None
