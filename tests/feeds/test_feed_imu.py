"""A feed's IMU input by its parts (service/feeds/imu.py): counting on the zenoh side
(rejections, sequence gaps, the bounded queue), the hand-over to a real engine on its own
thread (duplicated, reordered and late samples surfaced from the engine's buffer), the
feed-local clock; and a live change of the IMU key."""

from __future__ import annotations

import time

import numpy as np

from service.engine import EngineConfig, Stabilizer
from service.feeds.imu import MAX_QUEUED_BATCHES, FeedImu, InertialEngine
from service.feeds.models import FeedSpec
from service.feeds.worker import FeedWorker
from service.transport import Channel, Message, Publisher, Transport
from service.transport.imu_wire import IMU_ENCODING, encode_imu
from tests.fixtures import wait_until, warm_up

EPOCH = 1765620000.0


def _msg(t: np.ndarray, seq: int | None = None, t0: float = EPOCH) -> Message:
    enc = encode_imu(t, np.full((t.size, 3), 0.01), seq=seq, t0=t0)
    return Message("k", enc.payload, enc.encoding, enc.attachment, time.time(), 0.0)


def test_rejections_and_sequence_are_counted_on_the_zenoh_side() -> None:
    imu = FeedImu("unit")
    assert not imu.active
    imu.on_message(Message("k", b"\x00" * 7, IMU_ENCODING, b'{"v": 2}', 0.0, 0.0))
    imu.on_message(Message("k", b"", IMU_ENCODING, None, 0.0, 0.0))
    assert imu.active
    # 2 and 3 skipped (a gap of 2), then 2 late (out of order), then a restart at 0
    for seq in (0, 1, 4, 2, 5, 100, 0, 1):
        imu.on_message(_msg(np.arange(4) / 400.0 + seq, seq=seq))
    c = imu.counters()
    assert c["imu_batches_received"] == 8 and c["imu_samples_received"] == 32
    assert c["imu_batches_rejected"] == 2
    assert c["imu_rejected_bad_version"] == 1 and c["imu_rejected_empty"] == 1
    assert c["imu_seq_gaps"] == 2 + 94 and c["imu_seq_out_of_order"] == 2
    assert imu.last_error is not None and "empty" in imu.last_error


def test_the_queue_is_bounded_and_drops_the_oldest() -> None:
    imu = FeedImu("unit")
    for k in range(MAX_QUEUED_BATCHES + 44):
        imu.on_message(_msg(np.array([k * 0.01]), seq=k))
    assert imu.counters()["imu_batches_overflowed"] == 44
    engine = Stabilizer(EngineConfig())
    assert isinstance(engine, InertialEngine)
    imu.frame_time(EPOCH)
    assert imu.drain(engine) == MAX_QUEUED_BATCHES
    assert imu.drain(engine) == 0
    buf = engine.imu
    assert buf is not None and len(buf) == MAX_QUEUED_BATCHES
    # the oldest 44 were dropped: the buffer starts at batch 44, on the feed-local clock
    assert buf.span is not None and abs(buf.span[0] - (60.0 + 0.44)) < 1e-9


def test_engine_side_drops_are_surfaced_with_their_reasons() -> None:
    imu = FeedImu("unit")
    engine = Stabilizer(EngineConfig())
    t = np.arange(40) / 400.0
    imu.on_message(_msg(t[:20], seq=0))
    imu.on_message(_msg(t[10:20], seq=1))  # duplicates of samples held
    imu.on_message(_msg(t[20:40][::-1], seq=2))  # reversed within the batch: reordered
    imu.on_message(_msg(np.array([t[39] + 30.0 + 0.5]), seq=3))  # 30 s ahead: a jump
    imu.on_message(_msg(t[39] + 0.0025 + np.arange(4) / 400.0, seq=4))
    imu.on_message(_msg(np.array([t[39] + 0.0025 - 20.0]), seq=5))  # 20 s old: late
    assert imu.frame_time(EPOCH) == 60.0
    imu.drain(engine)
    stats = imu.stats("k", engine.imu, 0, 0, None)
    assert stats.samples_received == 20 + 10 + 20 + 1 + 4 + 1
    assert stats.samples_dropped["duplicate"] == 10
    assert stats.samples_dropped["late"] == 1
    assert stats.samples_dropped["absurd_time"] == 1  # the unconfirmed jump
    assert stats.samples_accepted == 44 and stats.seq_gaps == 0 == stats.seq_out_of_order
    assert stats.calibration is None and not stats.in_use


def test_the_feed_clock_keeps_relative_times_exact() -> None:
    imu = FeedImu("unit")
    ts0 = EPOCH + 0.123456789
    assert imu.frame_time(ts0) == ts0 - (EPOCH - 60.0)
    imu.on_message(_msg(np.array([0.0, 1e-5, 2e-5]), t0=ts0))
    engine = Stabilizer(EngineConfig())
    imu.drain(engine)
    buf = engine.imu
    assert buf is not None
    rel = np.asarray(buf.times) - (ts0 - (EPOCH - 60.0))
    assert np.allclose(rel, [0.0, 1e-5, 2e-5], atol=1e-12, rtol=0.0)


def test_a_new_imu_key_is_subscribed_live(
    service_transport: Transport, client_transport: Transport
) -> None:
    worker = FeedWorker(FeedSpec(id="rekey"), service_transport)
    worker.start()
    try:
        old = client_transport.publisher("stillpoint/rekey/imu", Channel.CONTROL)
        new = client_transport.publisher("cams/rekey/gyro", Channel.CONTROL)
        probe = _msg(np.array([1.0]), seq=0)

        def received() -> int:
            imu = worker.stats().imu
            return 0 if imu is None else imu.batches_received

        def put(pub: Publisher) -> None:
            pub.put(probe.payload, encoding=probe.encoding, attachment=probe.attachment)

        warm_up(lambda: put(old), lambda: received() > 0)
        worker.update(worker.spec.model_copy(update={"imu_key": "cams/rekey/gyro"}))
        before = received()
        warm_up(lambda: put(new), lambda: received() > before)
        after = received()
        # one session, one priority: the old key's message would arrive before the new one's
        put(old)
        put(new)
        assert wait_until(lambda: received() >= after + 1)
        assert received() == after + 1, "the old key is no longer subscribed"
        stats = worker.stats()
        assert stats.imu is not None and stats.imu.key == "cams/rekey/gyro"
    finally:
        worker.stop()
