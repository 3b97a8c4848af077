"""MJPEG (``multipart/x-mixed-replace``) streaming of a feed's latest frames.

Wire format of one stream, as browsers, VLC and ffmpeg read it::

    --stillpoint-frame\\r\\n
    Content-Type: image/jpeg\\r\\n
    Content-Length: <n>\\r\\n
    X-Frame-Version: <frame_version>\\r\\n
    \\r\\n
    <n bytes of JPEG>\\r\\n
    --stillpoint-frame\\r\\n
    ...

Each part is followed at once by the next boundary, so a reader knows a frame is complete
without waiting for the next one. A frame is sent only when the feed's frame version moved
(at most ``fps`` per second); the last frame is repeated every ``keepalive_s`` while the feed
is idle so proxies keep the connection and a closed client is noticed.
"""

from __future__ import annotations

import time
from collections.abc import AsyncIterator

import anyio
import anyio.to_thread

from service.api.dashboard.frames import FrameCache
from service.feeds.models import FeedNotFoundError, Which

BOUNDARY = "stillpoint-frame"
MEDIA_TYPE = f"multipart/x-mixed-replace; boundary={BOUNDARY}"


def encode_part(jpeg: bytes, version: int) -> bytes:
    """One multipart part (headers, JPEG, trailing boundary) as bytes."""
    head = (
        "Content-Type: image/jpeg\r\n"
        f"Content-Length: {len(jpeg)}\r\n"
        f"X-Frame-Version: {version}\r\n\r\n"
    ).encode("ascii")
    return head + jpeg + f"\r\n--{BOUNDARY}\r\n".encode("ascii")


async def mjpeg_stream(
    cache: FrameCache,
    feed_id: str,
    which: Which,
    fps: float,
    keepalive_s: float = 2.0,
) -> AsyncIterator[bytes]:
    """Yield the stream's bytes until the feed is deleted or the client goes away.

    fps: maximum frames per second sent to this viewer (the feed's own rate caps it too).
    """
    period = 1.0 / fps
    poll_s = min(period, 0.02)  # how soon a new frame version is noticed
    sent_version: int | None = None
    last_sent = 0.0
    next_slot = time.monotonic()
    yield f"--{BOUNDARY}\r\n".encode("ascii")
    while True:
        try:
            frame = await anyio.to_thread.run_sync(cache.latest, feed_id, which)
        except FeedNotFoundError:
            return
        now = time.monotonic()
        fresh = frame.version != sent_version
        if frame.jpeg is None or not (fresh or now - last_sent >= keepalive_s):
            await anyio.sleep(poll_s)
            continue
        sent_version = frame.version
        last_sent = now
        yield encode_part(frame.jpeg, frame.version)
        # At most ``fps`` frames/s; a slow client restarts the clock instead of bursting.
        next_slot = max(next_slot + period, time.monotonic())
        await anyio.sleep(max(0.0, next_slot - time.monotonic()))
