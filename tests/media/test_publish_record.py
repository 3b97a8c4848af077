"""The publishing and recording loops against a real FeedManager over loopback zenoh."""

from __future__ import annotations

import csv
import logging
import threading
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.engine.config import EngineConfig, Method
from service.feeds import FeedManager
from service.feeds.models import FeedSpec
from service.media.publish import PublisherConfig, publish
from service.media.record import CSV_COLUMNS, RecorderConfig, RecordReport, record
from service.transport import Channel, Transport
from tests.fixtures import wait_until


@pytest.fixture()
def manager(service_transport: Transport) -> Iterator[FeedManager]:
    with FeedManager(service_transport) as mgr:
        mgr.create(FeedSpec(id="demo", engine=EngineConfig(method=Method.STABKAL_RIG)))
        yield mgr


def _synthetic(**overrides: object) -> PublisherConfig:
    base: dict[str, object] = {
        "source": "synthetic:windy",
        "size": (160, 96),
        "clip_frames": 30,
        "fps": 50.0,
        "loop": True,
    }
    return PublisherConfig(**{**base, **overrides})  # type: ignore[arg-type]


def test_publisher_to_recorder_in_process(
    manager: FeedManager, client_transport: Transport, tmp_path: Path
) -> None:
    out = tmp_path / "rec" / "demo.mp4"
    ready, stop_pub = threading.Event(), threading.Event()
    reports: list[RecordReport] = []
    rec = threading.Thread(
        target=lambda: reports.append(
            record(
                RecorderConfig(feed="demo", output=out, max_frames=12, duration_s=60),
                transport=client_transport,
                ready=ready,
            )
        )
    )
    rec.start()
    assert ready.wait(10)
    pub = threading.Thread(
        target=publish,
        args=(_synthetic(),),
        kwargs={"stop": stop_pub, "transport": client_transport},
    )
    pub.start()
    rec.join(60)
    stop_pub.set()
    pub.join(10)
    assert not rec.is_alive() and not pub.is_alive()
    report = reports[0]
    assert report.frames == 12 and report.rejected == 0

    cap = cv2.VideoCapture(str(out))
    assert cap.isOpened()
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 12
    ok, frame = cap.read()
    assert ok and frame.shape == (96, 160, 3)
    cap.release()

    with out.with_suffix(".csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == report.metas >= 12
    assert tuple(rows[0].keys()) == CSV_COLUMNS
    warp = np.array([[float(rows[-1][f"h{r}{c}"]) for c in range(3)] for r in range(3)])
    assert warp[2, 2] == pytest.approx(1.0) and np.all(np.isfinite(warp))
    assert {row["lock"] for row in rows} <= {"locked", "coasting", "lost"}
    assert manager.stats("demo").frames_rejected == 0


def test_publisher_reads_a_video_file(
    manager: FeedManager, client_transport: Transport, tmp_path: Path
) -> None:
    path = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), 30.0, (128, 96))
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 256, (96 + 40, 128 + 40, 3), dtype=np.uint8), (5, 5), 0)
    for i in range(15):
        writer.write(np.ascontiguousarray(base[i : i + 96, i : i + 128]))
    writer.release()

    stop = threading.Event()
    config = PublisherConfig(source=str(path), key="stillpoint/demo/raw", loop=True)
    thread = threading.Thread(
        target=publish, args=(config,), kwargs={"stop": stop, "transport": client_transport}
    )
    thread.start()
    try:
        assert wait_until(lambda: manager.stats("demo").frames_processed >= 20, timeout_s=30)
    finally:
        stop.set()
        thread.join(10)
    stats = manager.stats("demo")
    assert (stats.width, stats.height) == (128, 96)
    assert stats.frames_rejected == 0


def test_the_publisher_counts_and_says_the_frames_no_subscriber_matched(
    service_transport: Transport,
    client_transport: Transport,
    caplog: pytest.LogCaptureFixture,
) -> None:
    """Frames put while nothing subscribes to the key go nowhere: counted in the report,
    and logged once per change (a service not running, or not reachable), then the
    subscriber that appears is said too."""
    cfg = _synthetic(loop=False, max_frames=8, key="stillpoint/nobody/raw", send_imu=False)
    with caplog.at_level(logging.INFO, logger="service.media.publish"):
        alone = publish(cfg, transport=client_transport)
    assert alone.frames == 8 and alone.unheard == 8
    warned = [r for r in caplog.records if "no subscriber matches" in r.getMessage()]
    assert len(warned) == 1 and "stillpoint/nobody/raw" in warned[0].getMessage()

    caplog.clear()
    sub = service_transport.subscribe("stillpoint/nobody/raw", lambda *_: None)
    try:
        assert wait_until(lambda: _matched(client_transport, "stillpoint/nobody/raw"), 10.0)
        with caplog.at_level(logging.INFO, logger="service.media.publish"):
            heard = publish(cfg, transport=client_transport)
    finally:
        sub.close()
    assert heard.frames == 8 and heard.unheard == 0, heard
    assert any("a subscriber matches" in r.getMessage() for r in caplog.records)
    assert not any("no subscriber" in r.getMessage() for r in caplog.records)


def _matched(t: Transport, key: str) -> bool:
    pub = t.publisher(key, Channel.FRAMES)
    try:
        return pub.has_subscribers
    finally:
        pub.close()
