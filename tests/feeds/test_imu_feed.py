"""The IMU over zenoh, end to end on real loopback sessions: a synthetic rolling-shutter
clip and its IMU published to a feed with a gyro method (the feed uses the gyro, the online
calibration's estimates appear in meta and stats, freezing it through the feed definition
works live), malformed IMU messages are counted by reason while the frames go on, and a
feed that receives no IMU produces exactly what the engine alone produces."""

from __future__ import annotations

import itertools
import json
import math
import struct
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest
from numpy.typing import NDArray

from service.engine import EngineConfig, Method, Stabilizer
from service.engine.config import GyroConfig
from service.feeds.models import FeedSpec
from service.feeds.worker import Engine, EngineFactory, FeedWorker, default_engine_factory
from service.gyro.imu import ImuBatch
from service.media.publish import ImuStream
from service.sim.synthetic import SceneConfig, SyntheticClip
from service.transport import Channel, FrameMeta, Publisher, Transport, encode_frame
from service.transport.imu_wire import IMU_ENCODING, encode_imu
from service.transport.wire import FrameEncoding
from tests.fixtures import FeedClient, HeldStabilizer, camera_of, wait_until, warm_up

N_FRAMES = 36
EXTRA = 3  # frames after freezing
FPS = 25.0


@pytest.fixture(scope="module")
def rs_clip() -> SyntheticClip:
    return SyntheticClip(
        SceneConfig.rolling_shutter(
            width=320, height=240, n_frames=N_FRAMES + EXTRA, fps=FPS, n_cars=2
        )
    )


@pytest.fixture(scope="module")
def rs_frames(rs_clip: SyntheticClip) -> list[NDArray[np.uint8]]:
    return [rs_clip.frame(i) for i in range(N_FRAMES + EXTRA)]


def _spec(clip: SyntheticClip, feed_id: str) -> FeedSpec:
    """A gyro feed from a rough start: the intrinsics known, t_r, t_d, b_g, q_c not."""
    engine = EngineConfig(
        method=Method.COMBI_PER_GYRO,
        camera=camera_of(clip),
        gyro=GyroConfig(calibrate=True, calibrate_every=2),
    )
    return FeedSpec(id=feed_id, engine=engine)


@pytest.fixture()
def gyro_worker(service_transport: Transport, rs_clip: SyntheticClip) -> Iterator[FeedWorker]:
    w = FeedWorker(_spec(rs_clip, "gyro"), service_transport)
    w.start()
    yield w
    w.stop()


def _send(client: FeedClient, image: NDArray[np.uint8], index: int, ts: float) -> FrameMeta:
    before = len(client.metas)
    enc = encode_frame(image, FrameEncoding.BGR8, index=index, ts=ts)
    client.pub.put(enc.payload, encoding=enc.encoding, attachment=enc.attachment)
    if not client.wait_metas(before + 1, 30.0):
        raise AssertionError(f"no meta for frame {index}")
    return client.metas[before]


def _malformed() -> list[tuple[str, bytes, str, bytes | None]]:
    """(expected reason, payload, encoding, attachment) of hostile IMU messages."""
    good = encode_imu(np.array([1.0, 1.0025]), np.zeros((2, 3)))
    nan = struct.pack("<8d", 1.0, math.nan, 0, 0, 1.0025, 0, 0, 0)
    return [
        ("bad_attachment", good.payload, IMU_ENCODING, b"{not json"),
        ("bad_attachment", good.payload, IMU_ENCODING, b"[" * 5000 + b"]" * 5000),
        ("bad_attachment", good.payload, IMU_ENCODING, b'{"v": 1, "count": 1' + b"0" * 99 + b"}"),
        ("bad_count", good.payload, IMU_ENCODING, json.dumps(
            {"v": 1, "fields": "t,gx,gy,gz", "count": 10**9}).encode()),
        ("size_mismatch", good.payload[:-8], IMU_ENCODING, good.attachment),
        ("non_finite", nan, IMU_ENCODING, good.attachment),
        ("unknown_encoding", good.payload, "image/jpeg", good.attachment),
        ("empty", b"", IMU_ENCODING, good.attachment),
        ("bad_version", good.payload, IMU_ENCODING, b'{"v": 7}'),
    ]  # fmt: skip


