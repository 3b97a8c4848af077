"""What an owner puts of its feed's registration state, over real zenoh sessions on
loopback (a control plane, a worker, frames): each image of the state once, when it first
appears, not every second with the rest."""

from __future__ import annotations

import threading
from contextlib import closing

import pytest

from service.cluster import keys, statestore
from service.cluster.control import ClusterFeedService
from service.cluster.statestore import FeedState, StateCache
from service.cluster.worker import ClusterWorker
from service.feeds.models import FeedSpec
from service.feeds.store import MemoryStore
from service.sim import SyntheticClip
from service.transport import Message, Transport
from tests.fixtures import FeedClient, wait_until


def test_an_owner_puts_each_image_of_its_states_once(
    service_transport: Transport,
    client_transport: Transport,
    small_clip: SyntheticClip,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """And a cache keeps only the images of the newest state (every state names a new
    previous frame: held for 30 s, those were 5.6 MB a feed at 720p)."""
    monkeypatch.setattr(statestore, "SUPERSEDED_S", 0.0)
    spec = FeedSpec.model_validate({"id": "mast1"})
    lock = threading.Lock()
    blob_puts: list[tuple[str, int]] = []  # (digest, bytes)
    states: list[FeedState] = []

    def on_blob(msg: Message) -> None:
        with lock:
            blob_puts.append((msg.key.rsplit("/", 1)[-1], len(msg.payload)))

    def on_state(msg: Message) -> None:
        with lock:
            states.append(FeedState.from_bytes(msg.payload))

    # seen in the owner's own session (delivered there directly): a put to another
    # process may be dropped on a busy machine (its QoS is DROP), which is not what this
    # test is about (a CI run missed one blob of a state)
    client_transport.subscribe(f"{keys.STATE}/*/blob/*", on_blob)
    client_transport.subscribe(f"{keys.STATE}/*", on_state)
    with (
        ClusterFeedService(service_transport, MemoryStore([spec])),
        closing(StateCache(service_transport)) as observer,
        ClusterWorker(client_transport, "w0", state_period_s=0.1) as worker,
    ):
        assert wait_until(lambda: worker.owned() == [spec.id], 20.0)
        client = FeedClient(client_transport, spec, watch_frames=False)
        client.connect(small_clip.frame(0), frames=False)
        for i in range(1, 60):
            client.step(small_clip.frame(i), i)
            if len(states) >= 6:
                break
        assert wait_until(lambda: len(states) >= 6, 20.0)
        assert wait_until(
            lambda: (
                observer.blobs_held(spec.id) == set(getattr(observer.latest(spec.id), "blobs", ()))
            )
        )
    with lock:
        named = [set(s.blobs) for s in states]
        puts = list(blob_puts)
    assert all(named), "every state names its images"
    put_digests = [d for d, _ in puts]
    # every image a state names was put (before it), and each once
    assert set().union(*named) <= set(put_digests)
    assert len(put_digests) == len(set(put_digests)), puts
    # the reference images stay the same from state to state: only the previous frame moves
    kept = set.intersection(*named)
    assert len(kept) >= 2
    whole = sum(len(s.to_bytes()) for s in states) + sum(n for _, n in puts)
    every_time = sum(
        len(s.to_bytes()) + sum(dict(puts)[d] for d in s.blobs if d in dict(puts)) for s in states
    )
    print(f"{len(states)} states: {whole} B put, {every_time} B with their images each time")
    assert whole < 0.6 * every_time
