"""A camera + viewer on the client side of a FeedManager, over real zenoh."""

from __future__ import annotations

import threading
import time

import numpy as np
from numpy.typing import NDArray

from service.feeds.models import FeedSpec
from service.transport import (
    Channel,
    DecodedFrame,
    FrameMeta,
    Message,
    Transport,
    decode_frame,
    encode_frame,
)
from service.transport.wire import FrameEncoding


class FeedClient:
    """Publishes frames on a feed's input key and collects its stabilized frames and meta."""

    def __init__(
        self,
        transport: Transport,
        spec: FeedSpec,
        input_key: str | None = None,
        *,
        watch_frames: bool = True,
    ) -> None:
        self.spec = spec
        self.metas: list[FrameMeta] = []
        self.frames: dict[int, DecodedFrame] = {}
        self._cond = threading.Condition()
        self.pub = transport.publisher(input_key or spec.resolved_input_key, Channel.FRAMES)
        transport.subscribe(spec.meta_key, self._on_meta)
        if watch_frames:
            transport.subscribe(spec.stabilized_key, self._on_frame)

    def _on_meta(self, msg: Message) -> None:
        meta = FrameMeta.from_json_bytes(msg.payload)
        with self._cond:
            self.metas.append(meta)
            self._cond.notify_all()

    def _on_frame(self, msg: Message) -> None:
        frame = decode_frame(msg.payload, msg.encoding, msg.attachment)
        assert frame.header.index is not None
        with self._cond:
            self.frames[frame.header.index] = frame
            self._cond.notify_all()

    def send(
        self,
        image: NDArray[np.uint8],
        index: int,
        encoding: FrameEncoding = FrameEncoding.BGR8,
    ) -> None:
        enc = encode_frame(image, encoding, jpeg_quality=95, index=index, ts=time.time())
        self.pub.put(enc.payload, encoding=enc.encoding, attachment=enc.attachment)

    def put_raw(self, payload: bytes, encoding: str, attachment: bytes | None = None) -> None:
        self.pub.put(payload, encoding=encoding, attachment=attachment)

    def wait_metas(self, count: int, timeout: float = 20.0) -> bool:
        """Wait until ``count`` metas arrived (the bound only stops a broken test)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while len(self.metas) < count:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True

    def connect(
        self, image: NDArray[np.uint8], index: int = 0, timeout: float = 20.0, frames: bool = True
    ) -> None:
        """Send ``image`` every 0.3 s until its meta (and, with ``frames``, a stabilized
        frame: the service publishes frames once it sees our subscriber) comes back."""
        deadline = time.monotonic() + timeout
        while not self.metas or (frames and not self.frames):
            if time.monotonic() > deadline:
                raise AssertionError("the feed produced no output within the warm-up bound")
            self.send(image, index)
            self.wait_metas(len(self.metas) + 1, 0.3)
        # a probe still in flight would race the next frame: let it settle
        time.sleep(0.3)

    def step(self, image: NDArray[np.uint8], index: int, timeout: float = 20.0) -> FrameMeta:
        """Send one frame and wait for its meta (lock-step: the feed never drops)."""
        before = len(self.metas)
        self.send(image, index)
        if not self.wait_metas(before + 1, timeout):
            raise AssertionError(f"no meta for frame {index}")
        return self.metas[before]