def _waiting(worker: FeedWorker) -> bool:
    imu = worker.stats().imu
    return imu is not None and imu.waiting


def _received(worker: FeedWorker) -> int:
    imu = worker.stats().imu
    return 0 if imu is None else imu.batches_received


def test_gyro_feed_over_zenoh_uses_the_gyro_and_calibrates(
    gyro_worker: FeedWorker,
    client_transport: Transport,
    rs_clip: SyntheticClip,
    rs_frames: list[NDArray[np.uint8]],
) -> None:
    spec = gyro_worker.spec
    client = FeedClient(client_transport, spec, watch_frames=False)
    imu_pub = client_transport.publisher(spec.resolved_imu_key, Channel.CONTROL)  # lock-step
    hostile = _malformed()
    # warm-up: a malformed probe until the feed counts one (zenoh routes are set up then)
    probe = hostile[-1]
    sent_probes: list[int] = []

    def put_probe() -> None:
        imu_pub.put(probe[1], encoding=probe[2], attachment=probe[3])
        sent_probes.append(1)

    warm_up(put_probe, lambda: gyro_worker.stats().imu is not None)
    probes = len(sent_probes)
    log = rs_clip.imu()
    stream = ImuStream(ImuBatch(log.t, log.gyro, log.accel), None, FPS, 0.05)
    base = float(math.floor(time.time()))
    metas = []
    for i, image in enumerate(rs_frames[:N_FRAMES]):
        stream.send_until(imu_pub, stream.frame_time(i + 1) + stream.lead_s, base)
        if i == 0:  # the first batch makes it an IMU feed: in before frame 0 (no hold yet)
            assert wait_until(lambda: _received(gyro_worker) >= 1)
        if i == N_FRAMES // 2:  # the hostile messages between two frames
            for _, payload, encoding, attachment in hostile:
                imu_pub.put(payload, encoding=encoding, attachment=attachment)
        metas.append(_send(client, image, i, base + rs_clip.frame_time(i)))

    assert [m.source_index for m in metas] == list(range(N_FRAMES)), "no frame lost"
    assert all(m.gyro for m in metas[1:]), "every frame after the first batch uses the gyro"
    assert all(m.calibration is not None for m in metas)
    stats = gyro_worker.stats()
    imu = stats.imu
    assert imu is not None and imu.in_use and imu.key == spec.resolved_imu_key
    assert imu.frames_covered >= N_FRAMES - 1 and imu.frames_uncovered <= 1
    # the samples run ahead of the frames by the publisher's lead, on the frames' clock
    assert imu.lag_s is not None and -0.2 < imu.lag_s < 0.0, imu.lag_s
    # every hostile message counted by its reason; nothing else refused

    def refused() -> int:
        got = gyro_worker.stats().imu
        return 0 if got is None else got.batches_rejected

    wait_until(lambda: refused() >= probes + len(hostile))
    imu = gyro_worker.stats().imu
    assert imu is not None
    expected: dict[str, int] = {"bad_version": probes}
    for reason, *_ in hostile:
        expected[reason] = expected.get(reason, 0) + 1
    assert imu.rejected == expected
    assert imu.batches_rejected == sum(expected.values())
    assert imu.last_error is not None and stats.last_error is None, "frames are not blamed"
    # every good sample reached the engine's buffer, in order, none lost or duplicated
    assert imu.batches_received == stream.seq and imu.seq_gaps == 0 == imu.seq_out_of_order
    assert imu.samples_received == int(np.searchsorted(stream.t, stream.frame_time(N_FRAMES)
                                                        + stream.lead_s))  # fmt: skip
    # (the batches after the last frame wait, queued, for a frame that does not come)
    assert imu.samples_accepted + imu.samples_queued == imu.samples_received
    assert imu.samples_accepted >= int(np.searchsorted(stream.t, stream.frame_time(N_FRAMES - 1)))
    assert sum(imu.samples_dropped.values()) == 0
    assert stats.frames_processed == N_FRAMES and stats.frames_rejected == 0
    assert stats.counters["calibration_deferred"] == 0  # lock-step: never behind
    assert stats.counters["engine_errors"] == 0 and stats.counters["imu_batches_rejected"] > 0
    # the calibration ran and reports finite estimates with uncertainties
    cal = imu.calibration
    assert cal is not None and cal.updates >= 3 and not cal.frozen
    assert metas[-1].calibration is not None and metas[-1].calibration.updates == cal.updates
    sd = cal.std
    for v in (sd.f_px, sd.readout_s, sd.delay_s, *sd.gyro_bias, *sd.rot_deg):
        assert math.isfinite(v) and v > 0.0
    assert abs(cal.f_px - float(rs_clip.calibration.k[0, 0])) < 0.05 * cal.f_px
    assert abs(math.hypot(*cal.cam_from_gyro) - 1.0) < 1e-9
    # the gyro's white noise, measured from the samples the pairs read (the preset's 4e-3)
    assert cal.gyro_noise is not None
    assert cal.gyro_noise == pytest.approx(rs_clip.config.gyro_noise, rel=0.25)

    # freezing through the feed definition (PATCH engine.gyro.freeze) works live
    frozen = spec.engine.model_copy(update={"gyro": spec.engine.gyro.model_copy(
        update={"freeze": True})})  # fmt: skip
    gyro_worker.update(spec.model_copy(update={"engine": frozen}))
    for i in range(N_FRAMES, N_FRAMES + EXTRA):
        stream.send_until(imu_pub, stream.frame_time(i + 1) + stream.lead_s, base)
        meta = _send(client, rs_frames[i], i, base + rs_clip.frame_time(i))
        assert meta.gyro and meta.calibration is not None and meta.calibration.frozen
        assert meta.calibration.updates == cal.updates and not meta.reference_reset
    after = gyro_worker.stats().imu
    assert after is not None and after.calibration is not None and after.calibration.frozen


