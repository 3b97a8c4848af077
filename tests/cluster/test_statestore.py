"""The state cache (a replicated storage of registration states) and the registry over
real zenoh sessions on loopback."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import replace

import pytest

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
    assert _peek(head + b"\n{broken") == ("cam1", 12.5, frozenset())
    assert _peek(b"not a state") is None
    earlier = zlib.compress(json.dumps({**json.loads(head), "engine": state.engine}).encode())
    assert FeedState.from_bytes(earlier) == state
    assert _peek(earlier) == ("cam1", 12.5, frozenset())


def test_cache_keeps_the_newest_state_and_answers_queries(
    service_transport: Transport, client_transport: Transport
) -> None:
    holder = StateCache(service_transport)  # e.g. a control plane
    try:
        assert wait_until(lambda: _delivered(client_transport, holder), timeout_s=10.0)
        now = time.time()

        def put_both() -> None:
            publish_state(client_transport, FeedState("cam1", "w1", now + 1, 1, {"a": 1}))
            publish_state(client_transport, FeedState("cam1", "w1", now, 0, {"a": 0}))  # older

        assert _put_until(put_both, lambda: getattr(holder.latest("cam1"), "seq", -1) == 1)
        assert holder.latest("cam1").engine == {"a": 1}  # type: ignore[union-attr]
        # a process that was not listening finds it by a query
        asker = StateCache(client_transport)
        try:
            fetched = asker.fetch("cam1", timeout=10.0)
            assert fetched is not None and fetched.engine == {"a": 1}
            assert asker.fetch("nothing") is None
        finally:
            asker.close()
    finally:
        holder.close()


def _put_until(put: Callable[[], None], held: Callable[[], bool], tries: int = 20) -> bool:
    """``put`` until ``held``, waiting a second for each put to arrive."""
    for _ in range(tries):
        put()
        if wait_until(held, timeout_s=1.0):
            return True
    return False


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


def _engine_state() -> dict[str, object]:
    """A real exported engine state (combi-per, 320x180, 12 frames of a windy clip)."""
    from service.engine import EngineConfig, Method, Stabilizer
    from service.sim import SceneConfig, SyntheticClip

    clip = SyntheticClip(SceneConfig.windy(width=320, height=180, n_frames=12, seed=2))
    stab = Stabilizer(EngineConfig(method=Method.COMBI_PER))
    for i in range(12):
        stab.process(clip.frame(i), render=False)
    state = stab.export_state()
    assert state is not None
    return state


def test_a_states_images_travel_apart_and_join_back_bit_for_bit() -> None:
    """A state names its large arrays (the reference images, the previous frame) by
    digest; joined with them it is the exported state again, which the engine restores."""
    from service.cluster.statestore import BLOB_MIN_BYTES, join_blobs, split_blobs
    from service.engine import EngineConfig, Method, Stabilizer

    engine = _engine_state()
    doc, blobs = split_blobs(engine)
    whole, rest = len(json.dumps(engine)), len(json.dumps(doc))
    print(f"state {whole} B: {rest} B without its {len(blobs)} blobs")
    assert len(blobs) >= 2 and all(len(raw) >= BLOB_MIN_BYTES for raw in blobs.values())
    assert rest < whole / 4
    assert join_blobs(doc, blobs) == engine
    with pytest.raises(KeyError):
        join_blobs(doc, dict(list(blobs.items())[1:]))
    restored = Stabilizer(EngineConfig(method=Method.COMBI_PER))
    restored.restore_state(json.loads(json.dumps(join_blobs(doc, blobs))))
    assert restored.export_state() == engine


def test_a_cache_that_joined_late_resolves_a_state_from_the_others(
    service_transport: Transport, client_transport: Transport, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The blobs are put once, when they first appear: a cache that joins later gets the
    states, not those blobs, and asks the caches that kept them. A put whose payload is
    not the blob its key names is ignored; a blob the newest state no longer names goes
    after the grace period."""
    from service.cluster import keys, statestore
    from service.cluster.statestore import publish_blob, split_blobs

    doc, blobs = split_blobs(_engine_state())
    holder = StateCache(service_transport)
    try:
        assert wait_until(lambda: _delivered(client_transport, holder), timeout_s=10.0)
        state = FeedState("cam1", "w1", time.time(), 1, doc, "periodic", tuple(sorted(blobs)))

        def put_all() -> None:  # as the owner does, again every BLOB_REFRESH_S
            for digest, raw in blobs.items():
                publish_blob(client_transport, "cam1", digest, raw)
            publish_state(client_transport, state)

        # the state too, not only its blobs (put first): else the fetch below finds none.
        # Put again until held: zenoh may drop a put on a busy machine (its QoS is DROP),
        # and here no cache of the putting session holds the blobs for the holder to ask
        assert _put_until(
            put_all,
            lambda: (
                all(holder.blob("cam1", d) for d in blobs)
                and getattr(holder.latest("cam1"), "seq", 0) == 1
            ),
        )
        late = StateCache(client_transport)  # saw none of it
        try:
            # long bounds, which only stop a broken test: each query ends at its answers
            fetched = late.fetch("cam1", timeout=10.0)
            assert fetched is not None and fetched.blobs == state.blobs
            assert all(late.blob("cam1", d) is None for d in blobs)
            resolved = late.resolve(fetched, timeout=10.0)  # asks the holder
            assert resolved is not None and resolved.blobs == ()
            assert resolved.engine == holder.resolve(state).engine  # type: ignore[union-attr]
            # the owner's next state names the same blobs: the late cache asks for them
            # at once (while their owner lives), not only when it takes the feed over
            seq = iter(range(2, 1000))
            assert _put_until(
                lambda: publish_state(client_transport, replace(state, seq=next(seq))),
                lambda: all(late.blob("cam1", d) == blobs[d] for d in blobs),
            )
            # a payload that is not the blob its key names is dropped
            digest = state.blobs[0]
            client_transport.session.put(keys.blob_key("cam2", digest), b"garbage")
            probe = FeedState("probe", "w0", time.time(), 1, {})
            assert _put_until(
                lambda: publish_state(client_transport, probe),
                lambda: getattr(holder.latest("probe"), "seq", 0) == 1,
            )
            assert holder.blob("cam2", digest) is None
            # a newer state that names none of them: they go (after a grace, here none)
            monkeypatch.setattr(statestore, "SUPERSEDED_S", 0.0)
            newer = FeedState("cam1", "w1", time.time() + 1, 3, {})
            assert _put_until(
                lambda: publish_state(client_transport, newer),
                lambda: all(holder.blob("cam1", d) is None for d in blobs),
            )
        finally:
            late.close()
    finally:
        holder.close()


