"""FeedManager on real zenoh sessions with the real engine."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from service.engine import Stabilizer
from service.engine.config import EngineConfig, Method
from service.engine.geometry import Scaling, max_corner_distance
from service.feeds import FeedManager, JsonFileStore
from service.feeds.models import (
    FeedExistsError,
    FeedNotFoundError,
    FeedPatch,
    FeedSpec,
    FeedStats,
    OutputConfig,
)
from service.feeds.worker import Engine
from service.sim.synthetic import SyntheticClip
from service.transport import Transport
from service.transport.wire import FrameEncoding
from tests.fixtures import FeedClient, WrappedEngine, wait_until

RAW = EngineConfig(method=Method.RAW)


@pytest.fixture()
def frames(small_clip: SyntheticClip) -> list[NDArray[np.uint8]]:
    """24 frames (180, 320, 3) uint8 BGR of the shared synthetic clip."""
    return [small_clip.frame(i) for i in range(24)]


@pytest.fixture()
def manager(service_transport: Transport, tmp_path: Path) -> Iterator[FeedManager]:
    with FeedManager(service_transport, JsonFileStore(tmp_path / "state.json")) as mgr:
        yield mgr


def test_frames_in_stabilized_frames_and_meta_out(
    manager: FeedManager, client_transport: Transport, frames: list[NDArray[np.uint8]]
) -> None:
    """The published warps and frames are exactly what the engine computes on the
    frames the feed processed (replayed locally), and the meta is self-consistent."""
    spec = manager.create(FeedSpec(id="cam1", output=OutputConfig(encoding=FrameEncoding.BGR8)))
    client = FeedClient(client_transport, spec)
    client.connect(frames[0], 0)
    for i in range(1, len(frames)):
        client.step(frames[i], i)
    first_watched = min(client.frames)  # warm-up frames before the service saw us: meta only
    assert wait_until(lambda: len(client.frames) >= len(client.metas) - first_watched)

    local = Stabilizer(spec.engine)
    for meta in sorted(client.metas, key=lambda m: m.index):
        assert meta.source_index is not None
        expected = local.process(frames[meta.source_index], render=True)
        np.testing.assert_allclose(np.array(meta.warp), expected.warp, atol=1e-9)
        np.testing.assert_allclose(np.array(meta.corners), expected.corners, atol=1e-6)
        assert meta.lock == expected.lock.value
        assert meta.reg_inliers == expected.reg_inliers
        assert expected.output is not None
        if meta.index >= first_watched:
            np.testing.assert_array_equal(client.frames[meta.index].image, expected.output)
        assert meta.correction_px == pytest.approx(
            float(np.mean(np.linalg.norm(expected.corners, axis=1)))
        )
        assert (meta.width, meta.height, meta.feed) == (320, 180, "cam1")
        assert meta.latency_ms >= meta.engine_ms >= 0
    assert [m.index for m in client.metas] == list(range(len(client.metas)))
    assert client.metas[-1].source_index == len(frames) - 1
    assert client.metas[-1].mpvd is not None

    stats = manager.stats("cam1")
    assert stats.frames_processed == len(client.metas)
    assert stats.frames_rejected == 0
    assert stats.frames_received == stats.frames_processed + stats.frames_dropped
    assert (stats.width, stats.height) == (320, 180)
    assert stats.latency_ms_p50 is not None and stats.fps > 0
    assert stats.fd is not None and stats.mpvd is not None
    assert manager.frame_version("cam1") == len(client.metas)
    history = manager.history("cam1")
    assert [h["index"] for h in history] == list(range(len(client.metas)))


def test_snapshots_are_lazy_jpeg(
    manager: FeedManager, client_transport: Transport, frames: list[NDArray[np.uint8]]
) -> None:
    spec = manager.create(FeedSpec(id="snap", engine=RAW))
    assert manager.snapshot_jpeg("snap") is None
    client = FeedClient(client_transport, spec)
    client.connect(frames[3], 3)
    for which in ("stabilized", "raw"):  # Literal members
        jpeg = manager.snapshot_jpeg("snap", which)
        assert jpeg is not None and jpeg[:2] == b"\xff\xd8"
        image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert image is not None
        assert image.shape == (180, 320, 3)
        assert np.abs(image.astype(int) - frames[3]).mean() < 6  # RAW: output = input


def test_unwatched_feed_renders_its_snapshot_on_request(
    manager: FeedManager, client_transport: Transport, frames: list[NDArray[np.uint8]]
) -> None:
    """Nobody subscribes to the frames: the service skips render + encode, yet the
    stabilized snapshot is the rendered newest frame."""
    spec = manager.create(FeedSpec(id="quiet", output=OutputConfig(encoding=FrameEncoding.BGR8)))
    client = FeedClient(client_transport, spec, watch_frames=False)
    client.connect(frames[0], 0, frames=False)
    for i in range(1, 6):
        client.step(frames[i], i)
    local = Stabilizer(spec.engine)
    expected = None
    for meta in sorted(client.metas, key=lambda m: m.index):
        assert meta.source_index is not None
        expected = local.process(frames[meta.source_index], render=True)
    assert expected is not None and expected.output is not None
    jpeg = manager.snapshot_jpeg("quiet")
    ok, same = cv2.imencode(".jpg", expected.output, [cv2.IMWRITE_JPEG_QUALITY, 85])
    assert ok and jpeg == same.tobytes()  # exactly the JPEG of the newest render
    assert manager.snapshot_jpeg("quiet") is jpeg  # encoded once, then cached


def test_bad_frames_mid_stream_are_rejected_and_the_feed_goes_on(
    manager: FeedManager, client_transport: Transport, frames: list[NDArray[np.uint8]]
) -> None:
    spec = manager.create(FeedSpec(id="bad", engine=RAW))
    client = FeedClient(client_transport, spec)
    client.connect(frames[0], 0)
    good_jpeg = cv2.imencode(".jpg", frames[1])[1].tobytes()
    bad = [
        (good_jpeg[: len(good_jpeg) // 2], "image/jpeg", None),  # truncated
        (b"\x00garbage" * 100, "image/jpeg", None),  # not a JPEG
        (b"\x00" * 10, "video/raw;bgr8", b'{"width": 320, "height": 180}'),  # size mismatch
        (b"\x00" * 10, "video/raw;gray8", b'{"width": 0, "height": 180}'),  # zero dimension
        (b"\x00" * 10, "video/raw;gray8", b'{"width": 99999, "height": 9}'),  # huge dimension
        (good_jpeg, "image/png", None),  # unknown encoding
        (b"", "image/jpeg", None),  # empty
    ]
    for i, (payload, encoding, attachment) in enumerate(bad):
        client.put_raw(payload, encoding, attachment)
        # wait for the rejection: a good frame sent at once would replace the bad one
        n = i + 1
        assert wait_until(lambda: manager.stats("bad").frames_rejected == n)  # noqa: B023
        client.step(frames[i + 1], i + 1)  # a good frame after each bad one still flows
    stats = manager.stats("bad")
    assert stats.frames_processed == len(client.metas)
    for reason in ("truncated_jpeg", "not_jpeg", "size_mismatch", "unknown_encoding", "empty"):
        assert stats.counters[f"rejected_{reason}"] == 1, reason
    assert stats.counters["rejected_bad_dimensions"] == 2
    assert stats.last_error is not None
    assert stats.counters["engine_errors"] == 0


def test_frame_size_change_mid_stream(
    manager: FeedManager, client_transport: Transport, frames: list[NDArray[np.uint8]]
) -> None:
    """One frame of another size is refused; a size that persists for
    ``input.size_change_frames`` consecutive frames becomes the new reference, visibly."""
    spec = manager.create(FeedSpec(id="resize", input={"size_change_frames": 3}))
    client = FeedClient(client_transport, spec)
    client.connect(frames[0], 0)
    client.step(frames[1], 1)

    def small(i: int) -> NDArray[np.uint8]:
        return np.asarray(cv2.resize(frames[i], (160, 96)), dtype=np.uint8)

    before = len(client.metas)
    client.send(small(2), 2)  # a lone odd frame: rejected
    assert wait_until(lambda: manager.stats("resize").frames_rejected == 1)
    meta = client.step(frames[3], 3)  # the old size again: the streak is broken
    assert (meta.width, meta.height) == (frames[3].shape[1], frames[3].shape[0])
    for i, rejected in ((4, 2), (5, 3)):  # one at a time: the input is latest-wins
        client.send(small(i), i)
        assert wait_until(lambda n=rejected: manager.stats("resize").frames_rejected == n)  # type: ignore[misc]
    meta = client.step(small(6), 6)  # third consecutive frame of the new size: accepted
    assert (meta.width, meta.height) == (160, 96)
    assert meta.reference_reset
    assert meta.reference_index is not None
    meta = client.step(small(7), 7)
    assert (meta.width, meta.height) == (160, 96) and not meta.reference_reset
    assert len(client.metas) == before + 3
    stats = manager.stats("resize")
    assert stats.counters["rejected_size_change"] == 3
    assert stats.counters["input_size_changes"] == 1
    assert stats.counters["size_changes"] == 1
    assert stats.reference_resets == 1
    assert (stats.width, stats.height) == (160, 96)


def test_the_same_view_at_another_resolution_keeps_the_reference(
    manager: FeedManager, client_transport: Transport, small_clip: SyntheticClip
) -> None:
    """The camera switches from 320x180 to 640x360 (its frames scaled up, as its scaler
    would): with a processing width of 256 both are the same 256x144 processing image,
    so the feed keeps its reference (no reset, frame 0 stays the reference) and the warp
    of the new size is the truth at that size (``S H S^-1``, within 0.2 px at the
    corners)."""
    spec = manager.create(
        FeedSpec(
            id="rescaled",
            input={"size_change_frames": 2},
            engine={"tracker": {"proc_width": 256}},
        )
    )
    client = FeedClient(client_transport, spec)
    frames = [small_clip.frame(i) for i in range(12)]
    client.connect(frames[0], 0)
    for i in range(1, 6):
        client.step(frames[i], i)

    def big(i: int) -> NDArray[np.uint8]:
        return np.asarray(cv2.resize(frames[i], (640, 360)), dtype=np.uint8)

    client.send(big(6), 6)  # the first of the new size: rejected, the streak starts
    assert wait_until(lambda: manager.stats("rescaled").frames_rejected == 1)
    s = Scaling((320, 180), (640, 360)).a
    for i in range(7, 12):
        meta = client.step(big(i), i)
        assert (meta.width, meta.height) == (640, 360)
        assert not meta.reference_reset and meta.reference_index == 0
        true = s @ small_clip.homography(i) @ np.linalg.inv(s)
        got = np.asarray(meta.warp)
        assert max_corner_distance(got, true / true[2, 2], 640, 360) < 0.2
    stats = manager.stats("rescaled")
    assert stats.reference_resets == 0
    assert stats.counters["input_size_changes"] == 1
    assert stats.counters["size_changes"] == 1
    assert (stats.width, stats.height) == (640, 360)


class _GatedEngine(WrappedEngine):
    """The real Stabilizer, held at a gate: while the gate is closed the feed falls behind
    its input by as many frames as the test sends (no dependence on machine speed)."""

    def __init__(self, config: EngineConfig, gate: threading.Event) -> None:
        super().__init__(config)
        self._gate = gate

    def before_process(self) -> None:
        self._gate.wait(30.0)  # the bound only keeps a broken test from hanging


def test_latest_frame_wins_counts_every_drop(
    service_transport: Transport, client_transport: Transport, frames: list[NDArray[np.uint8]]
) -> None:
    gate = threading.Event()
    gate.set()

    def factory(config: EngineConfig) -> Engine:
        return _GatedEngine(config, gate)

    with FeedManager(service_transport, engine_factory=factory) as mgr:
        spec = mgr.create(FeedSpec(id="slow", engine=RAW))
        client = FeedClient(client_transport, spec)
        client.connect(frames[0], 0)
        gate.clear()
        client.send(frames[1], 999)  # the engine takes this one and waits at the gate
        burst = 40
        received = mgr.stats("slow").frames_received
        for i in range(burst):
            client.send(frames[i % len(frames)], 1000 + i)
        assert wait_until(lambda: mgr.stats("slow").frames_received >= received + burst)
        gate.set()
        last = 1000 + burst - 1
        assert wait_until(lambda: any(m.source_index == last for m in client.metas))
        # every received frame is processed, dropped as stale, or rejected
        assert wait_until(lambda: _settled(mgr.stats("slow")))
        stats = mgr.stats("slow")
        assert stats.frames_dropped >= burst - 2  # at most one waits in the mailbox / hand-off
        assert client.metas[-1].source_index == last  # ... and it ended on the newest


def _settled(stats: FeedStats) -> bool:
    done = stats.frames_processed + stats.frames_dropped + stats.frames_rejected
    return done == stats.frames_received


def test_runtime_method_change_and_reset_reference(
    manager: FeedManager, client_transport: Transport, frames: list[NDArray[np.uint8]]
) -> None:
    spec = manager.create(FeedSpec(id="live", engine=RAW))
    client = FeedClient(client_transport, spec)
    client.connect(frames[0], 0)
    meta = client.step(frames[1], 1)
    assert np.allclose(meta.warp, np.eye(3)) and meta.reg_tracked == 0

    new = manager.update("live", FeedPatch(engine={"method": "combi-per"}))
    assert new.engine.method is Method.COMBI_PER
    assert manager.get("live").engine.method is Method.COMBI_PER
    metas = [client.step(frames[i], i) for i in range(2, 8)]
    assert metas[0].reference_reset  # a method change restarts the reference
    assert metas[-1].registration_ok and metas[-1].reg_inliers > 0
    assert not np.allclose(metas[-1].warp, np.eye(3), atol=1e-3)  # the clip moves

    manager.reset_reference("live")
    meta = client.step(frames[8], 8)
    assert meta.reference_reset and np.allclose(meta.warp, np.eye(3))
    assert manager.stats("live").reference_resets >= 1

    with pytest.raises(Exception, match="method"):
        manager.update("live", FeedPatch(engine={"method": "warp-drive"}))
    assert manager.get("live").engine.method is Method.COMBI_PER  # unchanged


def test_input_key_change_resubscribes(
    manager: FeedManager, client_transport: Transport, frames: list[NDArray[np.uint8]]
) -> None:
    spec = manager.create(FeedSpec(id="moved", engine=RAW))
    old = FeedClient(client_transport, spec)
    old.connect(frames[0], 0)
    new_spec = manager.update("moved", FeedPatch(input_key="cams/moved/jpeg"))
    moved = FeedClient(client_transport, new_spec)
    moved.connect(frames[1], 1)
    assert moved.metas[0].source_index == 1
    count = len(moved.metas)
    old.send(frames[2], 2)  # the old key is no longer read
    moved.step(frames[3], 3)
    assert moved.metas[-1].source_index == 3
    assert all(m.source_index != 2 for m in moved.metas[count:])
    assert manager.stats("moved").frames_received >= 2


def test_crud_errors(manager: FeedManager) -> None:
    manager.create(FeedSpec(id="a", engine=RAW))
    assert manager.workers_alive() == {"a": True}
    with pytest.raises(FeedExistsError):
        manager.create(FeedSpec(id="a"))
    with pytest.raises(FeedExistsError, match="output prefix"):
        manager.create(FeedSpec(id="b", output_prefix="stillpoint/a"))
    for call in (
        lambda: manager.get("nope"),
        lambda: manager.stats("nope"),
        lambda: manager.delete("nope"),
        lambda: manager.update("nope", FeedPatch()),
        lambda: manager.reset_reference("nope"),
        lambda: manager.snapshot_jpeg("nope"),
    ):
        with pytest.raises(FeedNotFoundError):
            call()
    manager.delete("a")
    assert manager.list() == [] and manager.workers_alive() == {}


def test_persistence_round_trip_across_restart(
    service_transport: Transport,
    client_transport: Transport,
    tmp_path: Path,
    frames: list[NDArray[np.uint8]],
) -> None:
    store = JsonFileStore(tmp_path / "state.json")
    with FeedManager(service_transport, store) as mgr:
        mgr.create(FeedSpec(id="keep", engine=RAW))
        mgr.create(FeedSpec(id="gone"))
        mgr.create(FeedSpec(id="edit", input_key="cams/edit"))
        mgr.update("edit", FeedPatch(engine={"method": "stabkal-rig"}, output={"jpeg_quality": 70}))
        mgr.delete("gone")
        before = mgr.list()
    assert json.loads((tmp_path / "state.json").read_text())["feeds"][1]["id"] == "edit"

    with FeedManager(service_transport, JsonFileStore(tmp_path / "state.json")) as mgr:
        assert mgr.list() == before
        edit = mgr.get("edit")
        assert edit.engine.method is Method.STABKAL_RIG and edit.output.jpeg_quality == 70
        client = FeedClient(client_transport, mgr.get("keep"))
        client.connect(frames[0], 0)  # the restored feed runs
        assert mgr.stats("keep").frames_processed >= 1


def test_feeds_file_overrides_persisted_definitions(
    service_transport: Transport, tmp_path: Path
) -> None:
    store = JsonFileStore(tmp_path / "state.json")
    store.save([FeedSpec(id="x", engine=RAW), FeedSpec(id="y")])
    predefined = [FeedSpec(id="x", engine=EngineConfig(method=Method.COMBI_RIG)), FeedSpec(id="z")]
    with FeedManager(service_transport, store, predefined=predefined) as mgr:
        assert [s.id for s in mgr.list()] == ["x", "y", "z"]
        assert mgr.get("x").engine.method is Method.COMBI_RIG
    assert [s.id for s in store.load()] == ["x", "y", "z"]
    assert store.load()[0].engine.method is Method.COMBI_RIG


def test_output_encoding_failure_still_publishes_meta(
    manager: FeedManager, client_transport: Transport, frames: list[NDArray[np.uint8]]
) -> None:
    """I420 output cannot carry an odd-sized frame: the meta goes out, the error is counted."""
    spec = manager.create(
        FeedSpec(id="odd", engine=RAW, output=OutputConfig(encoding=FrameEncoding.I420))
    )
    client = FeedClient(client_transport, spec)
    client.connect(np.ascontiguousarray(frames[0][:97, :161]), 0, frames=False)
    meta = client.step(np.ascontiguousarray(frames[1][:97, :161]), 1)
    assert (meta.width, meta.height) == (161, 97)
    stats = manager.stats("odd")
    assert stats.counters["encode_errors"] == stats.frames_processed >= 2
    assert stats.last_error is not None and "i420" in stats.last_error
    assert not client.frames
