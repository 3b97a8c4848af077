"""Latest-frame cache behind the MJPEG streams: one JPEG per frame version, shared by viewers.

Every viewer of a feed polls :meth:`FrameCache.latest` at its own rate. The cache asks the
feed manager for a new JPEG only when the feed's ``frame_version`` has moved since the last
fetch, so N viewers of one stream cost one JPEG per processed frame, not N.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Protocol

from service.feeds.models import Which


class StreamSource(Protocol):
    """The part of the feed manager the streams read (``service.feeds.FeedManager``)."""

    def frame_version(self, feed_id: str) -> int: ...

    def snapshot_jpeg(self, feed_id: str, which: Which = "stabilized") -> bytes | None: ...


@dataclass(frozen=True, slots=True)
class Frame:
    """One cached frame: ``jpeg`` is the encoded image of frame version ``version``."""

    version: int
    jpeg: bytes | None


class FrameCache:
    """Thread-safe cache of the latest JPEG per (feed id, which).

    ``latest`` is called from worker threads (it may block while the manager encodes).
    A lock per key serialises fetches of one stream, so concurrent viewers wait for the
    fetch in flight instead of encoding the same frame again.
    """

    def __init__(self, source: StreamSource) -> None:
        self._source = source
        self._guard = threading.Lock()
        self._locks: dict[tuple[str, Which], threading.Lock] = {}
        self._frames: dict[tuple[str, Which], Frame] = {}
        self.fetches = 0  # snapshot_jpeg calls made, for tests and diagnostics

    @property
    def source(self) -> StreamSource:
        return self._source

    def _lock_for(self, key: tuple[str, Which]) -> threading.Lock:
        with self._guard:
            lock = self._locks.get(key)
            if lock is None:
                lock = self._locks[key] = threading.Lock()
            return lock

    def latest(self, feed_id: str, which: Which) -> Frame:
        """The feed's current frame; fetches a JPEG only when the frame version changed.

        Raises whatever the manager raises for an unknown feed (``FeedNotFoundError``);
        the cached frames of that feed are then dropped.
        """
        key = (feed_id, which)
        with self._lock_for(key):
            try:
                version = self._source.frame_version(feed_id)
                with self._guard:
                    cached = self._frames.get(key)
                if cached is not None and cached.version == version:
                    return cached
                jpeg = self._source.snapshot_jpeg(feed_id, which)
            except Exception:
                self.forget(feed_id)
                raise
            frame = Frame(version=version, jpeg=jpeg)
            with self._guard:
                self.fetches += 1
                self._frames[key] = frame
            return frame

    def forget(self, feed_id: str) -> None:
        """Drop the cached frames of one feed (it was deleted)."""
        with self._guard:
            for key in [k for k in self._frames if k[0] == feed_id]:
                del self._frames[key]
