"""The publisher's IMU (docs/WIRE.md, "IMU"): a synthetic clip's simulated IMU and an
EuRoC-layout log with frame timestamps go out on the IMU key, paced with the frames and on
the frames' clock, over real loopback zenoh."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from clients.publisher import build_parser, config_from_args
from service.gyro.imu import ImuBatch
from service.media.publish import ImuStream, PublisherConfig, imu_key_for, publish
from service.media.sources import SyntheticSource
from service.sim.synthetic import SceneConfig, SyntheticClip
from service.transport import Message, Publisher, Transport, decode_frame
from service.transport.imu_wire import FULL_FIELDS, MAX_IMU_SAMPLES, DecodedImu, decode_imu
from service.transport.wire import FrameHeader, parse_header
from tests.fixtures import wait_until


class Tap:
    """Frames and IMU batches of one feed's keys, in arrival order."""

    def __init__(self, transport: Transport, key: str) -> None:
        self.events: list[tuple[str, float | DecodedImu]] = []
        self._lock = threading.Lock()
        transport.subscribe(key, self._frame)
        transport.subscribe(imu_key_for(key), self._imu)

    def _frame(self, msg: Message) -> None:
        ts = decode_frame(msg.payload, msg.encoding, msg.attachment).header.ts
        assert ts is not None
        with self._lock:
            self.events.append(("frame", ts))

    def _imu(self, msg: Message) -> None:
        dec = decode_imu(msg.payload, msg.encoding, msg.attachment)
        with self._lock:
            self.events.append(("imu", dec))

    def frames(self) -> list[float]:
        with self._lock:
            return [v for k, v in self.events if k == "frame"]  # type: ignore[misc]

    def batches(self) -> list[DecodedImu]:
        with self._lock:
            return [v for k, v in self.events if k == "imu"]  # type: ignore[misc]


def test_imu_key_is_the_frame_keys_sibling() -> None:
    assert imu_key_for("stillpoint/cam1/raw") == "stillpoint/cam1/imu"
    assert imu_key_for("cams/front/jpeg") == "cams/front/imu"
    assert imu_key_for("cam") == "cam/imu"
    args = build_parser().parse_args(
        ["v.mp4", "--imu", "imu.csv", "--timestamps", "t.csv", "--time-scale", "1e-9"]
    )
    cfg = config_from_args(args)
    assert (cfg.imu, cfg.timestamps, cfg.time_scale) == (Path("imu.csv"), Path("t.csv"), 1e-9)
    assert cfg.resolved_imu_key == "stillpoint/demo/imu" and cfg.send_imu
    assert not config_from_args(build_parser().parse_args(["--no-imu"])).send_imu


def _rolling_shutter(key: str, n: int, fps: float, **more: Any) -> PublisherConfig:
    """A small synthetic rolling-shutter clip of ``n`` frames to ``key``, with its IMU."""
    return PublisherConfig(
        source="synthetic:rolling_shutter",
        key=key,
        size=(160, 96),
        clip_frames=n,
        fps=fps,
        wait_subscriber_s=10.0,
        **more,
    )


def test_synthetic_publisher_sends_its_clips_imu_ahead_of_the_frames(
    service_transport: Transport, client_transport: Transport
) -> None:
    key = "stillpoint/pi/raw"
    tap = Tap(service_transport, key)
    n, fps = 8, 25.0
    config = _rolling_shutter(key, n, fps)
    report = publish(config, transport=client_transport)
    # the log ends with the last frame's last row: the last frame needs no batch of its own
    assert report.frames == n and 1 <= report.imu_batches <= n
    assert wait_until(lambda: len(tap.frames()) == n and len(tap.batches()) == report.imu_batches)
    frames, batches = tap.frames(), tap.batches()
    # frames on the clip's clock from the publisher's start; the IMU on the same clock
    assert np.allclose(np.asarray(frames) - frames[0], np.arange(n) / fps, atol=1e-6)
    assert all(b.header.t0 == frames[0] for b in batches)
    assert [b.header.seq for b in batches] == list(range(report.imu_batches))
    clip = SyntheticClip(
        SceneConfig.rolling_shutter(width=160, height=96, n_frames=n, fps=fps, seed=0)
    )
    log = clip.imu()
    rel = np.concatenate([b.t_rel for b in batches])
    sent = int(np.searchsorted(log.t, n / fps + config.imu_lead_s))
    assert np.array_equal(rel, log.t[:sent]), "every sample once, in order, exact"
    assert np.array_equal(np.concatenate([b.gyro for b in batches]), log.gyro[:sent])


