"""Recording a stabilized feed: frames to a video file, every meta to a CSV row.

Subscribes to ``<prefix>/stabilized`` and ``<prefix>/meta`` (prefix ``stillpoint/<feed>``
unless given), writes the frames with :class:`~service.media.video.VideoSink` (frames of
another size than the first are resized to it) and one CSV row per meta message (columns:
:data:`CSV_COLUMNS`; the 3x3 warp flattened row-major as h00..h22, the corner
displacements as dx0, dy0 .. dx3, dy3 for TL, TR, BR, BL). Used by
``python -m clients.recorder``.
"""

from __future__ import annotations

import csv
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from service.media.tables import WARP_KEYS, warp_columns
from service.media.video import VideoSink
from service.transport import (
    FrameMeta,
    Message,
    Transport,
    WireError,
    ZenohOptions,
    decode_frame,
)
from service.transport.config import DEFAULT_ENDPOINT

log = logging.getLogger(__name__)

CORNER_KEYS = ("dx{k}", "dy{k}")
"""Corner displacement columns of the recorder CSV (TL, TR, BR, BL)."""
META_COLUMNS = (
    "index",
    "source_index",
    "source_ts",
    "received_ts",
    "width",
    "height",
    "lock",
    "registration_ok",
    "reference_reset",
    "correction_px",
    "short_inliers",
    "reg_inliers",
    "engine_ms",
    "latency_ms",
    "mpvd",
)
"""The meta fields the CSV keeps, in the order of :data:`CSV_COLUMNS`."""
CSV_COLUMNS = (
    *META_COLUMNS[:4],
    "recorded_ts",
    *META_COLUMNS[4:],
    *WARP_KEYS,
    *(key.format(k=k) for k in range(4) for key in CORNER_KEYS),
)
QUEUE_FRAMES = 64


@dataclass(frozen=True)
class RecorderConfig:
    """What to record. ``csv_path`` None: the mp4 path with a .csv suffix."""

    feed: str
    output: Path
    prefix: str | None = None
    csv_path: Path | None = None
    fps: float = 25.0
    max_frames: int | None = None
    duration_s: float | None = None
    zenoh: ZenohOptions = field(default_factory=lambda: ZenohOptions(connect=(DEFAULT_ENDPOINT,)))

    @property
    def resolved_prefix(self) -> str:
        return self.prefix or f"stillpoint/{self.feed}"

    @property
    def resolved_csv(self) -> Path:
        return self.csv_path or self.output.with_suffix(".csv")


@dataclass(frozen=True)
class RecordReport:
    frames: int
    metas: int
    dropped: int  # frames the writer could not keep up with
    rejected: int  # undecodable frames or invalid meta
    seconds: float


def csv_row(meta: FrameMeta, recorded_ts: float) -> dict[str, Any]:
    """One CSV row (keys = CSV_COLUMNS) for ``meta``."""
    fields = meta.model_dump(include=set(META_COLUMNS))
    row: dict[str, Any] = {key: fields[key] for key in META_COLUMNS}
    row["recorded_ts"] = recorded_ts
    row["registration_ok"] = int(meta.registration_ok)
    row["reference_reset"] = int(meta.reference_reset)
    row.update(warp_columns(meta.warp, meta.corners, CORNER_KEYS))
    return row


def record(
    config: RecorderConfig,
    *,
    stop: threading.Event | None = None,
    transport: Transport | None = None,
    ready: threading.Event | None = None,
) -> RecordReport:
    """Record until ``max_frames`` frames, ``duration_s`` or ``stop``.

    ``ready`` is set once the subscriptions are declared.
    """
    stop = stop or threading.Event()
    frames: queue.Queue[Message] = queue.Queue(maxsize=QUEUE_FRAMES)
    metas: queue.Queue[Message] = queue.Queue()
    dropped = 0

    def on_frame(msg: Message) -> None:
        nonlocal dropped
        try:
            frames.put_nowait(msg)
        except queue.Full:
            dropped += 1

    own = transport is None
    t = transport if transport is not None else Transport(config.zenoh)
    writer = VideoSink(config.output, config.fps)
    n_frames = n_metas = rejected = 0
    last_frame = last_meta = -1
    start = time.perf_counter()
    config.resolved_csv.parent.mkdir(parents=True, exist_ok=True)
    with config.resolved_csv.open("w", newline="", encoding="utf-8") as fh:
        table = csv.DictWriter(fh, fieldnames=CSV_COLUMNS)
        table.writeheader()

        def drain_metas(timeout: float = 0.0) -> None:
            nonlocal n_metas, rejected, last_meta
            while True:
                try:
                    m = metas.get(timeout=timeout) if timeout > 0 else metas.get_nowait()
                except queue.Empty:
                    return
                try:
                    meta = FrameMeta.from_json_bytes(m.payload)
                    table.writerow(csv_row(meta, m.received))
                    n_metas += 1
                    last_meta = max(last_meta, meta.index)
                except (ValidationError, IndexError):
                    rejected += 1
                if timeout > 0:
                    return

        try:
            t.open()
            subs = [
                t.subscribe(f"{config.resolved_prefix}/stabilized", on_frame),
                t.subscribe(f"{config.resolved_prefix}/meta", metas.put),
            ]
            if ready is not None:
                ready.set()
            while not stop.is_set():
                if config.max_frames is not None and n_frames >= config.max_frames:
                    break
                if (
                    config.duration_s is not None
                    and time.perf_counter() - start > config.duration_s
                ):
                    break
                drain_metas()  # meta first: small, and the CSV should not lag
                try:
                    msg = frames.get(timeout=0.1)
                except queue.Empty:
                    continue
                try:
                    frame = decode_frame(msg.payload, msg.encoding, msg.attachment)
                except WireError as exc:
                    rejected += 1
                    log.warning("recorder: bad frame: %s", exc)
                    continue
                writer.write(frame.image)
                n_frames += 1
                if frame.header.index is not None:
                    last_frame = max(last_frame, frame.header.index)
            # a frame's meta is published just after it: wait for the last ones (<= 1 s)
            grace = time.monotonic() + 1.0
            while last_meta < last_frame and time.monotonic() < grace:
                drain_metas(timeout=0.05)
            for sub in subs:
                sub.close()
            drain_metas()
        finally:
            writer.close()
            if own:
                t.close()
    return RecordReport(n_frames, n_metas, dropped, rejected, time.perf_counter() - start)
