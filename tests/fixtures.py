"""Helpers and fixtures shared by the test packages (registered by ``tests/conftest.py``).

Helpers: ``free_port``, ``wait_until`` (bounded polling: the bound only keeps a broken test
from hanging, it is not a timing assertion), ``warm_up`` (zenoh delivery), ``FeedClient``
(camera + viewer of one feed over real zenoh), ``HeldStabilizer`` (a real engine held at
a gate), ``FramePump`` / ``MetaLog``, ``Proc`` /
``processes`` (real child processes, always stopped).

Fixtures: ``port``, ``service_transport`` / ``client_transport`` (real zenoh peers on
loopback: explicit tcp/127.0.0.1 endpoints, scouting off); ``app_service`` (the real app
through its factory on a real FeedManager and zenoh session), ``camera``, ``jpeg_frames``,
``pump``, ``subscribe_meta``; batch jobs: ``recordings`` (a recordings folder with a small
shaky clip ``CLIP`` and a corrupt ``CORRUPT``), ``make_manager`` (job managers on a
temporary results folder).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Container, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from numpy.typing import NDArray

from service.api import create_app
from service.emd.synthetic import ShakeSpec, ShakyClip, procedural_texture
from service.engine import Counters, EngineConfig, FrameResult, Stabilizer
from service.engine.config import CameraConfig
from service.engine.estimators import Estimate, ShortTermEstimator
from service.engine.stabilizer import Prepared
from service.feeds import FeedManager, MemoryStore
from service.feeds.models import FeedSpec
from service.jobs import JobManager, JobsConfig, JsonJobStore
from service.jobs.manager import Isolation
from service.settings import Settings
from service.sim.synthetic import SceneConfig, SyntheticClip
from service.transport import (
    Channel,
    DecodedFrame,
    FrameMeta,
    Message,
    Transport,
    decode_frame,
    encode_frame,
)
from service.transport.config import loopback_options
from service.transport.wire import FrameEncoding

ROOT = Path(__file__).resolve().parents[1]
API_KEY = "test-key-0123456789abcdef"
AUTH = {"X-API-Key": API_KEY}


def smooth_ground(seed: int = 1, size: tuple[int, int] = (2400, 1800)) -> NDArray[np.uint8]:
    """(h, w) grey ground with nothing for a corner detector
    (:func:`service.sim.synthetic.featureless_ground`, one channel)."""
    from service.sim.synthetic import featureless_ground

    return np.ascontiguousarray(featureless_ground(seed, size)[:, :, 0])


def texture_poor_scene(n_frames: int, noise: float) -> SceneConfig:
    """A calm 640x360 clip over ground with nothing for a corner detector (a smooth
    shading, ``featureless_ground(1)``), six cars, sensor noise of ``noise`` grey levels:
    what the engine's direct (ECC) fallback registers."""
    from service.sim.synthetic import featureless_ground

    return SceneConfig.calm(
        width=640,
        height=360,
        n_frames=n_frames,
        seed=2,
        texture=featureless_ground(1),
        n_cars=6,
        ground_width_m=160.0,
        noise=noise,
    )


def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until(
    predicate: Callable[[], bool], timeout_s: float = 20.0, step_s: float = 0.02
) -> bool:
    """Poll ``predicate`` every ``step_s`` until it is true or ``timeout_s`` passes; returns its
    last value. The bound only keeps a broken test from hanging (not a timing assertion)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step_s)
    return predicate()


@pytest.fixture()
def port() -> int:
    return free_port()


@pytest.fixture()
def service_transport(port: int) -> Iterator[Transport]:
    """The service side: a peer listening on tcp/127.0.0.1:<port>."""
    with Transport(loopback_options(port, listen=True)) as t:
        yield t


@pytest.fixture()
def client_transport(port: int, service_transport: Transport) -> Iterator[Transport]:
    """A camera / viewer peer connected to the service."""
    with Transport(loopback_options(port, listen=False)) as t:
        yield t


def warm_up(
    put_probe: Callable[[], None], arrived: Callable[[], bool], timeout: float = 10.0
) -> None:
    """Send probes every 50 ms until one arrives: zenoh reports a subscriber as matching
    slightly before the route delivers, so tests wait for a real delivery first."""
    deadline = time.monotonic() + timeout
    while not arrived():
        if time.monotonic() > deadline:
            raise AssertionError("no zenoh delivery within the warm-up bound")
        put_probe()
        time.sleep(0.05)


class FeedClient:
    """Publishes frames on a feed's input key and collects its stabilized frames and meta."""

    def __init__(
        self,
        transport: Transport,
        spec: FeedSpec,
        input_key: str | None = None,
        *,
        watch_frames: bool = True,
        reliable: bool = True,
    ) -> None:
        self.spec = spec
        self.metas: list[FrameMeta] = []
        self.frames: dict[int, DecodedFrame] = {}
        self._cond = threading.Condition()
        # a real camera publishes with DROP (Channel.FRAMES), which may drop on a saturated
        # machine; tests count the frames they send, so by default this one blocks instead
        channel = Channel.CONTROL if reliable else Channel.FRAMES
        self.pub = transport.publisher(input_key or spec.resolved_input_key, channel)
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
        self,
        image: NDArray[np.uint8],
        index: int = 0,
        timeout: float = 20.0,
        frames: bool = True,
        encoding: FrameEncoding = FrameEncoding.BGR8,
    ) -> None:
        """Send ``image`` every 0.3 s until its meta (and, with ``frames``, a stabilized
        frame: the service publishes frames once it sees our subscriber) comes back."""
        deadline = time.monotonic() + timeout
        while not self.metas or (frames and not self.frames):
            if time.monotonic() > deadline:
                raise AssertionError("the feed produced no output within the warm-up bound")
            self.send(image, index, encoding)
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