def test_feed_without_imu_matches_the_engine_alone(
    service_transport: Transport,
    client_transport: Transport,
    small_clip: SyntheticClip,
) -> None:
    """No IMU message: the feed's warps are bit-for-bit those of a Stabilizer that never
    heard of an IMU, and neither meta nor stats mention one."""
    frames = [small_clip.frame(i) for i in range(10)]
    worker = FeedWorker(FeedSpec(id="plain"), service_transport)
    worker.start()
    try:
        client = FeedClient(client_transport, worker.spec, watch_frames=False)
        client.connect(frames[0], 0, frames=False)
        for i in range(1, len(frames)):
            client.step(frames[i], i)
        metas = list(client.metas)
        stats = worker.stats()
    finally:
        worker.stop()
    feed_imu = ("imu_batches", "imu_samples", "imu_rejected", "imu_dropped", "imu_seq")
    assert stats.imu is None and not any(k.startswith(feed_imu) for k in stats.counters)
    assert stats.counters["imu_frames"] == 0 == stats.counters["imu_uncovered"]
    assert not any(m.gyro or m.calibration is not None for m in metas)
    reference = Stabilizer(EngineConfig())
    warm = [m for m in metas if m.source_index == 0]
    expected = [reference.process(frames[0], render=False).warp for _ in warm]
    expected += [reference.process(f, render=False).warp for f in frames[1:]]
    assert len(metas) == len(expected)
    for meta, warp in zip(metas, expected, strict=True):
        assert np.allclose(np.asarray(meta.warp), warp, atol=1e-9, rtol=0.0)


