"""The real app through its factory, on a real FeedManager over a real loopback zenoh
session (explicit tcp/127.0.0.1 endpoint on a free port, multicast scouting off), plus a
second zenoh session that publishes synthetic frames like a camera would."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api import create_app
from service.feeds import FeedManager, MemoryStore
from service.settings import Settings
from service.sim.synthetic import SyntheticClip
from service.transport import Channel, Message, Transport, encode_frame
from service.transport.config import loopback_options

API_KEY = "test-key-0123456789abcdef"
AUTH = {"X-API-Key": API_KEY}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until(predicate: Callable[[], bool], timeout_s: float = 20.0) -> bool:
    """Poll ``predicate`` every 20 ms until it is true or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


@dataclass
class Service:
    client: TestClient
    manager: FeedManager
    transport: Transport
    port: int


@pytest.fixture(scope="module")
def service() -> Iterator[Service]:
    port = free_port()
    settings = Settings(
        api_key=API_KEY,
        dev_mode=False,
        state_file=None,
        feeds_file=None,
        zenoh_listen=(f"tcp/127.0.0.1:{port}",),
        zenoh_connect=(),
    )
    transport = Transport(loopback_options(port, listen=True))
    with FeedManager(transport, MemoryStore()) as manager:
        app = create_app(settings, manager, transport=transport)
        with TestClient(app) as client:
            yield Service(client, manager, transport, port)
    transport.close()


@pytest.fixture(scope="module")
def camera(service: Service) -> Iterator[Transport]:
    """A second zenoh session connected to the service's endpoint."""
    with Transport(loopback_options(service.port, listen=False)) as t:
        yield t


@pytest.fixture(scope="module")
def jpeg_frames(small_clip: SyntheticClip) -> list[bytes]:
    """40 JPEG frames (320x180) of the session's small synthetic clip."""
    return [encode_frame(small_clip.frame(i), index=i).payload for i in range(40)]


@dataclass
class FramePump:
    """Publishes JPEG frames on ``key`` at ~``fps`` in a thread until stopped."""

    camera: Transport
    key: str
    frames: list[bytes]
    fps: float = 30.0
    sent: int = 0
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def _run(self) -> None:
        pub = self.camera.publisher(self.key, Channel.FRAMES)
        try:
            i = 0
            while not self._stop.wait(1.0 / self.fps):
                pub.put(self.frames[i % len(self.frames)], encoding="image/jpeg")
                self.sent += 1
                i += 1
        finally:
            pub.close()

    def __enter__(self) -> FramePump:
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        assert self._thread is not None
        self._thread.join(5.0)


@pytest.fixture
def pump(camera: Transport, jpeg_frames: list[bytes]) -> Callable[[str], FramePump]:
    def make(feed_id: str) -> FramePump:
        return FramePump(camera, f"stillpoint/{feed_id}/raw", jpeg_frames)

    return make


@dataclass
class MetaLog:
    messages: list[Message] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, msg: Message) -> None:
        with self.lock:
            self.messages.append(msg)

    def snapshot(self) -> list[Message]:
        with self.lock:
            return list(self.messages)


@pytest.fixture
def subscribe_meta(camera: Transport) -> Iterator[Callable[[str], MetaLog]]:
    subs = []

    def make(feed_id: str) -> MetaLog:
        log = MetaLog()
        subs.append(camera.subscribe(f"stillpoint/{feed_id}/meta", log.add))
        return log

    yield make
    for sub in subs:
        sub.close()


def identity_like(warp: list[list[float]], tol: float = 1e-9) -> bool:
    return bool(np.allclose(np.asarray(warp), np.eye(3), atol=tol))