class WrappedEngine:
    """A real ``Stabilizer`` behind the feed's Engine protocol, with a hook that runs before
    every ``process`` (tests inject faults or hold the engine at a gate with it)."""

    def __init__(self, config: EngineConfig) -> None:
        self._inner = Stabilizer(config)
        self.calls = 0

    def before_process(self) -> None:
        """Runs before each frame; override in a test's subclass."""

    def process(self, frame: NDArray[np.uint8], render: bool = True) -> FrameResult:
        self.calls += 1
        self.before_process()
        return self._inner.process(frame, render)

    def reset_reference(self) -> None:
        self._inner.reset_reference()

    def reconfigure(self, config: EngineConfig) -> None:
        self._inner.reconfigure(config)

    @property
    def counters(self) -> Counters:
        return self._inner.counters

    @property
    def reference_index(self) -> int:
        return self._inner.reference_index


class HeldStabilizer(Stabilizer):
    """A real Stabilizer that records what the feed hands it (the rank of every frame it
    prepares, the ``behind`` of every frame it estimates), and whose estimate waits at a
    gate while ``go`` is clear (``waiting`` says it is there): the test, not the machine's
    speed, decides which frames arrive while it works."""

    def __init__(self, config: EngineConfig) -> None:
        super().__init__(config)
        self.go, self.waiting = threading.Event(), threading.Event()
        self.go.set()
        self.ranks: list[int] = []
        self.behind: list[bool] = []

    def prepare(self, frame: NDArray[np.uint8]) -> Prepared:
        self.ranks.append(frame.ndim)
        return super().prepare(frame)

    def estimate(
        self,
        frame: NDArray[np.uint8],
        prepared: Prepared | None = None,
        ts: float | None = None,
        behind: bool = False,
    ) -> FrameResult:
        self.behind.append(behind)
        if not self.go.is_set():
            self.waiting.set()
            self.go.wait(30.0)  # the bound only keeps a broken test from hanging
        return super().estimate(frame, prepared, ts, behind)


class CapturedTracker:
    """Fault injection around the engine's real short-term estimator: on the frames in
    ``bad`` (counted from the first estimate) its estimate is shifted by ``shift_px``
    processing px, what KLT produces when it follows a passing car instead of the ground."""

    def __init__(self, inner: ShortTermEstimator, bad: Container[int], shift_px: float) -> None:
        self._inner, self._bad, self._shift, self._n = inner, bad, shift_px, 0

    def reset(self, img: NDArray[np.uint8]) -> None:
        self._inner.reset(img)

    def reseed(self, pts: NDArray[np.float32]) -> None:
        self._inner.reseed(pts)

    def estimate(self, img: NDArray[np.uint8]) -> Estimate:
        self._n += 1
        est = self._inner.estimate(img)
        if self._n in self._bad and est.matrix is not None:
            m = est.matrix.copy()
            m[0, 2] += self._shift
            return Estimate(m, est.tracked, est.inliers)
        return est


def camera_of(clip: SyntheticClip) -> CameraConfig:
    """The engine's camera model of a synthetic clip, as an operator would enter it."""
    cal = clip.calibration
    return CameraConfig(
        focal_px=float(cal.k[0, 0]),
        cx=float(cal.k[0, 2]),
        cy=float(cal.k[1, 2]),
        distortion=cal.distortion,
    )


@dataclass
class AppService:
    client: TestClient
    manager: FeedManager
    transport: Transport
    port: int


@pytest.fixture(scope="module")
def app_service() -> Iterator[AppService]:
    port = free_port()
    settings = Settings(
        api_key=API_KEY,
        dev_mode=False,
        state_file=None,
        feeds_file=None,
        zenoh_listen=(f"tcp/127.0.0.1:{port}",),
        zenoh_connect=(),
        auth_max_failures=10_000,  # the module's tests send many wrong keys on purpose
    )
    transport = Transport(loopback_options(port, listen=True))
    with FeedManager(transport, MemoryStore()) as manager:
        app = create_app(settings, manager, transport=transport)
        with TestClient(app) as client:
            yield AppService(client, manager, transport, port)
    transport.close()


