"""A corpus of generated malformed (and barely valid) frames, played against a live feed
over real zenoh: every field of the attachment with every JSON type, sizes, depths,
encodings, truncated and mutated JPEGs, raw frames of wrong sizes and strides.

Invariants, case by case (lock-step, so nothing is dropped): the case is either
processed or counted under exactly the reason the pure decoder gives; no stage crashes,
no thread dies; after the corpus the next good frame is processed."""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from service.engine.config import EngineConfig, Method
from service.feeds import FeedManager, MemoryStore
from service.feeds.models import FeedSpec, FeedState, FeedStats
from service.sim.synthetic import SyntheticClip
from service.transport import FrameEncoding, Transport, WireError, decode_frame
from service.transport.wire import DecodeLimits, encode_frame
from tests.fixtures import FeedClient, wait_until

W, H = 320, 180
POLICY = {"size_change_frames": 10_000, "max_pixels": 1920 * 1080}
LIMITS = DecodeLimits(max_pixels=POLICY["max_pixels"])


@dataclass(frozen=True)
class Case:
    name: str
    payload: bytes
    encoding: str
    attachment: bytes | None


def _deep(n: int) -> object:
    value: object = 1
    for _ in range(n):
        value = [value]
    return value


VALUES: list[object] = [
    None, True, False, 0, -1, 1, 7, 2**31, 2**63 - 1, 2**63, -(2**63) - 1, 10**400,
    1.5, -0.0, 1e308, 1e-320, "1", "", "x" * 300, [], {}, [1], {"a": 1},
    _deep(3), _deep(9), _deep(900),
]  # fmt: skip
FIELDS = ("index", "ts", "width", "height", "stride")


def _patch_sof(data: bytes, width: int, height: int) -> bytes:
    buf = bytearray(data)
    pos = buf.index(b"\xff\xc0")
    buf[pos + 5 : pos + 7] = height.to_bytes(2, "big")
    buf[pos + 7 : pos + 9] = width.to_bytes(2, "big")
    return bytes(buf)


