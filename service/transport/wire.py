"""The frame and meta wire format (the spec is ``docs/WIRE.md``).

Pure: numpy + OpenCV, no zenoh. :func:`decode_frame` turns a received payload, its
encoding string and its attachment into a :class:`DecodedFrame`, or raises
:class:`WireError` with a :class:`RejectReason`; it never raises anything else for bad
content. :func:`encode_frame` is its inverse for publishers and for the service's
stabilized output.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray


class FrameEncoding(StrEnum):
    """Payload encoding of a published frame (see docs/WIRE.md)."""

    JPEG = "jpeg"
    GRAY8 = "gray8"
    BGR8 = "bgr8"
    I420 = "i420"


MAX_DIMENSION = 8192
"""Largest accepted width or height, px (both sides; 8K UHD fits)."""
MIN_DIMENSION = 16
"""Smallest accepted width or height, px (the engine needs a few tracking windows)."""
DEFAULT_MAX_PIXELS = 4096 * 2160
"""Default pixel budget of a frame (DCI 4K fits; per feed: ``FeedSpec.input.max_pixels``)."""
MAX_PAYLOAD_BYTES = 256 * 1024 * 1024
"""Largest accepted payload, bytes (a BGR8 8192 x 8192 frame is 192 MiB)."""
MAX_ATTACHMENT_BYTES = 4096
MAX_ATTACHMENT_DEPTH = 8
"""Deepest nesting of arrays/objects accepted in an attachment."""
MAX_INT_DIGITS = 19
"""Longest integer literal accepted in an attachment (|n| < 2**63 is also checked)."""
MAX_FLOAT_CHARS = 64
"""Longest number literal with a fraction or exponent accepted in an attachment."""
JPEG_MIN_BITS_PER_BLOCK = 1
"""Plausibility: every 8x8 luma block of a Huffman-coded JPEG costs at least one bit (its
DC code), so a payload under ``pixels / 64 / 8`` bytes cannot hold the claimed image."""

JPEG_ENCODINGS = frozenset({"image/jpeg", "zenoh/bytes", "application/octet-stream", ""})
"""Encodings decoded as JPEG. Plain-JPEG camera publishers that set no encoding send
``zenoh/bytes`` (zenoh's default) and work unchanged."""
RAW_ENCODING = "video/raw"
_RAW_FORMATS = frozenset(
    {FrameEncoding.GRAY8.value, FrameEncoding.BGR8.value, FrameEncoding.I420.value}
)


class RejectReason(StrEnum):
    """Why a payload was refused (the label of the feed's rejection counters)."""

    EMPTY = "empty"
    TOO_LARGE = "too_large"
    UNKNOWN_ENCODING = "unknown_encoding"
    BAD_ATTACHMENT = "bad_attachment"
    NOT_JPEG = "not_jpeg"
    TRUNCATED_JPEG = "truncated_jpeg"
    UNDECODABLE = "undecodable"
    BAD_DIMENSIONS = "bad_dimensions"
    OVER_BUDGET = "over_budget"
    IMPLAUSIBLE_SIZE = "implausible_size"
    SIZE_MISMATCH = "size_mismatch"
    SIZE_CHANGE = "size_change"  # not a wire rule: the feed's size-change policy (feeds.worker)


class WireError(ValueError):
    """A payload that does not follow docs/WIRE.md. ``reason`` says which rule it broke."""

    def __init__(self, reason: RejectReason, message: str) -> None:
        super().__init__(f"{reason.value}: {message}")
        self.reason = reason


@dataclass(frozen=True, slots=True)
class DecodeLimits:
    """What one frame may cost, checked before any pixel buffer is allocated.

    max_pixels: width * height budget (px); min_side: smallest width or height (px).
    """

    max_pixels: int = DEFAULT_MAX_PIXELS
    min_side: int = MIN_DIMENSION


DEFAULT_LIMITS = DecodeLimits()


@dataclass(frozen=True, slots=True)
class FrameHeader:
    """What the attachment carries. All fields optional on input (see docs/WIRE.md).

    index: source frame index (monotonic per publisher).
    ts: source timestamp, seconds since the Unix epoch (float).
    width, height: px; stride: bytes per row of the first plane (raw encodings only).
    """

    index: int | None = None
    ts: float | None = None
    width: int | None = None
    height: int | None = None
    stride: int | None = None

    def to_bytes(self) -> bytes:
        data = {k: getattr(self, k) for k in ("index", "ts", "width", "height", "stride")}
        return json.dumps({k: v for k, v in data.items() if v is not None}).encode()


@dataclass(frozen=True, slots=True)
class DecodedFrame:
    """A validated frame.

    image: (H, W, 3) uint8 BGR, or (H, W) uint8 gray for GRAY8 and for a JPEG decoded with
    ``gray=True``. I420 arrives as BGR.
    encoding: the payload's encoding on the wire.
    header: the parsed attachment (an empty header for plain JPEG).
    """

    image: NDArray[np.uint8]
    encoding: FrameEncoding
    header: FrameHeader

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def height(self) -> int:
        return int(self.image.shape[0])


def encoding_string(encoding: FrameEncoding) -> str:
    """The zenoh encoding string of a frame encoding: ``image/jpeg`` or ``video/raw;<fmt>``."""
    if encoding is FrameEncoding.JPEG:
        return "image/jpeg"
    return f"{RAW_ENCODING};{encoding.value}"


def parse_encoding(encoding: str) -> FrameEncoding:
    """Map a zenoh encoding string to a :class:`FrameEncoding`; raises WireError."""
    enc = encoding.strip().lower()
    if enc in JPEG_ENCODINGS or enc.startswith("image/jpeg;"):
        return FrameEncoding.JPEG
    base, _, schema = enc.partition(";")
    if base == RAW_ENCODING and schema in _RAW_FORMATS:
        return FrameEncoding(schema)
    raise WireError(RejectReason.UNKNOWN_ENCODING, f"unsupported encoding {encoding!r}")


def _int_field(data: dict[str, Any], key: str) -> int | None:
    value = data.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int):
        raise WireError(RejectReason.BAD_ATTACHMENT, f"attachment {key!r} must be an integer")
    return value