def test_a_corpus_of_mutated_imu_messages_never_stops_the_feed(
    service_transport: Transport, client_transport: Transport, small_clip: SyntheticClip
) -> None:
    """300 mutated IMU messages (bytes flipped in payload and attachment, truncations) on a
    live feed: every one is either accepted or refused with a counted reason, and the feed
    goes on processing frames."""
    worker = FeedWorker(FeedSpec(id="corpus"), service_transport)
    worker.start()
    try:
        client = FeedClient(client_transport, worker.spec, watch_frames=False)
        client.connect(small_clip.frame(0), 0, frames=False)
        pub = client_transport.publisher(worker.spec.resolved_imu_key, Channel.CONTROL)
        rng = np.random.default_rng(11)
        good = encode_imu(1765620000.0 + np.arange(8) / 400.0, rng.normal(0, 0.1, (8, 3)), seq=0)
        sent = 0
        for _ in range(300):
            payload, att = bytearray(good.payload), bytearray(good.attachment)
            for _ in range(int(rng.integers(1, 6))):
                target = payload if rng.random() < 0.5 or not att else att
                if target:
                    target[int(rng.integers(0, len(target)))] = int(rng.integers(0, 256))
            if rng.random() < 0.2:
                payload = payload[: int(rng.integers(0, len(payload) + 1))]
            pub.put(bytes(payload), encoding=good.encoding, attachment=bytes(att))
            sent += 1

        def seen() -> int:
            imu = worker.stats().imu
            return 0 if imu is None else imu.batches_received + imu.batches_rejected

        assert wait_until(lambda: seen() >= sent)
        imu = worker.stats().imu
        assert imu is not None and seen() == sent
        assert imu.batches_rejected > 0 and set(imu.rejected) <= {
            "empty", "bad_attachment", "bad_version", "bad_layout", "bad_count",
            "size_mismatch", "non_finite", "bad_time",
        }  # fmt: skip
        before = len(client.metas)
        for i in range(1, 4):
            meta = client.step(small_clip.frame(i), i)
            assert meta.source_index == i
        assert len(client.metas) == before + 3 and worker.alive
        stats = worker.stats()
        assert stats.counters["engine_errors"] == 0 == stats.counters["stage_crashes"]
    finally:
        worker.stop()


@pytest.mark.parametrize("hold_ms", [0.0, 500.0])
def test_frames_wait_for_late_imu_batches(
    service_transport: Transport,
    client_transport: Transport,
    rs_clip: SyntheticClip,
    rs_frames: list[NDArray[np.uint8]],
    hold_ms: float,
) -> None:
    """IMU batches that arrive after their frame (a batching IMU, another route): with
    ``input.imu_hold_ms`` the frame waits for them (the batch is sent once it is seen
    waiting, without its CPU slot) and uses the gyro; without, it goes on
    with no gyro. When the IMU stops, one frame waits its hold, the next ones do not."""
    from service.feeds.models import InputPolicy

    spec = _spec(rs_clip, f"late{int(hold_ms)}").model_copy(
        update={"input": InputPolicy(imu_hold_ms=hold_ms)}
    )
    from service.feeds.governor import FrameGovernor

    governor = FrameGovernor(1)
    worker = FeedWorker(spec, service_transport, governor=governor)
    worker.start()
    try:
        client = FeedClient(client_transport, spec, watch_frames=False)
        imu_pub = client_transport.publisher(spec.resolved_imu_key, Channel.CONTROL)
        log = rs_clip.imu()
        stream = ImuStream(ImuBatch(log.t, log.gyro, log.accel), None, FPS, 0.0)
        base = float(math.floor(time.time()))
        # a refused probe until the feed counts it (the zenoh routes are set up then),
        # then the first batch, which makes it an IMU feed
        _, payload, encoding, attachment = _malformed()[-1]
        warm_up(
            lambda: imu_pub.put(payload, encoding=encoding, attachment=attachment),
            lambda: worker.stats().imu is not None,
        )
        stream.send_until(imu_pub, stream.frame_time(0), base)
        n = 12
        metas = []
        for i in range(n):
            before = len(client.metas)
            enc = encode_frame(
                rs_frames[i], FrameEncoding.BGR8, index=i, ts=base + rs_clip.frame_time(i)
            )
            client.pub.put(enc.payload, encoding=enc.encoding, attachment=enc.attachment)
            if hold_ms == 0.0:  # the frame's samples come only after it was processed
                assert client.wait_metas(before + 1, 30.0)
                stream.send_until(imu_pub, stream.frame_time(i), base)
            else:  # ... or while it waits for them
                if i >= 3:  # (see below)
                    assert wait_until(lambda: _waiting(worker), 30.0)
                    # a waiting frame gives its CPU slot back: a slot is for the work only
                    token = governor.acquire(0.0)
                    assert token is not None, "the waiting frame holds the only slot"
                    token.release()
                stream.send_until(imu_pub, stream.frame_time(i), base)
                assert client.wait_metas(before + 1, 30.0)
            metas.append(client.metas[before])
        imu = worker.stats().imu
        assert imu is not None
        # the clip's samples start after frame 0: frame 1's make it an IMU feed, whose
        # engine builds its IMU path on frame 2
        later = metas[3:]
        if hold_ms == 0.0:
            assert not any(m.gyro for m in later), "late samples miss their frames"
            assert imu.frames_held == 0
        else:
            assert all(m.gyro for m in later), "every frame waited for its samples"
            assert imu.frames_held >= 1 and imu.hold_timeouts == 0
            # the IMU stops: one frame waits its hold in vain, the next go on at once
            for i in range(n, n + 3):
                before = len(client.metas)
                enc = encode_frame(
                    rs_frames[i], FrameEncoding.BGR8, index=i, ts=base + rs_clip.frame_time(i)
                )
                client.pub.put(enc.payload, encoding=enc.encoding, attachment=enc.attachment)
                assert client.wait_metas(before + 1, 30.0)
            imu = worker.stats().imu
            assert imu is not None and imu.hold_timeouts == 1
        assert worker.stats().counters["imu_holds"] == imu.frames_held
    finally:
        worker.stop()