@pytest.fixture(scope="module")
def camera(app_service: AppService) -> Iterator[Transport]:
    """A second zenoh session connected to the service's endpoint."""
    with Transport(loopback_options(app_service.port, listen=False)) as t:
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

    def received(self) -> list[tuple[float, FrameMeta]]:
        """(``Message.received``, parsed meta) of every message so far, in arrival order."""
        return [(m.received, FrameMeta.from_json_bytes(m.payload)) for m in self.snapshot()]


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


class Proc:
    """A child process running ``python -m <module> <args>`` with merged stdout/stderr."""

    def __init__(self, name: str, argv: Sequence[str], env: dict[str, str] | None = None) -> None:
        self.name = name
        full_env = {k: v for k, v in os.environ.items() if not k.startswith("STILLPOINT_")}
        full_env.update(env or {})
        # batch-job results never land in the checkout (serve's default is relative)
        full_env.setdefault(
            "STILLPOINT_RESULTS_DIR", tempfile.mkdtemp(prefix=f"stillpoint-test-{name}-")
        )
        full_env["PYTHONUNBUFFERED"] = "1"
        self.popen = subprocess.Popen(
            [sys.executable, *argv],
            cwd=ROOT,
            env=full_env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
        )
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, name=f"{name}-out", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()

    @property
    def output(self) -> str:
        with self._cond:
            return "\n".join(self.lines)

    def wait_for(self, needle: str, timeout_s: float = 30.0) -> str:
        """The first output line containing ``needle``; AssertionError after timeout or exit."""
        deadline = time.monotonic() + timeout_s
        seen = 0
        with self._cond:
            while True:
                for line in self.lines[seen:]:
                    if needle in line:
                        return line
                seen = len(self.lines)
                if self.popen.poll() is not None and not self._reader.is_alive():
                    break
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(min(remaining, 0.2))
        raise AssertionError(f"{self.name}: no line with {needle!r}; output:\n{self.output}")

    def signal(self, sig: int) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(sig)

    def wait(self, timeout_s: float = 20.0) -> int:
        code = self.popen.wait(timeout_s)
        self._reader.join(5.0)
        return code

    def stop(self, timeout_s: float = 15.0) -> int:
        """SIGTERM, wait, then SIGKILL: the process is gone when this returns."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(5.0)
        self._reader.join(5.0)
        return int(self.popen.returncode)


@contextmanager
def processes() -> Iterator[list[Proc]]:
    """Collects started processes and stops every one of them, in reverse order."""
    procs: list[Proc] = []
    try:
        yield procs
    finally:
        for proc in reversed(procs):
            proc.stop()


# -- batch jobs (tests/jobs, tests/api/test_jobs_api.py) ----------------------------------
CLIP = "flight/shaky.avi"
CORRUPT = "broken.mp4"
CLIP_FRAMES = 36


def write_shaky_clip(path: Path, n: int = CLIP_FRAMES, size: tuple[int, int] = (256, 144)) -> None:
    """A synthetic handheld clip (procedural texture, pan + sway + jitter), MJPEG AVI."""
    spec = ShakeSpec(width=size[0], height=size[1], n_frames=n, pan=1.0, sway=8.0, jitter=3.0,
                     jitter_deg=0.3, seed=4)  # fmt: skip
    clip = ShakyClip(spec, procedural_texture(size[0] * 2, size[1] * 2, seed=3))
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 25.0, size)
    assert writer.isOpened()
    for t in range(n):
        writer.write(clip.frame(t))
    writer.release()


@pytest.fixture(scope="session")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("recordings")
    write_shaky_clip(root / CLIP)
    rng = np.random.default_rng(0)
    (root / CORRUPT).write_bytes(b"\x00\x00\x00\x18ftypmp42" + rng.bytes(4000))
    (root / "notes.txt").write_text("not a clip")
    return root


MakeManager = Callable[..., JobManager]


@pytest.fixture
def make_manager(tmp_path: Path, recordings: Path) -> Iterator[MakeManager]:
    """``make_manager(isolation="thread", start=True, **config)``: a manager on this test's
    results folder (a second call opens the same folder: a restarted service)."""
    made: list[JobManager] = []

    def make(isolation: Isolation = "thread", start: bool = True, **kw: object) -> JobManager:
        results = tmp_path / "results"
        cfg = JobsConfig(
            results_dir=results,
            recordings_dir=recordings,
            isolation=isolation,
            **kw,  # type: ignore[arg-type]
        )
        manager = JobManager(JsonJobStore(results / "jobs.json"), cfg)
        if start:
            manager.start()
        made.append(manager)
        return manager

    yield make
    for m in made:
        m.close(timeout=20.0)
