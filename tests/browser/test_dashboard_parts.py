"""Unit tests of the dashboard's server parts: history columns, frame cache, MJPEG framing.

No browser and no service: these pin the pieces the browser tests rely on.
"""

from __future__ import annotations

import asyncio
import math
import threading
from collections.abc import AsyncIterator

import pytest

from service.api.dashboard.frames import FrameCache
from service.api.dashboard.history import to_columns
from service.api.dashboard.mjpeg import BOUNDARY, encode_part, mjpeg_stream
from service.api.dashboard.static_files import STATIC_DIR, static_response
from service.feeds.models import FeedNotFoundError, Which


class CountingSource:
    """A frame source whose version the test advances; counts JPEG requests."""

    def __init__(self) -> None:
        self.version = 0
        self.requests: list[tuple[str, Which]] = []
        self.feeds = {"a"}
        self.lock = threading.Lock()

    def frame_version(self, feed_id: str) -> int:
        if feed_id not in self.feeds:
            raise FeedNotFoundError(feed_id)
        return self.version

    def snapshot_jpeg(self, feed_id: str, which: Which = "stabilized") -> bytes | None:
        if feed_id not in self.feeds:
            raise FeedNotFoundError(feed_id)
        with self.lock:
            self.requests.append((feed_id, which))
        return f"jpeg-{which}-{self.version}".encode()


def test_to_columns_cuts_at_since_and_keeps_alignment() -> None:
    records = [
        {"t": 10.0 + i, "index": i, "latency_ms": 2.0 * i, "lock": "locked", "fd": None}
        for i in range(5)
    ]
    records[3]["extra"] = 7  # a field only some records have
    out = to_columns(records, since=11.0)
    assert out["time_key"] == "t"
    assert out["t"] == [12.0, 13.0, 14.0]
    cols = out["columns"]
    assert cols["index"] == [2, 3, 4]
    assert cols["latency_ms"] == [4.0, 6.0, 8.0]
    assert cols["lock"] == ["locked"] * 3
    assert cols["fd"] == [None] * 3
    assert cols["extra"] == [None, 7, None]
    assert all(len(c) == len(out["t"]) for c in cols.values())


def test_to_columns_makes_non_finite_values_null_and_drops_nested() -> None:
    out = to_columns([{"t": 1.0, "mpvd": math.nan, "fd": math.inf, "warp": [1, 2]}])
    assert out["columns"] == {"mpvd": [None], "fd": [None]}
    assert to_columns([]) == {"time_key": None, "t": [], "columns": {}}


def test_frame_cache_fetches_once_per_version_for_many_viewers() -> None:
    source = CountingSource()
    cache = FrameCache(source)
    for _ in range(5):
        frame = cache.latest("a", "raw")
    assert frame.jpeg == b"jpeg-raw-0"
    assert source.requests == [("a", "raw")]
    source.version = 1
    threads = [threading.Thread(target=cache.latest, args=("a", "raw")) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert source.requests == [("a", "raw"), ("a", "raw")]
    assert cache.latest("a", "stabilized").jpeg == b"jpeg-stabilized-1"
    assert cache.fetches == 3


def test_frame_cache_forgets_a_deleted_feed() -> None:
    source = CountingSource()
    cache = FrameCache(source)
    cache.latest("a", "raw")
    source.feeds.clear()
    with pytest.raises(FeedNotFoundError):
        cache.latest("a", "raw")
    source.feeds.add("a")
    cache.latest("a", "raw")
    assert len(source.requests) == 2  # fetched again: nothing stale was served


def test_encode_part_frames_the_jpeg_with_its_length_and_next_boundary() -> None:
    part = encode_part(b"\xff\xd8abc\xff\xd9", 42)
    head, body = part.split(b"\r\n\r\n", 1)
    assert b"Content-Type: image/jpeg" in head
    assert b"Content-Length: 7" in head
    assert b"X-Frame-Version: 42" in head
    assert body == b"\xff\xd8abc\xff\xd9" + f"\r\n--{BOUNDARY}\r\n".encode()


async def _take(stream: AsyncIterator[bytes], n: int) -> list[bytes]:
    out = []
    async for chunk in stream:
        out.append(chunk)
        if len(out) == n:
            break
    return out


def test_mjpeg_stream_sends_each_version_once_and_ends_when_feed_is_deleted() -> None:
    source = CountingSource()
    cache = FrameCache(source)

    async def scenario() -> list[bytes]:
        stream = mjpeg_stream(cache, "a", "stabilized", fps=50.0, keepalive_s=60.0)
        chunks = await _take(stream, 2)  # opening boundary + version 0
        source.version = 1
        chunks += await _take(stream, 1)
        source.feeds.clear()
        chunks += [c async for c in stream]  # the stream ends by itself
        return chunks

    chunks = asyncio.run(asyncio.wait_for(scenario(), timeout=30))
    assert chunks[0] == f"--{BOUNDARY}\r\n".encode()
    assert b"jpeg-stabilized-0" in chunks[1]
    assert b"jpeg-stabilized-1" in chunks[2]
    assert len(chunks) == 3


def test_static_files_refuse_escapes_and_unknown_types() -> None:
    from fastapi import HTTPException

    assert str(static_response("index.html").path) == str(STATIC_DIR / "index.html")
    for bad in ("../routes.py", "../../../../etc/passwd", "vendor", "nope.js", "routes.py"):
        with pytest.raises(HTTPException) as info:
            static_response(bad)
        assert info.value.status_code == 404
