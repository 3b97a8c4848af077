"""The feed worker by its parts: meta as a pure function, the snapshot store, the fault
counters, and one FeedWorker on a real loopback zenoh session without a FeedManager."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from functools import partial

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from service.engine import EngineConfig, FrameResult, LockState, Method, Stabilizer
from service.feeds.faults import FeedFaults
from service.feeds.meta import build_meta, correction_px
from service.feeds.models import FeedSpec
from service.feeds.snapshot import Snapshots
from service.feeds.worker import Engine, FeedWorker
from service.sim.synthetic import SyntheticClip
from service.transport import Message, Transport
from service.transport.wire import FrameEncoding, decode_frame, encode_frame
from tests.fixtures import FeedClient, HeldStabilizer, WrappedEngine, wait_until


def _result(index: int = 3, lock: LockState = LockState.LOCKED) -> FrameResult:
    warp = np.array([[1.0, 0.0, 2.0], [0.0, 1.0, -1.0], [0.0, 0.0, 1.0]])
    return FrameResult(
        index=index,
        warp=warp,
        corners=np.tile([2.0, -1.0], (4, 1)),
        lock=lock,
        short_tracked=150,
        short_inliers=140,
        reg_tracked=100,
        reg_inliers=90,
        registration_ok=True,
    )


def _message(payload: bytes, received: float = 1000.5) -> Message:
    return Message("k", payload, "image/jpeg", None, received, time.perf_counter())


# ------------------------------------------------------------------------------ meta
def test_meta_is_a_pure_function_of_result_frame_and_message() -> None:
    image = np.full((24, 32, 3), 90, np.uint8)
    enc = encode_frame(image, FrameEncoding.JPEG, index=41, ts=999.25)
    frame = decode_frame(enc.payload, enc.encoding, enc.attachment)
    res = _result(index=7)
    inputs = {
        "feed": "cam",
        "index": 12,
        "result": res,
        "frame": frame,
        "message": _message(enc.payload),
        "reference_index": 0,
        "engine_ms": 3.5,
        "latency_ms": 5.0,
        "mpvd": 1.25,
    }
    meta = build_meta(**inputs)  # type: ignore[arg-type]
    assert meta.index == 12, "the feed's count of processed frames, not the engine's"
    assert (meta.source_index, meta.source_ts, meta.received_ts) == (41, 999.25, 1000.5)
    assert (meta.width, meta.height, meta.lock) == (32, 24, "locked")
    assert (meta.short_tracked, meta.short_inliers, meta.reg_tracked, meta.reg_inliers) == (
        150,
        140,
        100,
        90,
    )
    assert meta.registration_ok and not meta.reference_reset
    assert meta.warp == res.warp.tolist() and meta.corners == res.corners.tolist()
    assert meta.correction_px == pytest.approx(np.hypot(2.0, 1.0)) == correction_px(res)
    again = build_meta(**inputs)  # type: ignore[arg-type]
    assert again == meta


# ------------------------------------------------------------------------- snapshots
def test_snapshots_render_pending_output_once_and_on_request() -> None:
    calls: list[int] = []
    out = np.full((16, 16, 3), 200, np.uint8)

    def render(image: NDArray[np.uint8], res: FrameResult) -> FrameResult:
        calls.append(res.index)
        return FrameResult(res.index, res.warp, res.corners, res.lock, output=out)

    snaps = Snapshots(render)
    assert snaps.jpeg() is None and snaps.jpeg("raw") is None and snaps.version == 0
    raw = np.zeros((16, 16, 3), np.uint8)
    assert snaps.update(raw_image=raw, pending=(raw, _result(index=5))) == 1
    assert calls == []  # nothing rendered until somebody asks
    first = snaps.jpeg()
    assert first is not None and snaps.jpeg() is first and calls == [5]
    assert decode_frame(first, "image/jpeg").image.mean() > 150
    assert snaps.jpeg("raw") is not None
    snaps.update(stab_jpeg=b"\xff\xd8given", raw_jpeg=b"\xff\xd8raw")
    assert snaps.jpeg() == b"\xff\xd8given" and snaps.jpeg("raw") == b"\xff\xd8raw"
    assert calls == [5]


def test_snapshot_waiters_wake_on_update_and_on_close() -> None:
    snaps = Snapshots()
    woke: list[int] = []
    t = threading.Thread(target=lambda: woke.append(snaps.wait(0, timeout=30.0)))
    t.start()
    snaps.update(stab_jpeg=b"x")
    t.join(10)
    assert woke == [1]
    assert snaps.wait(1, timeout=0.01) == 1  # nothing new: returns at the bound
    t = threading.Thread(target=lambda: woke.append(snaps.wait(1, timeout=30.0)))
    t.start()
    snaps.close()
    t.join(10)
    assert not t.is_alive() and woke[-1] == 1


# ---------------------------------------------------------------------------- faults
def test_faults_count_by_kind_and_remember_the_last() -> None:
    faults = FeedFaults("cam")
    faults.error("engine_errors", "engine error: boom")
    faults.error("engine_errors", "engine error: again")
    faults.error("publish_errors", "publish failed")
    faults.size_changed((320, 180), (640, 360))
    assert faults.counters.as_dict() == {
        "input_size_changes": 1,
        "engine_errors": 2,
        "publish_errors": 1,
        "encode_errors": 0,
        "ingest_errors": 0,
        "stage_crashes": 0,
        "stage_restarts": 0,
    }
    assert faults.last_error == "publish failed"
    faults.rejected("empty: empty payload")
    assert faults.last_error == "empty: empty payload"


# ---------------------------------------------------------------------------- worker
@pytest.fixture()
def frames(small_clip: SyntheticClip) -> list[NDArray[np.uint8]]:
    return [small_clip.frame(i) for i in range(12)]


@pytest.fixture()
def worker(service_transport: Transport) -> Iterator[FeedWorker]:
    w = FeedWorker(FeedSpec(id="unit"), service_transport)
    w.start()
    yield w
    w.stop()


def test_worker_processes_frames_and_applies_control(
    worker: FeedWorker, client_transport: Transport, frames: list[NDArray[np.uint8]]
) -> None:
    assert worker.alive
    client = FeedClient(client_transport, worker.spec)
    client.connect(frames[0], 0)
    for i in range(1, 6):
        meta = client.step(frames[i], i)
        assert meta.lock == "locked" and meta.source_index == i
    worker.reset_reference()
    meta = client.step(frames[6], 6)
    assert meta.reference_reset and meta.reference_index is not None
    worker.update(worker.spec.model_copy(update={"engine": EngineConfig(method=Method.RAW)}))
    meta = client.step(frames[7], 7)
    assert meta.lock == "coasting" and np.allclose(meta.warp, np.eye(3))
    stats = worker.stats()
    assert stats.frames_processed == len(client.metas)
    assert stats.counters["engine_errors"] == 0 and stats.width == 320
    assert worker.snapshot_jpeg() is not None and worker.snapshot_jpeg("raw") is not None
    worker.stop()
    assert not worker.alive


def _meta_client(transport: Transport, worker: FeedWorker, first: NDArray[np.uint8]) -> FeedClient:
    """A client of ``worker``'s feed that reads its meta only (nobody watches the
    frames), connected with ``first``."""
    client = FeedClient(transport, worker.spec, watch_frames=False)
    client.connect(first, 0, frames=False)
    return client


class _FlakyEngine(WrappedEngine):
    """A real Stabilizer that raises on every third frame (a bug in a stage)."""

    def before_process(self) -> None:
        if self.calls % 3 == 0:
            raise RuntimeError("injected engine fault")


def test_an_engine_fault_is_counted_and_the_feed_goes_on(
    service_transport: Transport, client_transport: Transport, frames: list[NDArray[np.uint8]]
) -> None:
    def factory(config: EngineConfig) -> Engine:
        return _FlakyEngine(config)

    worker = FeedWorker(FeedSpec(id="flaky"), service_transport, factory)
    worker.start()
    try:
        client = _meta_client(client_transport, worker, frames[0])
        for i in range(1, 12):
            client.send(frames[i], i)
            wait_until(partial(_handled, worker, i + 1), 10.0)
        assert wait_until(lambda: _errors(worker) >= 3, 10.0)
        assert worker.alive
        assert worker.stats().last_error is not None
        assert "injected engine fault" in (worker.stats().last_error or "")
        assert worker.stats().frames_processed >= 6
    finally:
        worker.stop()


def _tinted(frame: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """``frame`` with a strong colour cast: a grey rendering of it is easy to tell apart."""
    out = frame.astype(np.int16)
    out[..., 0] -= 60
    out[..., 2] += 60
    return np.asarray(np.clip(out, 0, 255), dtype=np.uint8)


def _colourful(image: NDArray[np.uint8]) -> bool:
    return bool(image.ndim == 3 and np.abs(image[..., 2].astype(int) - image[..., 0]).mean() > 40)


def test_unwatched_jpeg_feed_decodes_luma_and_renders_colour_when_asked(
    service_transport: Transport, client_transport: Transport, frames: list[NDArray[np.uint8]]
) -> None:
    """Nobody watches: ingest decodes JPEG inputs as grey (the engine never sees colour),
    yet the snapshot is the colour render. A viewer who subscribes while a grey-decoded
    frame is in the engine gets that frame in colour, and the next ones are decoded in
    colour."""
    engines: list[HeldStabilizer] = []

    def factory(config: EngineConfig) -> Engine:
        engines.append(HeldStabilizer(config))
        return engines[-1]

    tinted = [_tinted(f) for f in frames]
    worker = FeedWorker(FeedSpec(id="luma"), service_transport, factory)
    worker.start()
    try:
        (engine,) = engines
        client = FeedClient(client_transport, worker.spec, watch_frames=False)

        def send(i: int) -> None:
            client.send(tinted[i], i, FrameEncoding.JPEG)

        def meta_of(i: int) -> bool:
            return any(m.source_index == i for m in client.metas)

        client.connect(tinted[0], 0, frames=False, encoding=FrameEncoding.JPEG)
        for i in range(1, 5):  # lock-step by source index: a late probe's meta is no answer
            send(i)
            assert wait_until(partial(meta_of, i), 20.0)
        assert set(engine.ranks) == {2}, "unwatched JPEG frames are decoded as grey"
        local = Stabilizer(worker.spec.engine)
        expected = None
        for meta in sorted(client.metas, key=lambda m: m.index):
            assert meta.source_index is not None
            # the JPEG the client sent (libjpeg encodes the same image to the same bytes)
            jpeg = encode_frame(tinted[meta.source_index], FrameEncoding.JPEG, jpeg_quality=95)
            grey = decode_frame(jpeg.payload, jpeg.encoding, gray=True).image
            res = local.estimate(grey)
            expected = local.render(decode_frame(jpeg.payload, jpeg.encoding).image, res)
        assert expected is not None and expected.output is not None and _colourful(expected.output)
        snapshot = worker.snapshot_jpeg()
        ok, same = cv2.imencode(".jpg", expected.output, [cv2.IMWRITE_JPEG_QUALITY, 85])
        assert ok and snapshot == same.tobytes(), "the colour render of the grey estimate"

        engine.go.clear()  # frame 5 is decoded unwatched, then held in the engine
        send(5)
        assert engine.waiting.wait(20.0) and engine.ranks[-1] == 2
        seen: list[NDArray[np.uint8]] = []

        def on_frame(msg: Message) -> None:
            seen.append(decode_frame(msg.payload, msg.encoding, msg.attachment).image)

        client_transport.subscribe(worker.spec.stabilized_key, on_frame)
        assert wait_until(worker._watched, 20.0)
        engine.go.set()
        assert wait_until(lambda: len(seen) >= 1, 20.0)
        assert all(_colourful(img) for img in seen), "a watched output is in colour"
        assert wait_until(partial(meta_of, 5), 20.0)  # its meta may follow its frame
        send(6)
        assert wait_until(partial(meta_of, 6), 20.0) and engine.ranks[-1] == 3
        assert worker.stats().counters["engine_errors"] == 0
    finally:
        worker.stop()


def _handled(worker: FeedWorker, n: int) -> bool:
    """The worker processed or failed on at least ``n`` frames."""
    return worker.stats().frames_processed + _errors(worker) >= n


def _errors(worker: FeedWorker) -> int:
    return worker.stats().counters["engine_errors"]