def _json_depth_ok(text: str, limit: int) -> bool:
    """True when the arrays/objects of ``text`` nest at most ``limit`` deep (brackets
    inside strings do not count). Linear, no recursion: runs before ``json.loads``."""
    depth = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > limit:
                return False
        elif ch in "]}":
            depth -= 1
    return True


def _parse_int(literal: str) -> int:
    if len(literal.lstrip("-")) > MAX_INT_DIGITS:
        raise WireError(
            RejectReason.BAD_ATTACHMENT, f"attachment integer over {MAX_INT_DIGITS} digits"
        )
    value = int(literal)
    if not -(2**63) <= value < 2**63:
        raise WireError(RejectReason.BAD_ATTACHMENT, "attachment integer outside 64 bits")
    return value


def _parse_float(literal: str) -> float:
    if len(literal) > MAX_FLOAT_CHARS:
        raise WireError(
            RejectReason.BAD_ATTACHMENT, f"attachment number over {MAX_FLOAT_CHARS} characters"
        )
    value = float(literal)
    if not math.isfinite(value):
        raise WireError(RejectReason.BAD_ATTACHMENT, "attachment number is not finite")
    return value


def _parse_constant(literal: str) -> float:
    raise WireError(RejectReason.BAD_ATTACHMENT, f"attachment has {literal}, not JSON")


