"""The IMU wire format (docs/WIRE.md, "IMU"): round trips, and every rejection rule with
its reason; property-based fuzzing shows the decoder is total."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.transport.imu_wire import (
    FULL_FIELDS,
    GYRO_FIELDS,
    IMU_ENCODING,
    MAX_IMU_PAYLOAD_BYTES,
    MAX_IMU_SAMPLES,
    DecodedImu,
    ImuRejectReason,
    ImuWireError,
    decode_imu,
    encode_imu,
)

RNG = np.random.default_rng(7)
T = 1765620000.0 + np.arange(16) / 400.0
GYRO = RNG.normal(0.0, 0.3, (16, 3))
ACCEL = RNG.normal(0.0, 9.8, (16, 3))


def _attach(**fields: object) -> bytes:
    base: dict[str, object] = {"v": 1, "fields": GYRO_FIELDS, "count": 2}
    base.update(fields)
    return json.dumps({k: v for k, v in base.items() if v is not None}).encode()


def _rows(*rows: tuple[float, ...]) -> bytes:
    return b"".join(struct.pack(f"<{len(r)}d", *r) for r in rows)


def _reason(payload: bytes, attachment: bytes | None, encoding: str = IMU_ENCODING) -> str:
    with pytest.raises(ImuWireError) as info:
        decode_imu(payload, encoding, attachment)
    return info.value.reason.value


# ------------------------------------------------------------------------- round trip
def test_gyro_batch_round_trips_bit_exact() -> None:
    enc = encode_imu(T, GYRO, seq=5)
    assert enc.encoding == IMU_ENCODING
    assert len(enc.payload) == 16 * 4 * 8
    dec = decode_imu(enc.payload, enc.encoding, enc.attachment)
    assert dec.count == 16 and dec.accel is None and dec.header.seq == 5
    assert np.array_equal(dec.t, T) and np.array_equal(dec.gyro, GYRO)


def test_full_batch_with_unit_and_base_round_trips() -> None:
    rel_ns = np.round((T - T[0]) * 1e9)
    enc = encode_imu(rel_ns, GYRO, ACCEL, t0=float(T[0]), t_unit="ns")
    dec = decode_imu(enc.payload, enc.encoding, enc.attachment)
    assert dec.header.fields == FULL_FIELDS and dec.accel is not None
    assert np.array_equal(dec.accel, ACCEL)
    # the base keeps the relative times exact: sub-microsecond after the unit
    assert np.abs(dec.t - T).max() < 1e-6


def test_payload_rows_are_little_endian_float64() -> None:
    payload = _rows((10.0, 0.1, 0.2, 0.3), (10.5, -0.1, -0.2, -0.3))
    dec = decode_imu(payload, IMU_ENCODING, _attach())
    assert dec.t.tolist() == [10.0, 10.5] and dec.gyro[1].tolist() == [-0.1, -0.2, -0.3]


@pytest.mark.parametrize("encoding", ["zenoh/bytes", "", "application/octet-stream"])
def test_plain_binary_encodings_are_accepted(encoding: str) -> None:
    dec = decode_imu(_rows((1.0, 0, 0, 0), (2.0, 0, 0, 0)), encoding, _attach())
    assert isinstance(dec, DecodedImu) and dec.count == 2


def test_encoder_refuses_what_the_format_cannot_carry() -> None:
    with pytest.raises(ValueError):
        encode_imu(T, GYRO[:, :2])
    with pytest.raises(ValueError):
        encode_imu(np.zeros(0), np.zeros((0, 3)))
    with pytest.raises(ValueError):
        encode_imu(T, np.where(np.eye(16, 3) > 0, np.nan, GYRO))
    with pytest.raises(ValueError):
        encode_imu(T, GYRO, t_unit="min")


# ---------------------------------------------------------------------------- rejections
GOOD = _rows((1.0, 0.1, 0.2, 0.3), (1.0025, 0.1, 0.2, 0.3))


@pytest.mark.parametrize(
    ("payload", "attachment", "encoding", "reason"),
    [
        (b"", _attach(), IMU_ENCODING, "empty"),
        (bytes(MAX_IMU_PAYLOAD_BYTES + 8), _attach(), IMU_ENCODING, "too_large"),
        (GOOD, _attach(), "image/jpeg", "unknown_encoding"),
        (GOOD, _attach(), "application/json", "unknown_encoding"),
        (GOOD, None, IMU_ENCODING, "bad_attachment"),
        (GOOD, b"not json", IMU_ENCODING, "bad_attachment"),
        (GOOD, b"[1, 2]", IMU_ENCODING, "bad_attachment"),
        (GOOD, b"\xff\xfe", IMU_ENCODING, "bad_attachment"),
        (GOOD, b"[" * 1000 + b"]" * 1000, IMU_ENCODING, "bad_attachment"),
        (GOOD, b'{"v": 1, "count": 1' + b"0" * 400 + b"}", IMU_ENCODING, "bad_attachment"),
        (GOOD, b'{"v": 1, "t0": NaN}', IMU_ENCODING, "bad_attachment"),
        (GOOD, _attach(v=2), IMU_ENCODING, "bad_version"),
        (GOOD, _attach(v=None), IMU_ENCODING, "bad_version"),
        (GOOD, _attach(v=True), IMU_ENCODING, "bad_version"),
        (GOOD, _attach(fields="t,gx,gy"), IMU_ENCODING, "bad_layout"),
        (GOOD, _attach(fields=["t", "gx", "gy", "gz"]), IMU_ENCODING, "bad_layout"),
        (GOOD, _attach(count=0), IMU_ENCODING, "bad_count"),
        (GOOD, _attach(count=-1), IMU_ENCODING, "bad_count"),
        (GOOD, _attach(count=MAX_IMU_SAMPLES + 1), IMU_ENCODING, "bad_count"),
        (GOOD, _attach(count=2**62), IMU_ENCODING, "bad_count"),
        (GOOD, _attach(count=2.0), IMU_ENCODING, "bad_count"),
        (GOOD, _attach(seq=-3), IMU_ENCODING, "bad_attachment"),
        (GOOD, _attach(seq="7"), IMU_ENCODING, "bad_attachment"),
        (GOOD, _attach(t_unit="min"), IMU_ENCODING, "bad_attachment"),
        (GOOD, _attach(t0=1e12), IMU_ENCODING, "bad_attachment"),
        (GOOD, _attach(t0="1"), IMU_ENCODING, "bad_attachment"),
        (GOOD, _attach(count=3), IMU_ENCODING, "size_mismatch"),
        (GOOD, _attach(fields=FULL_FIELDS), IMU_ENCODING, "size_mismatch"),
        (GOOD[:-1], _attach(), IMU_ENCODING, "size_mismatch"),
        (_rows((1.0, float("nan"), 0, 0), (2.0, 0, 0, 0)), _attach(), IMU_ENCODING, "non_finite"),
        (_rows((float("inf"), 0, 0, 0), (2.0, 0, 0, 0)), _attach(), IMU_ENCODING, "non_finite"),
        (_rows((-1.0, 0, 0, 0), (2.0, 0, 0, 0)), _attach(), IMU_ENCODING, "bad_time"),
        (_rows((1e12, 0, 0, 0), (2.0, 0, 0, 0)), _attach(), IMU_ENCODING, "bad_time"),
        (_rows((1e308, 0, 0, 0), (2.0, 0, 0, 0)), _attach(t0=1e11), IMU_ENCODING, "bad_time"),
        (_rows((1.0, 0, 0, 0), (2.0, 0, 0, 0)), _attach(t0=-10.0), IMU_ENCODING, "bad_time"),
    ],
)
def test_each_rule_rejects_with_its_reason(
    payload: bytes, attachment: bytes | None, encoding: str, reason: str
) -> None:
    assert _reason(payload, attachment, encoding) == reason


def test_every_reason_is_reachable_and_documented() -> None:
    doc = (__import__("pathlib").Path(__file__).parents[2] / "docs" / "WIRE.md").read_text()
    section = doc.split("## IMU", 1)[1].split("\n## ", 1)[0]
    for reason in ImuRejectReason:
        assert f"`{reason.value}`" in section, reason


# ---------------------------------------------------------------------------- fuzzing
_json_scalars = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(10**30), max_value=10**30)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=12)
)
_json = st.recursive(
    _json_scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner),
    max_leaves=16,
)
_fields = st.fixed_dictionaries(
    {},
    optional={
        "v": st.just(1) | _json,
        "fields": st.sampled_from([GYRO_FIELDS, FULL_FIELDS, "t", ""]) | _json,
        "count": st.integers(-3, MAX_IMU_SAMPLES + 3) | _json,
        "seq": st.integers(-3, 2**64) | _json,
        "t_unit": st.sampled_from(["s", "ms", "us", "ns", "h"]) | _json,
        "t0": st.floats(allow_nan=False, allow_infinity=False) | _json,
    },
)
ENCODINGS = [IMU_ENCODING, "zenoh/bytes", "", "image/jpeg", "video/raw;gray8", "x;y"]


def _decode_or_reject(payload: bytes, encoding: str, attachment: bytes | None) -> None:
    try:
        dec = decode_imu(payload, encoding, attachment)
    except ImuWireError as exc:
        assert isinstance(exc.reason, ImuRejectReason)
        return
    assert 1 <= dec.count <= MAX_IMU_SAMPLES
    assert dec.gyro.shape == (dec.count, 3) and np.isfinite(dec.gyro).all()
    assert np.isfinite(dec.t).all() and dec.t.min() >= 0.0


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    payload=st.binary(max_size=600),
    encoding=st.sampled_from(ENCODINGS),
    attachment=st.none() | st.binary(max_size=200),
)
def test_random_bytes_only_raise_imu_wire_error(
    payload: bytes, encoding: str, attachment: bytes | None
) -> None:
    _decode_or_reject(payload, encoding, attachment)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    fields=_fields,
    encoding=st.sampled_from(ENCODINGS),
    values=st.lists(st.floats(allow_subnormal=True, width=64), min_size=0, max_size=64),
)
def test_structured_messages_only_raise_imu_wire_error(
    fields: dict[str, object], encoding: str, values: list[float]
) -> None:
    payload = struct.pack(f"<{len(values)}d", *values)
    _decode_or_reject(payload, encoding, json.dumps(fields).encode())


@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_mutated_batches_only_raise_imu_wire_error(data: st.DataObject) -> None:
    enc = encode_imu(T, GYRO, ACCEL, seq=1)
    buf = bytearray(enc.payload)
    for _ in range(data.draw(st.integers(1, 8))):
        buf[data.draw(st.integers(0, len(buf) - 1))] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(buf)))
    att = bytearray(enc.attachment)
    if data.draw(st.booleans()):
        att[data.draw(st.integers(0, len(att) - 1))] = data.draw(st.integers(0, 255))
    _decode_or_reject(bytes(buf[:cut]), enc.encoding, bytes(att))