class _Recorder:
    """Stands in for a Publisher: keeps what was put."""

    def __init__(self) -> None:
        self.puts: list[DecodedImu] = []

    def put(self, payload: bytes, *, encoding: str, attachment: bytes | None = None) -> None:
        self.puts.append(decode_imu(payload, encoding, attachment))


def test_imu_stream_paces_samples_with_the_frames() -> None:
    """Before frame i: every sample stamped before frame i + 1 plus the lead, once; batches
    split at MAX_IMU_SAMPLES; a rewind starts over (the caller moves the base)."""
    t = np.arange(-2.0, 3.0, 1e-4)  # 10 kHz from 2 s before frame 0
    gyro = np.zeros((t.size, 3))
    stream = ImuStream(ImuBatch(t, gyro), None, 10.0, 0.05)
    rec = _Recorder()
    pub = cast(Publisher, rec)
    sent = 0
    for i in range(5):
        until = stream.frame_time(i + 1) + stream.lead_s
        stream.send_until(pub, until, 100.0)
        sent = sum(b.count for b in rec.puts)
        first = int(np.searchsorted(t, -1.0))
        assert sent == int(np.searchsorted(t, until)) - first
    assert max(b.count for b in rec.puts) <= MAX_IMU_SAMPLES
    assert len(rec.puts) > 5, "the first frame's 1.15 s of 10 kHz samples came in pieces"
    rel = np.concatenate([b.t_rel for b in rec.puts])
    assert np.all(np.diff(rel) > 0) and rel[0] >= -1.0
    assert all(b.header.t0 == 100.0 for b in rec.puts)
    assert [b.header.seq for b in rec.puts] == list(range(len(rec.puts)))
    stream.rewind()
    stream.send_until(pub, stream.frame_time(1) + stream.lead_s, 105.0)
    assert rec.puts[-1].header.t0 == 105.0 and sum(b.count for b in rec.puts) > sent


def _euroc(tmp_path: Path, n: int) -> tuple[Path, Path, Path, np.ndarray, np.ndarray]:
    """A video and EuRoC-layout ``cam0/data.csv`` and ``imu0/data.csv`` (ns clocks)."""
    video = tmp_path / "cam0.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter.fourcc(*"mp4v"), 20.0, (128, 96))
    rng = np.random.default_rng(1)
    base = cv2.GaussianBlur(rng.integers(0, 256, (140, 170, 3), dtype=np.uint8), (5, 5), 0)
    for i in range(n):
        writer.write(np.ascontiguousarray(base[i : i + 96, i : i + 128]))
    writer.release()
    t0_ns = 1403715273262142976
    cam_ns = t0_ns + np.arange(n, dtype=np.int64) * 50_000_000
    cam = tmp_path / "cam0_data.csv"
    cam.write_text(
        "#timestamp [ns],filename\n" + "".join(f"{t},{t}.png\n" for t in cam_ns.tolist())
    )
    imu_ns = t0_ns - 3_000_000_000 + np.arange(800, dtype=np.int64) * 5_000_000  # 200 Hz
    rows = rng.normal(0.0, 0.1, (800, 6))
    imu = tmp_path / "imu0_data.csv"
    header = "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y,w_RS_S_z,a_RS_S_x [m s^-2],a_y,a_z\n"
    imu.write_text(
        header
        + "".join(
            f"{t}," + ",".join(repr(float(v)) for v in r) + "\n"
            for t, r in zip(imu_ns.tolist(), rows, strict=True)
        )
    )
    return video, cam, imu, (cam_ns - t0_ns) * 1e-9, (imu_ns - t0_ns) * 1e-9