def corpus(image: NDArray[np.uint8]) -> list[Case]:
    rng = np.random.default_rng(2026)
    jpeg = encode_frame(image).payload
    bgr = encode_frame(image, FrameEncoding.BGR8)
    gray = encode_frame(image, FrameEncoding.GRAY8)
    i420 = encode_frame(image, FrameEncoding.I420)
    cases: list[Case] = []
    add = cases.append
    # every attachment field x every JSON type x three encodings
    for base_name, base in (("jpeg", (jpeg, "image/jpeg")), ("bgr8", (bgr.payload, bgr.encoding)),
                            ("gray8", (gray.payload, gray.encoding))):  # fmt: skip
        header = {"width": W, "height": H} if base_name != "jpeg" else {}
        for field in FIELDS:
            for i, value in enumerate(VALUES):
                try:
                    text = json.dumps({**header, field: value})
                except (ValueError, RecursionError):  # json.dumps itself refuses
                    continue
                add(Case(f"{base_name}:{field}={i}", base[0], base[1], text.encode()))
    # attachment bytes that are not a JSON object, or hostile JSON
    raw_attachments = [
        b"{",
        b"}",
        b"null",
        b"[]",
        b'"x"',
        b"1",
        b"\xff\xfe",
        b"\x00" * 10,
        b"{}" * 3,
        json.dumps({"index": 1}).encode("utf-16"),
        b'{"ts": NaN}',
        b'{"ts": Infinity}',
        b'{"ts": -Infinity}',
        b'{"ts": 1e999}',
        b'{"index": 1, "index": "two"}',
        b'{"s": "[[[[[[[[[[[[[[["}',
        b'{"s": "\\ud800"}',
        b'{"a": ' + b"[" * 8 + b"]" * 8 + b"}",
        b'{"a": ' + b"[" * 50 + b"]" * 50 + b"}",
        b"[" * 5000,
        b" " * 4097,
        b'{"pad": "' + b"x" * 4090 + b'"}',
        b'{"index": 0' + b"0" * 30 + b"}",
        b'{"ts": 1' + b"0" * 400 + b".5}",
        b'{"ts": 0.' + b"1" * 70 + b"}",
    ]
    for i, attachment in enumerate(raw_attachments):
        add(Case(f"attachment-bytes-{i}", jpeg, "image/jpeg", attachment))
    # encodings
    encodings = [
        "", "zenoh/bytes", "application/octet-stream", "image/jpeg", "IMAGE/JPEG",
        "image/jpeg;q=90", "image/png", "video/raw", "video/raw;", "video/raw;rgb24",
        "video/raw;BGR8", "video/raw;gray8;extra", "text/plain", "x" * 200, "video/raw;i420",
    ]  # fmt: skip
    for i, encoding in enumerate(encodings):
        add(Case(f"encoding-{i}", jpeg, encoding, None))
    # JPEG payloads: empty, truncated, garbage, mutated, lying headers
    add(Case("empty", b"", "image/jpeg", None))
    add(Case("one-byte", b"\xff", "image/jpeg", None))
    add(Case("soi-only", b"\xff\xd8", "image/jpeg", None))
    for cut in np.linspace(4, len(jpeg) - 1, 24).astype(int):
        add(Case(f"truncated-{cut}", jpeg[:cut], "image/jpeg", None))
    for seed in range(12):
        junk = rng.integers(0, 256, int(rng.integers(1, 4000)), dtype=np.uint8).tobytes()
        add(Case(f"random-{seed}", junk, "image/jpeg", None))
        add(Case(f"soi-random-{seed}", b"\xff\xd8" + junk, "image/jpeg", None))
    for i in range(40):
        buf = bytearray(jpeg)
        for _ in range(int(rng.integers(1, 6))):
            buf[int(rng.integers(0, len(buf)))] = int(rng.integers(0, 256))
        add(Case(f"mutated-{i}", bytes(buf), "image/jpeg", None))
    for w, h in ((0, 0), (1, 1), (8, 8), (15, 180), (W, 0), (8192, 8192), (65535, 65535),
                 (4096, 4096), (1920, 1080), (1921, 1080), (W * 2, H), (W, H)):  # fmt: skip
        add(Case(f"sof-{w}x{h}", _patch_sof(jpeg, w, h), "image/jpeg", None))
        add(Case(f"sof-padded-{w}x{h}", _patch_sof(jpeg, w, h) + bytes(60_000), "image/jpeg", None))
    tiny = encode_frame(np.full((16, 16, 3), 90, np.uint8)).payload  # a few hundred bytes
    for w, h in ((1920, 1080), (1280, 720), (640, 480)):
        add(Case(f"tiny-claims-{w}x{h}", _patch_sof(tiny, w, h), "image/jpeg", None))
    add(Case("jpeg-trailing-garbage", jpeg + b"garbage", "image/jpeg", None))
    add(Case("jpeg-trailing-zeros", jpeg + bytes(64), "image/jpeg", None))
    add(Case("jpeg-leading-garbage", b"\x00" + jpeg, "image/jpeg", None))
    # raw frames: sizes, strides, odd I420, budgets
    for name, enc in (("bgr8", bgr), ("gray8", gray), ("i420", i420)):
        for delta in (-1, 1, -W, W * 3, -len(enc.payload) + 1):
            payload = enc.payload[:delta] if delta < 0 else enc.payload + bytes(delta)
            add(Case(f"{name}-size{delta:+d}", payload, enc.encoding, enc.attachment))
        for hdr in (
            {"width": W, "height": H, "stride": 1},
            {"width": W, "height": H, "stride": -5},
            {"width": W + 1, "height": H},
            {"width": W, "height": H + 1},
            {"width": 1, "height": 1},
            {"width": 16, "height": 16},
            {"width": 2000, "height": 2000},
            {"width": 8193, "height": 1},
            {"width": W, "height": H, "stride": 10**6},
            {"height": H},
            {"width": W},
        ):
            add(
                Case(
                    f"{name}-hdr-{sorted(hdr.items())}",
                    enc.payload,
                    enc.encoding,
                    json.dumps(hdr).encode(),
                )
            )
    add(Case("gray8-16x16", bytes(256), "video/raw;gray8", b'{"width": 16, "height": 16}'))
    add(Case("gray8-1x1", bytes(1), "video/raw;gray8", b'{"width": 1, "height": 1}'))
    add(Case("i420-odd", bytes(9 * 8 * 3 // 2), "video/raw;i420", b'{"width": 9, "height": 8}'))
    return cases


def expected(case: Case) -> str:
    """'processed' or the rejection reason, from the pure decoder and the size rule."""
    try:
        frame = decode_frame(case.payload, case.encoding, case.attachment, LIMITS)
    except WireError as exc:
        return exc.reason.value
    return "processed" if (frame.width, frame.height) == (W, H) else "size_change"


def _outcome_counts(stats: FeedStats) -> Counter[str]:
    counts = Counter({"processed": stats.frames_processed})
    for key, value in stats.counters.items():
        if key.startswith("rejected_"):
            counts[key.removeprefix("rejected_")] = value
    return counts


@pytest.fixture()
def image(small_clip: SyntheticClip) -> NDArray[np.uint8]:
    frame = small_clip.frame(0)
    assert frame.shape == (H, W, 3)
    return np.asarray(cv2.resize(frame, (W, H)), dtype=np.uint8)


@pytest.fixture()
def manager(service_transport: Transport) -> Iterator[FeedManager]:
    with FeedManager(service_transport, MemoryStore()) as mgr:
        yield mgr


def test_malformed_corpus_against_a_live_feed(
    manager: FeedManager, client_transport: Transport, image: NDArray[np.uint8]
) -> None:
    cases = corpus(image)
    assert len(cases) >= 500, len(cases)
    spec = manager.create(
        FeedSpec(id="corpus", engine=EngineConfig(method=Method.RAW), input=POLICY)
    )
    client = FeedClient(client_transport, spec, watch_frames=False)
    client.connect(image, 0, frames=False)
    mismatches: list[str] = []
    tally: Counter[str] = Counter()
    for case in cases:
        before = manager.stats("corpus")
        client.put_raw(case.payload, case.encoding, case.attachment)

        def settled(prev: FeedStats = before) -> bool:
            s = manager.stats("corpus")
            done = s.frames_processed + s.frames_rejected + s.frames_dropped
            return s.frames_received == prev.frames_received + 1 and done == s.frames_received

        assert wait_until(settled, timeout_s=20.0), case.name
        after = manager.stats("corpus")
        diff = _outcome_counts(after) - _outcome_counts(before)
        got = next(iter(diff)) if len(diff) == 1 else repr(dict(diff))
        want = expected(case)
        tally[got] += 1
        if got != want:
            mismatches.append(f"{case.name}: live {got}, decoder {want}")
    assert not mismatches, "\n".join(mismatches[:20])
    stats = manager.stats("corpus")
    print(f"{len(cases)} cases: {dict(sorted(tally.items()))}")
    assert stats.frames_dropped == 0
    assert stats.counters["stage_crashes"] == 0 and stats.counters["stage_restarts"] == 0
    assert stats.counters["engine_errors"] == 0 and stats.counters["ingest_errors"] == 0
    assert stats.alive and manager.workers_alive() == {"corpus": True}
    assert stats.frames_rejected >= 400 and len(tally) >= 8, tally
    # the next good frame is processed
    metas = len(client.metas)
    meta = client.step(image, 10_000)
    assert meta.source_index == 10_000 and len(client.metas) == metas + 1
    assert manager.stats("corpus").state is FeedState.RUNNING
