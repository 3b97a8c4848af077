"""Transport on real zenoh sessions: delivery, QoS, latest-wins input."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest
import zenoh

from service.transport import (
    Channel,
    Message,
    Transport,
    TransportCancelled,
    ZenohOptions,
    decode_frame,
    encode_frame,
)
from service.transport.wire import FrameEncoding
from tests.fixtures import free_port, wait_until, warm_up

# Tests that count deliveries publish on a channel that blocks instead of dropping: FRAMES
# and META drop under congestion by contract, which a saturated test machine can cause.
RELIABLE = Channel.CONTROL


def test_frame_round_trip_over_zenoh(
    service_transport: Transport, client_transport: Transport
) -> None:
    sub = service_transport.subscribe_latest("t/cam/raw")
    pub = client_transport.publisher("t/cam/raw", RELIABLE)
    warm_up(lambda: pub.put(b"probe", encoding="text/plain"), lambda: sub.received > 0)
    while sub.take(0.2) is not None:
        pass
    image = np.random.default_rng(0).integers(0, 256, (30, 40, 3), dtype=np.uint8)
    enc = encode_frame(image, FrameEncoding.BGR8, index=5, ts=1.0)
    pub.put(enc.payload, encoding=enc.encoding, attachment=enc.attachment)
    msg = sub.take(10.0)
    assert msg is not None and msg.key == "t/cam/raw"
    frame = decode_frame(msg.payload, msg.encoding, msg.attachment)
    np.testing.assert_array_equal(frame.image, image)
    assert frame.header.index == 5


def test_plain_put_without_encoding_or_attachment(
    service_transport: Transport, client_transport: Transport
) -> None:
    """An existing camera publisher: session.put(key, jpeg_bytes), nothing else."""
    sub = service_transport.subscribe_latest("legacy/cam")
    probe = client_transport.publisher("legacy/cam", Channel.FRAMES)
    warm_up(lambda: probe.put(b"probe", encoding="text/plain"), lambda: sub.received > 0)
    while sub.take(0.2) is not None:
        pass
    jpeg = encode_frame(np.full((16, 16, 3), 90, np.uint8)).payload
    client_transport.session.put("legacy/cam", jpeg)
    msg = sub.take(10.0)
    assert msg is not None and msg.attachment is None and msg.encoding == "zenoh/bytes"
    assert decode_frame(msg.payload, msg.encoding, msg.attachment).image.shape == (16, 16, 3)


def test_slow_consumer_gets_the_newest_and_counts_drops(
    service_transport: Transport, client_transport: Transport
) -> None:
    sub = service_transport.subscribe_latest("t/burst")
    pub = client_transport.publisher("t/burst", RELIABLE)
    warm_up(lambda: pub.put(b"probe", encoding="text/plain"), lambda: sub.received > 0)
    assert sub.take(1.0) is not None
    base_received, base_dropped = sub.received, sub.dropped
    for i in range(20):
        pub.put(str(i).encode(), encoding="text/plain")
    assert wait_until(lambda: sub.received == base_received + 20)
    msg = sub.take(1.0)
    assert msg is not None and msg.payload == b"19"
    assert sub.dropped - base_dropped == 19
    assert sub.take(0.05) is None


def test_channels_have_distinct_priorities(service_transport: Transport) -> None:
    frames = service_transport.publisher("t/a", Channel.FRAMES)
    meta = service_transport.publisher("t/b", Channel.META)
    control = service_transport.publisher("t/c", Channel.CONTROL)
    assert frames._pub.congestion_control == zenoh.CongestionControl.DROP
    assert frames._pub.priority == zenoh.Priority.DATA_LOW
    assert meta._pub.priority == zenoh.Priority.DATA
    assert control._pub.priority == zenoh.Priority.INTERACTIVE_HIGH
    # zenoh numbers priorities from REAL_TIME = 1 (highest) to BACKGROUND = 7
    levels = [int(p._pub.priority) for p in (control, meta, frames)]  # type: ignore[call-overload]
    assert levels == sorted(set(levels))


def test_callback_subscription_and_close(
    service_transport: Transport, client_transport: Transport
) -> None:
    got: list[Message] = []
    done = threading.Event()

    def on_message(msg: Message) -> None:
        if msg.payload == b"probe":
            probes.append(msg)
            return
        got.append(msg)
        if len(got) == 3:
            done.set()

    probes: list[Message] = []
    sub = client_transport.subscribe("t/meta", on_message)
    pub = service_transport.publisher("t/meta", RELIABLE)
    warm_up(lambda: pub.put(b"probe", encoding="text/plain"), lambda: bool(probes))
    for i in range(3):
        pub.put(b'{"i": %d}' % i, encoding="application/json")
    assert done.wait(10.0)
    assert [m.payload for m in got] == [b'{"i": 0}', b'{"i": 1}', b'{"i": 2}']
    sub.close()
    witness: list[Message] = []
    client_transport.subscribe("t/meta", witness.append)
    warm_up(lambda: pub.put(b"late", encoding="text/plain"), lambda: bool(witness))
    assert len(got) == 3  # the closed subscription saw none of the late messages


def test_close_is_idempotent_and_undeclares(port: int) -> None:
    from service.transport.config import loopback_options

    t = Transport(loopback_options(port, listen=True)).open()
    t.subscribe_latest("t/x")
    t.publisher("t/y", Channel.FRAMES)
    t.close()
    t.close()
    assert not t.is_open


def test_client_mode_through_a_router(port: int) -> None:
    """The deployed topology: camera and service are zenoh clients of one router."""

    endpoint = f"tcp/127.0.0.1:{port}"
    with (
        Transport(ZenohOptions(mode="router", listen=(endpoint,))),
        Transport(ZenohOptions(mode="client", connect=(endpoint,))) as service,
        Transport(ZenohOptions(mode="client", connect=(endpoint,))) as camera,
    ):
        sub = service.subscribe_latest("stillpoint/cam/raw")
        pub = camera.publisher("stillpoint/cam/raw", RELIABLE)
        warm_up(lambda: pub.put(b"probe", encoding="text/plain"), lambda: sub.received > 0)
        assert sub.take(1.0) is not None
        enc = encode_frame(np.zeros((16, 16), np.uint8), FrameEncoding.GRAY8, index=1)
        pub.put(enc.payload, encoding=enc.encoding, attachment=enc.attachment)
        assert wait_until(lambda: sub.received >= 2)
        msg = sub.take(5.0)
        assert msg is not None
        assert decode_frame(msg.payload, msg.encoding, msg.attachment).header.index == 1


def test_has_subscribers_follows_the_subscribers(
    service_transport: Transport, client_transport: Transport
) -> None:
    """Renders and encodes are skipped while nobody subscribes to a feed's frames: the
    publisher must say False before any subscriber, True while one exists, False again
    after it is gone (peer to peer, and between two clients of one router)."""

    def check(subscriber_side: Transport, publisher_side: Transport, key: str) -> None:
        pub = publisher_side.publisher(key, Channel.FRAMES)
        assert not pub.has_subscribers
        handle = subscriber_side.subscribe(key, lambda _msg: None)
        assert wait_until(lambda: pub.has_subscribers)
        handle.close()
        assert wait_until(lambda: not pub.has_subscribers)
        pub.close()
        assert not pub.has_subscribers

    check(client_transport, service_transport, "t/watched/peer")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with (
        Transport(ZenohOptions(mode="router", listen=(endpoint,))),
        Transport(ZenohOptions(mode="client", connect=(endpoint,))) as service,
        Transport(ZenohOptions(mode="client", connect=(endpoint,))) as viewer,
    ):
        check(viewer, service, "t/watched/routed")


def test_served_says_whether_a_queryable_answers_a_key(
    service_transport: Transport, client_transport: Transport
) -> None:
    """``served``: zenoh's matching status of a querier, across sessions, for a key that a
    wildcard queryable covers (a feed owner's ``stillpoint/@ctl/<feed>/*``)."""
    from service.transport.cluster import Queryable, served

    key = "stillpoint/@ctl/mast1/alive"
    assert not served(client_transport, key)
    q = Queryable(service_transport, "stillpoint/@ctl/mast1/*", lambda request: [])
    try:
        assert wait_until(lambda: served(client_transport, key), 10.0)
        assert not served(client_transport, "stillpoint/@ctl/mast2/alive")
    finally:
        q.close()
    assert wait_until(lambda: not served(client_transport, key), 10.0)


def _waiting_client(port: int) -> ZenohOptions:
    """A client of a router that is not there (yet), retrying for ever (compose's -1)."""
    return ZenohOptions(
        mode="client", connect=(f"tcp/127.0.0.1:{port}",), listen=(), connect_timeout_ms=-1
    )


def test_open_waiting_for_a_router_ends_on_cancel(port: int) -> None:
    """zenoh.open blocks in native code while it retries; ``cancel`` (a stop signal) must
    still end the wait, promptly and without a session left behind."""
    t0 = time.monotonic()
    t = Transport(_waiting_client(port), cancel=lambda: time.monotonic() - t0 > 0.5)
    with pytest.raises(TransportCancelled):
        t.open()
    assert 0.5 <= time.monotonic() - t0 < 3.0
    assert not t.is_open


def test_open_waits_for_a_router_that_comes_late_and_says_so(
    port: int, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(Transport, "OPEN_NOTICE_S", 0.3)
    endpoint = f"tcp/127.0.0.1:{port}"
    routers: list[Transport] = []

    def late_router() -> None:
        time.sleep(1.5)
        routers.append(Transport(ZenohOptions(mode="router", listen=(endpoint,))).open())

    starter = threading.Thread(target=late_router)
    starter.start()
    try:
        with (
            caplog.at_level(logging.WARNING, logger="service.transport.session"),
            Transport(_waiting_client(port), cancel=lambda: False) as client,
        ):
            assert client.is_open
            client.publisher("t/late", RELIABLE).put(b"x", encoding="text/plain")
        assert any(
            "not open after" in r.getMessage() and endpoint in r.getMessage()
            for r in caplog.records
        )
    finally:
        starter.join()
        for r in routers:
            r.close()