def test_publisher_streams_an_euroc_log_with_frame_timestamps(
    service_transport: Transport, client_transport: Transport, tmp_path: Path
) -> None:
    n = 6
    video, cam, imu, cam_rel, imu_rel = _euroc(tmp_path, n)
    key = "stillpoint/euroc/raw"
    tap = Tap(service_transport, key)
    config = PublisherConfig(
        source=str(video),
        key=key,
        imu=imu,
        timestamps=cam,
        time_scale=1e-9,
        wait_subscriber_s=10.0,
    )
    report = publish(config, transport=client_transport)
    assert report.frames == n
    assert wait_until(lambda: len(tap.frames()) == n and len(tap.batches()) == report.imu_batches)
    frames, batches = tap.frames(), tap.batches()
    assert np.allclose(np.asarray(frames) - frames[0], cam_rel, atol=1e-6)
    assert all(b.header.fields == FULL_FIELDS and b.accel is not None for b in batches)
    rel = np.concatenate([b.t_rel for b in batches])
    # from one second before the first frame to the last frame's successor plus the lead
    first = int(np.searchsorted(imu_rel, -1.0))
    last = int(np.searchsorted(imu_rel, cam_rel[-1] + 0.05 + config.imu_lead_s))
    assert np.allclose(rel, imu_rel[first:last], atol=1e-6)
    assert report.imu_samples == last - first


@pytest.mark.parametrize(("replay_mb", "rendered"), [(256.0, 4), (0.01, 12), (0.0, 12)])
def test_a_looped_clip_is_rendered_once_and_replayed_restamped(
    service_transport: Transport,
    client_transport: Transport,
    monkeypatch: pytest.MonkeyPatch,
    replay_mb: float,
    rendered: int,
) -> None:
    """``loop``: the first pass's encoded frames are put again on the later passes while
    they fit ``replay_mb`` (a synthetic clip is rendered once), each with its own index
    and timestamp, the IMU going out again on the continued clock; a pass beyond the
    budget (or a budget of 0) reads the source again, as every pass used to."""
    renders: list[int] = []
    read = SyntheticSource.read

    def counted(self: SyntheticSource) -> NDArray[np.uint8] | None:
        frame = read(self)
        if frame is not None:
            renders.append(1)
        return frame

    monkeypatch.setattr(SyntheticSource, "read", counted)
    key = f"stillpoint/replay{int(replay_mb * 100)}/raw"
    got: list[tuple[bytes, FrameHeader]] = []
    service_transport.subscribe(
        key, lambda msg: got.append((msg.payload, parse_header(msg.attachment)))
    )
    tap = Tap(service_transport, key)
    n, fps = 4, 25.0
    config = _rolling_shutter(key, n, fps, loop=True, max_frames=3 * n, replay_mb=replay_mb)
    report = publish(config, transport=client_transport)
    assert report.frames == 3 * n and len(renders) == rendered
    assert wait_until(lambda: len(got) == 3 * n and len(tap.batches()) == report.imu_batches)
    payloads = [p for p, _ in got]
    assert payloads[n : 2 * n] == payloads[:n] == payloads[2 * n :]  # the same pictures
    assert [h.index for _, h in got] == list(range(3 * n))
    ts = np.array([h.ts for _, h in got], dtype=np.float64)
    # frames 1 / fps apart within a pass; each pass continues the clock by the clip's
    # duration on the IMU's clock (its samples run past the last frame's last row)
    passes = ts.reshape(3, n)
    assert np.allclose(np.diff(passes, axis=1), 1.0 / fps, atol=1e-6)
    assert np.allclose(passes[1:] - passes[:-1], passes[1, 0] - passes[0, 0], atol=1e-6)
    assert passes[1, 0] - passes[0, 0] >= n / fps
    assert report.imu_batches % 3 == 0, "every pass sends the same IMU batches"
    first = tap.batches()[: report.imu_batches // 3]
    assert report.imu_samples == 3 * sum(b.t_rel.shape[0] for b in first)
