"""The IMU wire format (the spec is ``docs/WIRE.md``, "IMU").

Pure: numpy only, no zenoh. :func:`decode_imu` turns a received payload, its encoding
string and its attachment into a :class:`DecodedImu`, or raises :class:`ImuWireError` with
an :class:`ImuRejectReason`; it never raises anything else for bad content (total: see
``tests/transport/test_imu_wire_fuzz.py``). :func:`encode_imu` is its inverse for
publishers.

One message is one batch of N samples: the payload holds N rows of little-endian float64
``t, gx, gy, gz`` (or ``t, gx, gy, gz, ax, ay, az``), row-major; the JSON attachment says
which layout, how many rows, the time unit and an optional time base and sequence number.
The attachment is bounded exactly as a frame's (``service.transport.wire.parse_json_object``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from service.transport.wire import WireError, parse_json_object

IMU_SCHEMA = "stillpoint.imu/1"
IMU_ENCODING = f"application/octet-stream;{IMU_SCHEMA}"
"""The zenoh encoding of an IMU batch."""
IMU_ENCODINGS = frozenset({IMU_ENCODING, "zenoh/bytes", "application/octet-stream", ""})
"""Encodings accepted on an IMU key (the attachment says the rest)."""
IMU_VERSION = 1
GYRO_FIELDS = "t,gx,gy,gz"
FULL_FIELDS = "t,gx,gy,gz,ax,ay,az"
LAYOUTS: dict[str, int] = {GYRO_FIELDS: 4, FULL_FIELDS: 7}
"""Accepted ``fields`` values and their columns per row."""
MAX_IMU_SAMPLES = 8192
"""Most samples in one message (20 s at 400 Hz; publishers send one batch per frame)."""
MAX_IMU_PAYLOAD_BYTES = MAX_IMU_SAMPLES * 7 * 8
"""Largest accepted payload, bytes (8192 rows of 7 float64: 448 KiB)."""
MAX_IMU_TIME_S = 1e11
"""Largest accepted sample time after unit and base, s (3000 years after the epoch)."""
TIME_UNITS: dict[str, float] = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
"""Accepted ``t_unit`` values and their length in seconds."""


class ImuRejectReason(StrEnum):
    """Why an IMU message was refused (the label of the feed's ``imu`` rejection counters)."""

    EMPTY = "empty"
    TOO_LARGE = "too_large"
    UNKNOWN_ENCODING = "unknown_encoding"
    BAD_ATTACHMENT = "bad_attachment"
    BAD_VERSION = "bad_version"
    BAD_LAYOUT = "bad_layout"
    BAD_COUNT = "bad_count"
    SIZE_MISMATCH = "size_mismatch"
    NON_FINITE = "non_finite"
    BAD_TIME = "bad_time"


class ImuWireError(ValueError):
    """An IMU message that does not follow docs/WIRE.md; ``reason`` says which rule."""

    def __init__(self, reason: ImuRejectReason, message: str) -> None:
        super().__init__(f"{reason.value}: {message}")
        self.reason = reason


@dataclass(frozen=True, slots=True)
class ImuHeader:
    """The attachment of an IMU message (docs/WIRE.md, "IMU").

    fields: the row layout (``GYRO_FIELDS`` or ``FULL_FIELDS``); count: rows;
    seq: the publisher's batch sequence number (None: not sent); t_unit: unit of the
    ``t`` column; t0: base in seconds added to every scaled ``t``.
    """

    fields: str
    count: int
    seq: int | None = None
    t_unit: str = "s"
    t0: float = 0.0

    def to_bytes(self) -> bytes:
        data: dict[str, Any] = {"v": IMU_VERSION, "fields": self.fields, "count": self.count}
        if self.seq is not None:
            data["seq"] = self.seq
        if self.t_unit != "s":
            data["t_unit"] = self.t_unit
        if self.t0 != 0.0:
            data["t0"] = self.t0
        return json.dumps(data).encode()


@dataclass(frozen=True, slots=True)
class DecodedImu:
    """A validated IMU batch.

    t: (N,) float64 s (unit and base applied), the publisher's clock (the frames' ``ts``
    clock); gyro: (N, 3) float64 rad/s, IMU axes; accel: (N, 3) float64 m/s^2, or None
    when the layout has no accelerometer; header: the parsed attachment.
    """

    t: NDArray[np.float64]
    gyro: NDArray[np.float64]
    accel: NDArray[np.float64] | None
    header: ImuHeader

    def times_from(self, origin: float) -> NDArray[np.float64]:
        """``t - origin`` without the rounding of ``t``: ``(t_col * unit) + (t0 - origin)``
        (the difference of two epoch times is exact), so relative times keep their
        precision."""
        scaled = self.t_rel
        return np.asarray(scaled + (self.header.t0 - origin), dtype=np.float64)

    @property
    def t_rel(self) -> NDArray[np.float64]:
        """The ``t`` column in seconds, before ``t0``."""
        return self._t_rel

    _t_rel: NDArray[np.float64]

    @property
    def count(self) -> int:
        return int(self.t.shape[0])


def _fail(reason: ImuRejectReason, message: str) -> ImuWireError:
    return ImuWireError(reason, message)


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def parse_imu_header(attachment: bytes | memoryview | None) -> ImuHeader:
    """The attachment of an IMU message; raises ImuWireError (it is required)."""
    if not attachment:
        raise _fail(ImuRejectReason.BAD_ATTACHMENT, "an IMU message needs its attachment")
    try:
        data = parse_json_object(attachment)
    except WireError as exc:
        raise _fail(ImuRejectReason.BAD_ATTACHMENT, str(exc).partition(": ")[2]) from None
    version = data.get("v")
    if not _is_int(version) or version != IMU_VERSION:
        raise _fail(ImuRejectReason.BAD_VERSION, f"'v' must be {IMU_VERSION}, got {version!r}")
    fields = data.get("fields")
    if not isinstance(fields, str) or fields not in LAYOUTS:
        raise _fail(
            ImuRejectReason.BAD_LAYOUT,
            f"'fields' must be {GYRO_FIELDS!r} or {FULL_FIELDS!r}",
        )
    count = data.get("count")
    if not isinstance(count, int) or isinstance(count, bool) or not 1 <= count <= MAX_IMU_SAMPLES:
        raise _fail(ImuRejectReason.BAD_COUNT, f"'count' must be an integer 1..{MAX_IMU_SAMPLES}")
    seq = data.get("seq")
    if seq is not None and (not isinstance(seq, int) or isinstance(seq, bool) or seq < 0):
        raise _fail(ImuRejectReason.BAD_ATTACHMENT, "'seq' must be a non-negative integer")
    unit = data.get("t_unit", "s")
    if not isinstance(unit, str) or unit not in TIME_UNITS:
        raise _fail(ImuRejectReason.BAD_ATTACHMENT, f"'t_unit' must be one of {list(TIME_UNITS)}")
    t0 = data.get("t0", 0.0)
    if isinstance(t0, bool) or not isinstance(t0, int | float) or abs(t0) > MAX_IMU_TIME_S:
        raise _fail(
            ImuRejectReason.BAD_ATTACHMENT, f"'t0' must be a number within +-{MAX_IMU_TIME_S:g} s"
        )
    return ImuHeader(fields=fields, count=count, seq=seq, t_unit=unit, t0=float(t0))


def decode_imu(
    payload: bytes | memoryview, encoding: str, attachment: bytes | memoryview | None
) -> DecodedImu:
    """Validate and decode one IMU message (docs/WIRE.md, "IMU").

    Raises :class:`ImuWireError` for any bad content, never anything else."""
    try:
        return _decode(payload, encoding, attachment)
    except ImuWireError:
        raise
    except (ValueError, TypeError, OverflowError, MemoryError) as exc:  # total: no escape
        raise _fail(ImuRejectReason.BAD_ATTACHMENT, f"{type(exc).__name__}: {exc}") from None


def _decode(
    payload: bytes | memoryview, encoding: str, attachment: bytes | memoryview | None
) -> DecodedImu:
    n_bytes = len(payload)
    if n_bytes == 0:
        raise _fail(ImuRejectReason.EMPTY, "empty payload")
    if n_bytes > MAX_IMU_PAYLOAD_BYTES:
        raise _fail(ImuRejectReason.TOO_LARGE, f"payload over {MAX_IMU_PAYLOAD_BYTES} B")
    if str(encoding).strip().lower() not in IMU_ENCODINGS:
        raise _fail(ImuRejectReason.UNKNOWN_ENCODING, f"unsupported encoding {encoding!r}")
    header = parse_imu_header(attachment)
    cols = LAYOUTS[header.fields]
    expected = header.count * cols * 8
    if n_bytes != expected:
        raise _fail(
            ImuRejectReason.SIZE_MISMATCH,
            f"{header.count} rows of {header.fields!r}: expected {expected} B, got {n_bytes} B",
        )
    # a copy: the payload buffer belongs to the transport
    rows = np.frombuffer(payload, dtype="<f8").astype(np.float64).reshape(header.count, cols)
    if not np.isfinite(rows).all():
        raise _fail(ImuRejectReason.NON_FINITE, "NaN or infinity in the samples")
    with np.errstate(over="ignore", invalid="ignore"):
        t = rows[:, 0] * TIME_UNITS[header.t_unit] + header.t0
    if not (np.isfinite(t).all() and t.min() >= 0.0 and t.max() <= MAX_IMU_TIME_S):
        raise _fail(
            ImuRejectReason.BAD_TIME, f"sample times outside 0..{MAX_IMU_TIME_S:g} s after t0"
        )
    gyro = np.ascontiguousarray(rows[:, 1:4])
    accel = np.ascontiguousarray(rows[:, 4:7]) if cols == 7 else None
    scaled = np.asarray(rows[:, 0] * TIME_UNITS[header.t_unit], dtype=np.float64)
    return DecodedImu(np.ascontiguousarray(t), gyro, accel, header, scaled)


@dataclass(frozen=True, slots=True)
class EncodedImu:
    """An IMU batch ready to put: payload bytes, zenoh encoding string, attachment bytes."""

    payload: bytes
    encoding: str
    attachment: bytes


def encode_imu(
    t: ArrayLike,
    gyro: ArrayLike,
    accel: ArrayLike | None = None,
    *,
    seq: int | None = None,
    t0: float = 0.0,
    t_unit: str = "s",
) -> EncodedImu:
    """Encode N samples: ``t`` (N,) in ``t_unit`` after ``t0`` s, ``gyro`` (N, 3) rad/s,
    ``accel`` (N, 3) m/s^2 or None. Raises ValueError for what the format cannot carry
    (shapes, 0 or more than MAX_IMU_SAMPLES rows, non-finite values, a bad unit)."""
    tt = np.asarray(t, dtype=np.float64).reshape(-1)
    g = np.asarray(gyro, dtype=np.float64)
    n = int(tt.shape[0])
    if g.shape != (n, 3):
        raise ValueError(f"gyro must be ({n}, 3), got {g.shape}")
    if not 1 <= n <= MAX_IMU_SAMPLES:
        raise ValueError(f"a batch holds 1..{MAX_IMU_SAMPLES} samples, got {n}")
    if t_unit not in TIME_UNITS:
        raise ValueError(f"t_unit must be one of {list(TIME_UNITS)}")
    if not math.isfinite(t0):
        raise ValueError("t0 must be finite")
    cols = [tt[:, None], g]
    fields = GYRO_FIELDS
    if accel is not None:
        a = np.asarray(accel, dtype=np.float64)
        if a.shape != (n, 3):
            raise ValueError(f"accel must be ({n}, 3), got {a.shape}")
        cols.append(a)
        fields = FULL_FIELDS
    rows = np.ascontiguousarray(np.hstack(cols), dtype="<f8")
    if not np.isfinite(rows).all():
        raise ValueError("IMU samples must be finite")
    header = ImuHeader(fields=fields, count=n, seq=seq, t_unit=t_unit, t0=float(t0))
    return EncodedImu(rows.tobytes(), IMU_ENCODING, header.to_bytes())