def parse_json_object(attachment: bytes | memoryview) -> dict[str, Any]:
    """The JSON object of a non-empty attachment, within the limits of docs/WIRE.md.

    Bounded: at most ``MAX_ATTACHMENT_BYTES`` of UTF-8, nesting at most
    ``MAX_ATTACHMENT_DEPTH``, integers of at most ``MAX_INT_DIGITS`` digits (64 bits),
    finite numbers only. Raises WireError(BAD_ATTACHMENT) for anything else (shared by the
    frame and the IMU attachments)."""
    if len(attachment) > MAX_ATTACHMENT_BYTES:
        raise WireError(RejectReason.BAD_ATTACHMENT, f"attachment over {MAX_ATTACHMENT_BYTES} B")
    try:
        text = bytes(attachment).decode("utf-8")
    except UnicodeDecodeError:
        raise WireError(RejectReason.BAD_ATTACHMENT, "attachment is not UTF-8") from None
    if not _json_depth_ok(text, MAX_ATTACHMENT_DEPTH):
        raise WireError(
            RejectReason.BAD_ATTACHMENT, f"attachment nests deeper than {MAX_ATTACHMENT_DEPTH}"
        )
    try:
        data = json.loads(
            text,
            parse_int=_parse_int,
            parse_float=_parse_float,
            parse_constant=_parse_constant,
        )
    except (json.JSONDecodeError, ValueError, RecursionError) as exc:
        if isinstance(exc, WireError):
            raise
        raise WireError(RejectReason.BAD_ATTACHMENT, f"attachment is not JSON: {exc}") from None
    if not isinstance(data, dict):
        raise WireError(RejectReason.BAD_ATTACHMENT, "attachment must be a JSON object")
    return data


def parse_header(attachment: bytes | None) -> FrameHeader:
    """Parse the JSON attachment; None or empty gives an empty header.

    Bounded as :func:`parse_json_object`. Raises WireError(BAD_ATTACHMENT) for anything
    else."""
    if not attachment:
        return FrameHeader()
    data = parse_json_object(attachment)
    ts = data.get("ts")
    if ts is not None and (isinstance(ts, bool) or not isinstance(ts, int | float)):
        raise WireError(RejectReason.BAD_ATTACHMENT, "attachment 'ts' must be a finite number")
    return FrameHeader(
        index=_int_field(data, "index"),
        ts=None if ts is None else float(ts),
        width=_int_field(data, "width"),
        height=_int_field(data, "height"),
        stride=_int_field(data, "stride"),
    )


def _check_dims(width: int, height: int, limits: DecodeLimits | None = None) -> None:
    """Sides within MAX_DIMENSION (and, with ``limits``, min side and pixel budget)."""
    low = 1 if limits is None else limits.min_side
    if not (low <= width <= MAX_DIMENSION and low <= height <= MAX_DIMENSION):
        raise WireError(
            RejectReason.BAD_DIMENSIONS,
            f"{width}x{height} outside {low}..{MAX_DIMENSION} px per side",
        )
    if limits is not None and width * height > limits.max_pixels:
        raise WireError(
            RejectReason.OVER_BUDGET,
            f"{width}x{height} is over the feed's budget of {limits.max_pixels} px",
        )


