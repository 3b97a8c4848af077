"""The wire decoder is total: property-based fuzzing finds no input that raises anything
but WireError, and the cost limits hold before any pixel buffer is allocated."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.transport.wire import (
    MAX_ATTACHMENT_DEPTH,
    MIN_DIMENSION,
    DecodeLimits,
    RejectReason,
    WireError,
    decode_frame,
    parse_header,
)

ENCODINGS = [
    "image/jpeg",
    "zenoh/bytes",
    "",
    "video/raw;gray8",
    "video/raw;bgr8",
    "video/raw;i420",
    "image/png",
    "video/raw;",
    "IMAGE/JPEG; q=1",
]

_json_scalars = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(10**30), max_value=10**30)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=20)
)
_json = st.recursive(
    _json_scalars,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=20,
)
_header_fields = st.fixed_dictionaries(
    {},
    optional={
        "index": _json,
        "ts": _json,
        "width": st.integers(-5, 20000) | _json,
        "height": st.integers(-5, 20000) | _json,
        "stride": st.integers(-5, 70000) | _json,
    },
)


def _tiny_jpeg() -> bytes:
    ok, buf = cv2.imencode(".jpg", np.full((32, 48, 3), 128, np.uint8))
    assert ok
    return bytes(buf.tobytes())


TINY_JPEG = _tiny_jpeg()


def _decode_or_reject(payload: bytes, encoding: str, attachment: bytes | None) -> None:
    try:
        frame = decode_frame(payload, encoding, attachment, DecodeLimits(max_pixels=64 * 64 * 4))
    except WireError as exc:
        assert isinstance(exc.reason, RejectReason)
        return
    assert frame.image.dtype == np.uint8
    assert min(frame.width, frame.height) >= MIN_DIMENSION


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    payload=st.binary(max_size=3000),
    encoding=st.sampled_from(ENCODINGS),
    attachment=st.none() | st.binary(max_size=300),
)
def test_random_bytes_only_raise_wire_error(
    payload: bytes, encoding: str, attachment: bytes | None
) -> None:
    _decode_or_reject(payload, encoding, attachment)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(fields=_header_fields, encoding=st.sampled_from(ENCODINGS), size=st.integers(0, 5000))
def test_structured_attachments_only_raise_wire_error(
    fields: dict[str, object], encoding: str, size: int
) -> None:
    attachment = json.dumps(fields).encode()
    payload = TINY_JPEG if encoding in ("image/jpeg", "") and size % 2 else bytes(size)
    _decode_or_reject(payload, encoding, attachment)


@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_mutated_jpeg_only_raises_wire_error(data: st.DataObject) -> None:
    buf = bytearray(TINY_JPEG)
    for _ in range(data.draw(st.integers(1, 8))):
        pos = data.draw(st.integers(0, len(buf) - 1))
        buf[pos] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(1, len(buf)))
    _decode_or_reject(bytes(buf[:cut]), "image/jpeg", None)


@pytest.mark.parametrize(
    "attachment",
    [
        b"[" * 1000 + b"]" * 1000,
        b'{"a":' * 500 + b"1" + b"}" * 500,
        json.dumps({"ts": 10**400}).encode(),
        json.dumps({"index": 10**400}).encode(),
        json.dumps({"index": 2**63}).encode(),
        b'{"ts": 1e999}',
        b'{"ts": -Infinity}',
        b'{"ts": 0.' + b"1" * 200 + b"}",
        b'{"index": 1' + b"0" * 5000 + b"}",
    ],
)
def test_hostile_attachments_are_bad_attachment(attachment: bytes) -> None:
    with pytest.raises(WireError) as info:
        parse_header(attachment)
    assert info.value.reason is RejectReason.BAD_ATTACHMENT


def test_depth_limit_is_exact() -> None:
    ok = b'{"x":' + b"[" * (MAX_ATTACHMENT_DEPTH - 1) + b"]" * (MAX_ATTACHMENT_DEPTH - 1) + b"}"
    assert parse_header(ok).index is None
    with pytest.raises(WireError):
        parse_header(b'{"x":' + b"[" * MAX_ATTACHMENT_DEPTH + b"]" * MAX_ATTACHMENT_DEPTH + b"}")
    # brackets inside strings do not count
    assert parse_header(json.dumps({"s": "[" * 100}).encode()).index is None


def _patch_sof(data: bytes, width: int, height: int) -> bytes:
    buf = bytearray(data)
    pos = buf.index(b"\xff\xc0")
    buf[pos + 5 : pos + 7] = height.to_bytes(2, "big")
    buf[pos + 7 : pos + 9] = width.to_bytes(2, "big")
    return bytes(buf)


def test_small_jpeg_claiming_8k_is_refused_before_decoding() -> None:
    """The report's 51 KB JPEG whose header says 8192x8192: refused by the budget (and
    with a larger budget by the plausibility check), never decoded."""
    data = _patch_sof(TINY_JPEG, 8192, 8192) + b"\0" * 51_000
    with pytest.raises(WireError) as info:
        decode_frame(data, "image/jpeg")
    assert info.value.reason is RejectReason.OVER_BUDGET
    with pytest.raises(WireError) as info:
        decode_frame(data, "image/jpeg", None, DecodeLimits(max_pixels=8192 * 8192))
    assert info.value.reason is RejectReason.IMPLAUSIBLE_SIZE


def test_budget_applies_to_raw_frames() -> None:
    header = json.dumps({"width": 4000, "height": 3000}).encode()
    with pytest.raises(WireError) as info:
        decode_frame(bytes(4000 * 3000), "video/raw;gray8", header)
    assert info.value.reason is RejectReason.OVER_BUDGET


@pytest.mark.parametrize(("w", "h"), [(1, 1), (MIN_DIMENSION - 1, 64), (64, 2)])
def test_tiny_frames_are_bad_dimensions(w: int, h: int) -> None:
    header = json.dumps({"width": w, "height": h}).encode()
    with pytest.raises(WireError) as info:
        decode_frame(bytes(w * h), "video/raw;gray8", header)
    assert info.value.reason is RejectReason.BAD_DIMENSIONS