def test_a_gyro_feed_taken_over_by_another_worker_goes_on_with_its_gyro(
    service_transport: Transport, client_transport: Transport
) -> None:
    """Failover of an IMU feed (the cluster's path: export the registration state on one
    worker, restore it on another before it starts): the second worker continues on the
    first one's feed-local clock, so its samples join the restored buffer (none dropped as
    late or duplicated), every frame is rectified by the gyro, the reference and the
    calibration carry on, and the output does not jump. 2 s of video: past the whole
    second where the second worker's own clock origin would differ from the first one's."""
    n, half = 50, 30
    clip = SyntheticClip(
        SceneConfig.rolling_shutter(width=320, height=240, n_frames=n, fps=FPS, n_cars=2, seed=3)
    )
    spec = _spec(clip, "handover")
    log = clip.imu()
    stream = ImuStream(ImuBatch(log.t, log.gyro, log.accel), None, FPS, 0.05)
    base = float(math.floor(time.time())) + 0.9  # frame 30 (1.2 s) is in the next second
    first = FeedWorker(spec, service_transport)
    first.start()
    client = FeedClient(client_transport, spec, watch_frames=False)
    imu_pub = client_transport.publisher(spec.resolved_imu_key, Channel.CONTROL)
    metas: list[FrameMeta] = []
    try:
        _, payload, encoding, attachment = _malformed()[-1]  # a probe, counted and dropped
        warm_up(
            lambda: imu_pub.put(payload, encoding=encoding, attachment=attachment),
            lambda: first.stats().imu is not None,
        )
        for i in range(half):
            stream.send_until(imu_pub, stream.frame_time(i + 1) + stream.lead_s, base)
            metas.append(_send(client, clip.frame(i), i, base + clip.frame_time(i)))
        state = first.export_engine_state()
        before = first.stats().imu
    finally:
        first.stop()
    assert state is not None, "an IMU feed's registration state exports"
    assert before is not None and before.calibration is not None
    # the first worker's subscriptions gone, the second's known: no frame or batch is lost
    assert wait_until(lambda: not (client.pub.has_subscribers or imu_pub.has_subscribers))
    second = FeedWorker(spec, service_transport)
    assert second.restore_engine_state(json.loads(json.dumps(state)))
    second.start()
    try:
        assert wait_until(lambda: client.pub.has_subscribers and imu_pub.has_subscribers)
        for i in range(half, n):
            stream.send_until(imu_pub, stream.frame_time(i + 1) + stream.lead_s, base)
            metas.append(_send(client, clip.frame(i), i, base + clip.frame_time(i)))
        after = second.stats().imu
    finally:
        second.stop()
    assert [m.source_index for m in metas] == list(range(n))
    taken = metas[half:]
    assert all(m.gyro for m in taken), "the gyro covers every frame after the handover"
    assert not any(m.reference_reset for m in taken)
    assert {m.reference_index for m in taken} == {metas[half - 1].reference_index}
    assert after is not None and after.calibration is not None
    assert after.calibration.updates > before.calibration.updates
    assert sum(after.samples_dropped.values()) == 0, after.samples_dropped
    jump = np.abs(np.asarray(taken[0].corners) - np.asarray(metas[half - 1].corners)).max()
    steps = [
        np.abs(np.asarray(b.corners) - np.asarray(a.corners)).max()
        for a, b in itertools.pairwise(metas[:half])
    ]
    assert jump <= max(steps) + 1.0, (jump, max(steps))


