"""Wire codec: round trips and every rejection rule of docs/WIRE.md."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from service.transport import wire
from service.transport.wire import (
    MAX_DIMENSION,
    FrameEncoding,
    RejectReason,
    WireError,
    decode_frame,
    encode_frame,
    jpeg_dimensions,
)


@pytest.fixture(scope="module")
def image() -> NDArray[np.uint8]:
    """(48, 64, 3) uint8 BGR, smooth so that JPEG is near-lossless."""
    y, x = np.mgrid[0:48, 0:64]
    img = np.stack([x * 4, y * 5, (x + y) * 2], axis=-1)
    return np.asarray(np.clip(img, 0, 255), dtype=np.uint8)


def _jpeg(img: NDArray[np.uint8]) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return bytes(buf.tobytes())


def _reason(payload: bytes, encoding: str, attachment: bytes | None = None) -> RejectReason:
    with pytest.raises(WireError) as info:
        decode_frame(payload, encoding, attachment)
    assert str(info.value).startswith(info.value.reason.value)
    return info.value.reason


def test_jpeg_round_trip_carries_header(image: NDArray[np.uint8]) -> None:
    enc = encode_frame(image, FrameEncoding.JPEG, jpeg_quality=95, index=7, ts=12.5)
    assert enc.encoding == "image/jpeg"
    out = decode_frame(enc.payload, enc.encoding, enc.attachment)
    assert out.encoding is FrameEncoding.JPEG
    assert out.image.shape == image.shape
    assert np.abs(out.image.astype(int) - image).mean() < 2.0
    assert (out.header.index, out.header.ts) == (7, 12.5)


def test_jpeg_decodes_as_luma_when_asked(image: NDArray[np.uint8]) -> None:
    """``gray=True``: the grey image a colour decode would give after BGR2GRAY (to within
    one level), at the same size and with the same header; raw formats ignore it."""
    enc = encode_frame(image, FrameEncoding.JPEG, jpeg_quality=95, index=3, ts=1.5)
    colour = decode_frame(enc.payload, enc.encoding, enc.attachment)
    luma = decode_frame(enc.payload, enc.encoding, enc.attachment, gray=True)
    assert luma.image.shape == (48, 64) and luma.image.dtype == np.uint8
    assert (luma.width, luma.height, luma.header) == (64, 48, colour.header)
    expected = cv2.cvtColor(colour.image, cv2.COLOR_BGR2GRAY).astype(int)
    assert np.abs(luma.image.astype(int) - expected).max() <= 1
    raw = encode_frame(image, FrameEncoding.BGR8)
    same = decode_frame(raw.payload, raw.encoding, raw.attachment, gray=True)
    np.testing.assert_array_equal(same.image, image)


@pytest.mark.parametrize("encoding", ["zenoh/bytes", "application/octet-stream", "image/jpeg"])
def test_plain_jpeg_without_attachment_is_accepted(image: NDArray[np.uint8], encoding: str) -> None:
    out = decode_frame(_jpeg(image), encoding, None)
    assert out.image.shape == (48, 64, 3)
    assert out.header == wire.FrameHeader()


@pytest.mark.parametrize("fmt", [FrameEncoding.GRAY8, FrameEncoding.BGR8])
def test_raw_round_trip_is_exact(image: NDArray[np.uint8], fmt: FrameEncoding) -> None:
    enc = encode_frame(image, fmt, index=1)
    assert enc.encoding == f"video/raw;{fmt.value}"
    out = decode_frame(enc.payload, enc.encoding, enc.attachment)
    expected = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if fmt is FrameEncoding.GRAY8 else image
    np.testing.assert_array_equal(out.image, expected)


def test_i420_round_trip(image: NDArray[np.uint8]) -> None:
    enc = encode_frame(image, FrameEncoding.I420)
    assert len(enc.payload) == 64 * 48 * 3 // 2
    out = decode_frame(enc.payload, enc.encoding, enc.attachment)
    assert out.image.shape == image.shape
    assert np.abs(out.image.astype(int) - image).mean() < 4.0  # chroma subsampling


def test_raw_with_row_padding(image: NDArray[np.uint8]) -> None:
    stride = 64 * 3 + 16
    padded = np.zeros((48, stride), np.uint8)
    padded[:, : 64 * 3] = image.reshape(48, -1)
    header = json.dumps({"width": 64, "height": 48, "stride": stride}).encode()
    out = decode_frame(padded.tobytes(), "video/raw;bgr8", header)
    np.testing.assert_array_equal(out.image, image)


def test_i420_with_row_padding(image: NDArray[np.uint8]) -> None:
    planes = cv2.cvtColor(image, cv2.COLOR_BGR2YUV_I420).reshape(-1)
    y, u, v = planes[: 64 * 48], planes[64 * 48 : 64 * 48 + 32 * 24], planes[64 * 48 + 32 * 24 :]
    stride = 80
    y_pad = np.zeros((48, stride), np.uint8)
    y_pad[:, :64] = y.reshape(48, 64)
    u_pad = np.zeros((24, stride // 2), np.uint8)
    u_pad[:, :32] = u.reshape(24, 32)
    v_pad = np.zeros((24, stride // 2), np.uint8)
    v_pad[:, :32] = v.reshape(24, 32)
    payload = y_pad.tobytes() + u_pad.tobytes() + v_pad.tobytes()
    header = json.dumps({"width": 64, "height": 48, "stride": stride}).encode()
    out = decode_frame(payload, "video/raw;i420", header)
    np.testing.assert_array_equal(
        out.image, cv2.cvtColor(planes.reshape(72, 64), cv2.COLOR_YUV2BGR_I420)
    )


def test_jpeg_dimensions_reads_the_frame_header(image: NDArray[np.uint8]) -> None:
    assert jpeg_dimensions(_jpeg(image)) == (64, 48)


# ---- rejections ---------------------------------------------------------------------
def test_empty_payload() -> None:
    assert _reason(b"", "image/jpeg") is RejectReason.EMPTY


def test_too_large_payload(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(wire, "MAX_PAYLOAD_BYTES", 1000)
    assert _reason(b"\xff\xd8" + b"\0" * 2000, "image/jpeg") is RejectReason.TOO_LARGE


@pytest.mark.parametrize("encoding", ["image/png", "video/raw;rgb565", "video/raw", "text/plain"])
def test_unknown_encoding(image: NDArray[np.uint8], encoding: str) -> None:
    assert _reason(_jpeg(image), encoding) is RejectReason.UNKNOWN_ENCODING


def test_garbage_is_not_jpeg() -> None:
    garbage = np.random.default_rng(1).integers(0, 256, 5000, dtype=np.uint8).tobytes()
    assert _reason(b"\x00" + garbage, "image/jpeg") is RejectReason.NOT_JPEG


def test_garbage_after_soi_is_undecodable() -> None:
    garbage = np.random.default_rng(2).integers(0, 256, 5000, dtype=np.uint8).tobytes()
    assert _reason(b"\xff\xd8" + b"\x12" + garbage, "image/jpeg") is RejectReason.UNDECODABLE


@pytest.mark.parametrize("keep", [0.3, 0.7, 0.98])
def test_truncated_jpeg(image: NDArray[np.uint8], keep: float) -> None:
    data = _jpeg(image)
    assert _reason(data[: int(len(data) * keep)], "image/jpeg") is RejectReason.TRUNCATED_JPEG


def test_truncated_inside_header(image: NDArray[np.uint8]) -> None:
    assert _reason(_jpeg(image)[:30], "image/jpeg") is RejectReason.TRUNCATED_JPEG


def test_corrupt_scan_data_is_rejected(image: NDArray[np.uint8]) -> None:
    data = bytearray(_jpeg(image))
    sos = data.index(b"\xff\xda")
    data[sos + 2 : sos + 4] = b"\x00\x01"  # impossible SOS segment length
    reason = _reason(bytes(data), "image/jpeg")
    assert reason in (RejectReason.UNDECODABLE, RejectReason.TRUNCATED_JPEG)


def _patch_sof(data: bytes, width: int, height: int) -> bytes:
    buf = bytearray(data)
    pos = buf.index(b"\xff\xc0")
    buf[pos + 5 : pos + 7] = height.to_bytes(2, "big")
    buf[pos + 7 : pos + 9] = width.to_bytes(2, "big")
    return bytes(buf)


@pytest.mark.parametrize(("w", "h"), [(0, 48), (64, 0), (MAX_DIMENSION + 1, 48), (65535, 65535)])
def test_jpeg_zero_or_huge_dimensions(image: NDArray[np.uint8], w: int, h: int) -> None:
    assert _reason(_patch_sof(_jpeg(image), w, h), "image/jpeg") is RejectReason.BAD_DIMENSIONS


@pytest.mark.parametrize(
    ("w", "h", "stride"), [(0, 10, None), (10, 0, None), (MAX_DIMENSION + 1, 2, None), (10, 10, 5)]
)
def test_raw_bad_dimensions(w: int, h: int, stride: int | None) -> None:
    header = {"width": w, "height": h} | ({} if stride is None else {"stride": stride})
    reason = _reason(b"\0" * 100, "video/raw;gray8", json.dumps(header).encode())
    assert reason is RejectReason.BAD_DIMENSIONS


def test_odd_i420_size() -> None:
    header = json.dumps({"width": 9, "height": 8}).encode()
    assert _reason(b"\0" * 108, "video/raw;i420", header) is RejectReason.BAD_DIMENSIONS


@pytest.mark.parametrize("delta", [-1, 1, -64 * 3])
def test_raw_size_mismatch(image: NDArray[np.uint8], delta: int) -> None:
    enc = encode_frame(image, FrameEncoding.BGR8)
    payload = enc.payload[:delta] if delta < 0 else enc.payload + b"\0" * delta
    assert _reason(payload, enc.encoding, enc.attachment) is RejectReason.SIZE_MISMATCH


@pytest.mark.parametrize(
    "attachment",
    [
        b"not json",
        b"\xff\xfe",
        b"[1, 2]",
        b'{"index": "seven"}',
        b'{"index": true}',
        b'{"ts": "now"}',
        b'{"ts": NaN}',
        b'{"width": 1.5, "height": 2}',
        b'{"pad": "' + b"x" * 5000 + b'"}',
    ],
)
def test_bad_attachment(image: NDArray[np.uint8], attachment: bytes) -> None:
    assert _reason(_jpeg(image), "image/jpeg", attachment) is RejectReason.BAD_ATTACHMENT


def test_raw_without_dimensions() -> None:
    assert _reason(b"\0" * 100, "video/raw;gray8", None) is RejectReason.BAD_ATTACHMENT


def test_unknown_attachment_fields_are_ignored(image: NDArray[np.uint8]) -> None:
    out = decode_frame(_jpeg(image), "image/jpeg", b'{"index": 3, "camera": "north"}')
    assert out.header.index == 3


def test_encode_refuses_odd_i420() -> None:
    with pytest.raises(ValueError, match="even"):
        encode_frame(np.zeros((9, 8, 3), np.uint8), FrameEncoding.I420)