# JPEG start-of-frame markers (baseline, extended, progressive, lossless, arithmetic).
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def jpeg_dimensions(data: bytes | memoryview) -> tuple[int, int]:
    """(width, height) from a JPEG's SOF segment, without decoding; raises WireError.

    Walks the marker segments from SOI up to the first SOF, so a corrupt header is
    caught before any pixel buffer is allocated.
    """
    buf = memoryview(data)
    n = len(buf)
    if n < 4 or buf[0] != 0xFF or buf[1] != 0xD8:
        raise WireError(RejectReason.NOT_JPEG, "payload does not start with a JPEG SOI marker")
    pos = 2
    while pos + 4 <= n:
        if buf[pos] != 0xFF:
            raise WireError(RejectReason.UNDECODABLE, f"bad JPEG marker at byte {pos}")
        marker = buf[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # standalone markers
            pos += 2
            continue
        length = (buf[pos + 2] << 8) | buf[pos + 3]
        if length < 2:
            raise WireError(RejectReason.UNDECODABLE, f"bad JPEG segment length at byte {pos}")
        if marker in _SOF_MARKERS:
            if pos + 9 > n:
                break
            height = (buf[pos + 5] << 8) | buf[pos + 6]
            width = (buf[pos + 7] << 8) | buf[pos + 8]
            return width, height
        if marker in (0xDA, 0xD9):  # SOS / EOI before any SOF
            raise WireError(RejectReason.UNDECODABLE, "JPEG has no frame header before its scan")
        pos += 2 + length
    raise WireError(RejectReason.TRUNCATED_JPEG, "JPEG ends inside its header")


def _decode_jpeg(
    payload: bytes | memoryview, header: FrameHeader, limits: DecodeLimits, gray: bool = False
) -> DecodedFrame:
    width, height = jpeg_dimensions(payload)
    _check_dims(width, height, limits)
    min_bytes = width * height * JPEG_MIN_BITS_PER_BLOCK // (64 * 8)
    if len(payload) < min_bytes:
        raise WireError(
            RejectReason.IMPLAUSIBLE_SIZE,
            f"{len(payload)} B cannot hold a {width}x{height} JPEG (at least {min_bytes} B)",
        )
    tail = bytes(payload[-64:]).rstrip(b"\x00")
    if not tail.endswith(b"\xff\xd9"):
        raise WireError(RejectReason.TRUNCATED_JPEG, "JPEG has no end-of-image marker")
    array = np.frombuffer(payload, dtype=np.uint8)
    image = cv2.imdecode(array, cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
    if image is None:
        raise WireError(RejectReason.UNDECODABLE, "the JPEG decoder refused the payload")
    if image.shape[1] != width or image.shape[0] != height:
        raise WireError(RejectReason.UNDECODABLE, "decoded size differs from the JPEG header")
    return DecodedFrame(np.asarray(image, dtype=np.uint8), FrameEncoding.JPEG, header)


def raw_frame_bytes(encoding: FrameEncoding, height: int, stride: int) -> int:
    """Payload size of a raw frame, bytes (I420: Y of ``stride`` x H, then U and V at half)."""
    if encoding is FrameEncoding.I420:
        return stride * height + 2 * (stride // 2) * (height // 2)
    return stride * height


def _decode_raw(
    payload: bytes | memoryview, encoding: FrameEncoding, header: FrameHeader, limits: DecodeLimits
) -> DecodedFrame:
    if header.width is None or header.height is None:
        raise WireError(
            RejectReason.BAD_ATTACHMENT, f"{encoding.value} needs width and height attached"
        )
    width, height = header.width, header.height
    _check_dims(width, height, limits)
    channels = 3 if encoding is FrameEncoding.BGR8 else 1
    stride = header.stride if header.stride is not None else width * channels
    if stride < width * channels or stride > MAX_DIMENSION * 3:
        raise WireError(
            RejectReason.BAD_DIMENSIONS, f"stride {stride} B invalid for width {width} px"
        )
    if encoding is FrameEncoding.I420 and (width % 2 or height % 2 or stride % 2):
        raise WireError(RejectReason.BAD_DIMENSIONS, "i420 needs even width, height and stride")
    expected = raw_frame_bytes(encoding, height, stride)
    if len(payload) != expected:
        raise WireError(
            RejectReason.SIZE_MISMATCH,
            f"{encoding.value} {width}x{height} stride {stride}: expected {expected} B, "
            f"got {len(payload)} B",
        )
    flat = np.frombuffer(payload, dtype=np.uint8)
    if encoding is FrameEncoding.I420:
        planes = _i420_planes(flat, width, height, stride)
        image = cv2.cvtColor(planes, cv2.COLOR_YUV2BGR_I420)
    else:
        rows = flat.reshape(height, stride)[:, : width * channels]
        shape = (height, width, 3) if channels == 3 else (height, width)
        # A copy: the payload buffer belongs to the transport.
        image = np.ascontiguousarray(rows).reshape(shape)
    return DecodedFrame(np.asarray(image, dtype=np.uint8), encoding, header)


def _i420_planes(flat: NDArray[np.uint8], width: int, height: int, stride: int) -> NDArray[Any]:
    """Pack strided I420 planes into the (H * 3/2, W) layout cv2 expects."""
    if stride == width:
        return flat.reshape(height * 3 // 2, width)
    y_size = stride * height
    c_stride, c_h, c_w = stride // 2, height // 2, width // 2
    c_size = c_stride * c_h
    y = flat[:y_size].reshape(height, stride)[:, :width]
    u = flat[y_size : y_size + c_size].reshape(c_h, c_stride)[:, :c_w]
    v = flat[y_size + c_size :].reshape(c_h, c_stride)[:, :c_w]
    return np.concatenate([y.reshape(-1), u.reshape(-1), v.reshape(-1)]).reshape(
        height * 3 // 2, width
    )


def decode_frame(
    payload: bytes | memoryview,
    encoding: str,
    attachment: bytes | None = None,
    limits: DecodeLimits = DEFAULT_LIMITS,
    *,
    gray: bool = False,
) -> DecodedFrame:
    """Validate and decode one frame message.

    payload: the sample's bytes; encoding: its zenoh encoding string; attachment: its
    attachment bytes or None; limits: the feed's cost limits, checked before decoding;
    gray: decode a JPEG as its luma plane only, (H, W) uint8 (a third of the colour
    decode's cost is the chroma upsampling and colour conversion that a grey consumer
    throws away; the result equals ``cv2.cvtColor`` of the colour decode to within
    rounding). Raw formats decode as they are, whatever ``gray`` says.
    Raises :class:`WireError` for any bad content, never anything else (total: see
    ``tests/transport/test_wire_fuzz.py``).
    """
    if len(payload) == 0:
        raise WireError(RejectReason.EMPTY, "empty payload")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError(RejectReason.TOO_LARGE, f"payload over {MAX_PAYLOAD_BYTES} B")
    fmt = parse_encoding(encoding)
    header = parse_header(attachment)
    try:
        if fmt is FrameEncoding.JPEG:
            return _decode_jpeg(payload, header, limits, gray)
        return _decode_raw(payload, fmt, header, limits)
    except cv2.error as exc:  # defensive: OpenCV refusing an input is bad content too
        raise WireError(RejectReason.UNDECODABLE, f"OpenCV: {exc.msg}") from None
    except (ValueError, OverflowError, MemoryError) as exc:  # total: no other escape
        if isinstance(exc, WireError):
            raise
        raise WireError(RejectReason.UNDECODABLE, f"{type(exc).__name__}: {exc}") from None


@dataclass(frozen=True, slots=True)
class EncodedFrame:
    """A frame ready to put: payload bytes, zenoh encoding string, attachment bytes."""

    payload: bytes
    encoding: str
    attachment: bytes


def encode_frame(
    image: NDArray[np.uint8],
    encoding: FrameEncoding = FrameEncoding.JPEG,
    *,
    jpeg_quality: int = 85,
    index: int | None = None,
    ts: float | None = None,
) -> EncodedFrame:
    """Encode ``image`` ((H, W, 3) uint8 BGR or (H, W) uint8 gray) for the wire.

    Gray input to BGR8/I420 and colour input to GRAY8 are converted. I420 needs even
    width and height. Raises ValueError for an image this format cannot carry.
    """
    height, width = int(image.shape[0]), int(image.shape[1])
    _check_dims(width, height)
    gray = image.ndim == 2
    if encoding is FrameEncoding.JPEG:
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise ValueError("JPEG encoding failed")
        payload = buf.tobytes()
        header = FrameHeader(index=index, ts=ts)
    else:
        if encoding is FrameEncoding.GRAY8:
            plane = image if gray else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        else:
            bgr = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if gray else image
            if encoding is FrameEncoding.BGR8:
                plane = bgr
            else:
                if width % 2 or height % 2:
                    raise ValueError("i420 needs even width and height")
                plane = cv2.cvtColor(bgr, cv2.COLOR_BGR2YUV_I420)
        payload = np.ascontiguousarray(plane).tobytes()
        stride = width * (3 if encoding is FrameEncoding.BGR8 else 1)
        header = FrameHeader(index=index, ts=ts, width=width, height=height, stride=stride)
    return EncodedFrame(payload, encoding_string(encoding), header.to_bytes())