@contextmanager
def _imu_feed(
    spec: FeedSpec,
    service_transport: Transport,
    client_transport: Transport,
    engine_factory: EngineFactory = default_engine_factory,
) -> Iterator[tuple[FeedWorker, FeedClient, Publisher]]:
    """A started worker of ``spec``, a frame client and an IMU publisher, after a refused
    probe has been counted (the zenoh routes are set up then); the worker stops after."""
    worker = FeedWorker(spec, service_transport, engine_factory)
    worker.start()
    try:
        client = FeedClient(client_transport, spec, watch_frames=False)
        imu_pub = client_transport.publisher(spec.resolved_imu_key, Channel.CONTROL)
        _, payload, encoding, attachment = _malformed()[-1]  # a probe, counted and dropped
        warm_up(
            lambda: imu_pub.put(payload, encoding=encoding, attachment=attachment),
            lambda: worker.stats().imu is not None,
        )
        yield worker, client, imu_pub
    finally:
        worker.stop()


@pytest.mark.parametrize("back_s", [3.0, 3600.0, -3600.0])
def test_a_publisher_restarted_on_another_clock_gets_its_gyro_back(
    service_transport: Transport,
    client_transport: Transport,
    rs_clip: SyntheticClip,
    rs_frames: list[NDArray[np.uint8]],
    back_s: float,
) -> None:
    """A publisher that restarts with its clock set back (a recording replayed from its
    own timestamps, a clock corrected by NTP): frames and samples come again on the earlier
    clock. The feed counts the clock reset, forgets the samples of the old clock, and the
    gyro covers the frames again within two frames, on the same reference, with no engine
    error. Without this, samples more than the retention behind the newest one held were
    dropped as late until the new clock caught up (an hour here). A clock set forward
    (``back_s`` < 0) is the buffer's own clock jump: rebased after 50 consistent samples."""
    spec = _spec(rs_clip, f"clockback{int(back_s)}")
    log = rs_clip.imu()
    base = float(math.floor(time.time()))
    n = 14
    metas = []
    with _imu_feed(spec, service_transport, client_transport) as (worker, client, imu_pub):
        for run, start in enumerate((base, base - back_s)):
            stream = ImuStream(ImuBatch(log.t, log.gyro, log.accel), None, FPS, 0.05)
            for i in range(n):
                stream.send_until(imu_pub, stream.frame_time(i + 1) + stream.lead_s, start)
                ts = start + rs_clip.frame_time(i)
                metas.append(_send(client, rs_frames[i], run * n + i, ts))
        stats = worker.stats()
    imu = stats.imu
    first, second = metas[:n], metas[n:]
    assert all(m.gyro for m in first[2:])
    assert all(m.gyro for m in second[2:]), [m.gyro for m in second]
    assert not any(m.reference_reset for m in second)
    assert {m.reference_index for m in second} == {first[-1].reference_index}
    assert imu is not None and imu.clock_resets == 1
    assert stats.counters["engine_errors"] == 0 == stats.counters["stage_crashes"]


