"""The newest raw and stabilized frame of a feed, for snapshots and the MJPEG streams.

The emit thread hands over each processed frame's images (:meth:`Snapshots.update`);
JPEG encoding happens only when somebody asks (:meth:`Snapshots.jpeg`), at most once per
frame version. A frame whose output was not rendered (nobody subscribes to the
stabilized frames: the worker skips render and encode) is kept as (input, result) and
rendered on request by the engine's ``render``; the input may be its JPEG bytes (the worker
decoded only the luma of an unwatched frame), decoded in colour then. ``version`` counts
updates; readers wait for the next one with :meth:`Snapshots.wait`.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from service.arrays import U8
from service.engine.result import FrameResult
from service.feeds.models import Which
from service.transport.wire import FrameEncoding, decode_frame, encode_frame, encoding_string

SNAPSHOT_JPEG_QUALITY = 85

Renderer = Callable[[U8, FrameResult], FrameResult]
"""The engine's ``render(frame, result)``: ``result`` with its ``output`` rendered."""

Pending = tuple[U8 | bytes, FrameResult]
"""An output to render on request: the input frame (or its JPEG bytes) and its result."""


@dataclass
class _Latest:
    """One frame version. Images are fresh arrays (never reused by the engine)."""

    raw_jpeg: bytes | None = None
    raw_image: U8 | None = None
    stab_jpeg: bytes | None = None
    stab_image: U8 | None = None
    pending: Pending | None = None  # stabilized frame not rendered yet


class Snapshots:
    """Thread-safe: one writer (the emit thread), any number of readers."""

    def __init__(self, render: Renderer | None = None) -> None:
        self._render = render
        self._latest = _Latest()
        self._version = 0
        self._cond = threading.Condition()
        self._closed = False

    @property
    def version(self) -> int:
        return self._version

    def update(
        self,
        *,
        raw_jpeg: bytes | None = None,
        raw_image: U8 | None = None,
        stab_jpeg: bytes | None = None,
        stab_image: U8 | None = None,
        pending: Pending | None = None,
    ) -> int:
        """Replace the newest frame (give a JPEG when it exists already, else the image;
        ``pending`` for an output still to render). Returns the new version."""
        latest = _Latest(raw_jpeg, raw_image, stab_jpeg, stab_image, pending)
        with self._cond:
            self._latest = latest
            self._version += 1
            self._cond.notify_all()
            return self._version

    def wait(self, after: int, timeout: float) -> int:
        """Block until ``version > after``, ``timeout`` s or :meth:`close`; the version."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._version <= after and not self._closed:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
            return self._version

    def close(self) -> None:
        """Wake every waiter (the feed stops)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def jpeg(self, which: Which = "stabilized") -> bytes | None:
        """The newest frame as JPEG, or None before the first frame.

        Raises what the renderer raises for a pending output (the caller counts it)."""
        with self._cond:
            latest = self._latest
        if which == "raw":
            if latest.raw_jpeg is None and latest.raw_image is not None:
                latest.raw_jpeg = _jpeg(latest.raw_image)
            return latest.raw_jpeg
        if latest.stab_image is None and latest.pending is not None and self._render is not None:
            source, res = latest.pending
            image = source if not isinstance(source, bytes) else _colour(source)
            # BLACK / REPLICATE warpers are stateless: safe beside the emit thread
            latest.stab_image = self._render(image, res).output
        if latest.stab_jpeg is None and latest.stab_image is not None:
            latest.stab_jpeg = _jpeg(latest.stab_image)
        return latest.stab_jpeg


def _colour(jpeg: bytes) -> U8:
    """A JPEG the worker has validated already, decoded in colour (WireError if not)."""
    return decode_frame(jpeg, encoding_string(FrameEncoding.JPEG)).image


def _jpeg(image: U8) -> bytes:
    return encode_frame(image, FrameEncoding.JPEG, jpeg_quality=SNAPSHOT_JPEG_QUALITY).payload