def test_a_blob_is_found_in_a_cache_of_the_askers_own_session(
    service_transport: Transport, client_transport: Transport
) -> None:
    """Two caches in one process (two workers, or a worker beside a control plane) share
    its session: a blob the other processes' caches lack (a put dropped under load) is
    still found in the sibling, which got it by local delivery."""
    from service.cluster.statestore import publish_blob, split_blobs

    doc, blobs = split_blobs(_engine_state())
    sibling = StateCache(client_transport)
    try:
        for digest, raw in blobs.items():
            publish_blob(client_transport, "cam3", digest, raw)
        assert wait_until(lambda: all(sibling.blob("cam3", d) == r for d, r in blobs.items()))
        state = FeedState("cam3", "w1", time.time(), 1, doc, "handover", tuple(sorted(blobs)))
        asker = StateCache(client_transport)  # joined after the puts: holds none of them
        remote = StateCache(service_transport)  # the other process: lacks them too
        try:
            assert all(asker.blob("cam3", d) is None for d in blobs)
            assert all(remote.blob("cam3", d) is None for d in blobs)
            resolved = asker.resolve(state, timeout=10.0)  # a long bound: it ends at answers
            assert resolved is not None and resolved.blobs == ()
            assert resolved.engine == sibling.resolve(state).engine  # type: ignore[union-attr]
        finally:
            remote.close()
            asker.close()
    finally:
        sibling.close()