def test_an_imu_on_another_clock_than_the_frames_is_named_as_such(
    service_transport: Transport,
    client_transport: Transport,
    rs_clip: SyntheticClip,
    rs_frames: list[NDArray[np.uint8]],
) -> None:
    """Samples stamped an hour before the frames (an IMU on its own clock): no frame can use
    them, and the stats say why (``lag_s``, ``last_error``) instead of only counting
    uncovered frames; the frames go on."""
    log = rs_clip.imu()
    stream = ImuStream(ImuBatch(log.t, log.gyro, log.accel), None, FPS, 0.05)
    base = float(math.floor(time.time()))
    n = 8
    metas = []
    spec = _spec(rs_clip, "otherclock")
    with _imu_feed(spec, service_transport, client_transport) as (worker, client, imu_pub):
        for i in range(n):
            stream.send_until(imu_pub, stream.frame_time(i + 1) + stream.lead_s, base - 3600.0)
            metas.append(_send(client, rs_frames[i], i, base + rs_clip.frame_time(i)))
        stats = worker.stats()
    assert [m.source_index for m in metas] == list(range(n)) and not any(m.gyro for m in metas)
    imu = stats.imu
    assert imu is not None and not imu.in_use and imu.frames_covered == 0
    assert imu.lag_s is not None and abs(imu.lag_s - 3600.0) < 1.0, imu.lag_s
    assert imu.last_error is not None and "not stamped on the frames' clock" in imu.last_error
    said = float(imu.last_error.split(" s ")[0].rsplit(" ", 1)[1])
    assert abs(said - 3600.0) < 1.0 and "behind" in imu.last_error, imu.last_error
    assert stats.last_error is None and stats.counters["engine_errors"] == 0


def test_a_feed_behind_its_input_defers_the_calibration_burst(
    service_transport: Transport, client_transport: Transport, rs_clip: SyntheticClip
) -> None:
    """The feed tells its engine whether a newer frame arrived while the frame it hands
    over waited (``behind``), and the calibration then leaves that burst pair out
    (``counters.calibration_deferred``): frames sent in lock-step are never behind; a
    frame taken while the engine was held, with another arriving after it, is."""
    spec = _spec(rs_clip, "held")
    gyro = spec.engine.gyro.model_copy(update={"calibrate_every": 5})
    spec = spec.model_copy(update={"engine": spec.engine.model_copy(update={"gyro": gyro})})
    engines: list[HeldStabilizer] = []

    def factory(config: EngineConfig) -> Engine:
        engines.append(HeldStabilizer(config))
        return engines[-1]

    with _imu_feed(spec, service_transport, client_transport, factory) as (
        worker,
        client,
        imu_pub,
    ):
        (held,) = engines
        log = rs_clip.imu()
        stream = ImuStream(ImuBatch(log.t, log.gyro, log.accel), None, FPS, 0.05)
        base = float(math.floor(time.time()))

        def put(i: int) -> None:
            stream.send_until(imu_pub, stream.frame_time(i + 1) + stream.lead_s, base)
            enc = encode_frame(
                rs_clip.frame(i), FrameEncoding.BGR8, index=i, ts=base + rs_clip.frame_time(i)
            )
            client.pub.put(enc.payload, encoding=enc.encoding, attachment=enc.attachment)

        for i in range(3):  # lock-step: each frame processed before the next is sent
            put(i)
            assert client.wait_metas(i + 1, 30.0)
        held.go.clear()
        put(3)  # the engine takes frame 3 and is held
        assert held.waiting.wait(30.0)
        put(4)  # ingest takes and prepares frame 4 while the engine is held ...
        assert wait_until(lambda: len(held.ranks) == 5)
        put(5)  # ... and frame 5 arrives after it: frame 4 is handed over behind
        assert wait_until(lambda: worker.stats().frames_received == 6)
        held.go.set()
        assert client.wait_metas(6, 30.0)
        assert [m.source_index for m in client.metas] == list(range(6))
        assert held.behind == [False, False, False, False, True, False]
        stats = worker.stats()
        assert stats.counters["calibration_deferred"] == 1  # pair 4 (not a 5th pair)
        assert stats.imu is not None and stats.imu.calibration is not None
        assert stats.imu.calibration.updates >= 3  # pairs 1, 2, 3 and 5: the burst
