from __future__ import annotations

import json
import random
import struct

import numpy as np
import pytest

from proto import (
    MAX_MESSAGE_BYTES,
    TYPE_IDS,
    WIRE_VERSION,
    MAX_TRAJECTORY,
    DecodeError,
    EncodeError,
    LaserScan2D,
    MessageTooLarge,
    Odometry2D,
    Pose2D,
    ProtoError,
    ScanAck,
    Trajectory2D,
    ValidationFailed,
    decode,
    encode,
)
from tests.test_proto_samples import samples, scan_kwargs

SAMPLES = samples()
PREFIX = struct.Struct("<2sBBI")


def split(data: bytes) -> tuple[int, dict, int]:
    """(type id, header dict, payload start) of a valid message."""
    magic, version, type_id, hlen = PREFIX.unpack_from(data)
    assert (magic, version) == (b"ZL", WIRE_VERSION)
    return type_id, json.loads(data[8 : 8 + hlen]), -(-(8 + hlen) // 8) * 8


def frame(type_id: int, header, payload: bytes = b"", *, magic=b"ZL", version=1, pad: bool | None = None) -> bytes:
    """Hand-build a message, header given as dict or raw bytes."""
    h = header if isinstance(header, bytes) else json.dumps(header, separators=(",", ":")).encode()
    out = PREFIX.pack(magic, version, type_id, len(h)) + h
    if pad if pad is not None else bool(payload):
        out += bytes(-len(out) % 8)
    return out + payload


def scan_parts():
    s = LaserScan2D(**scan_kwargs(n=16))
    type_id, header, start = split(encode(s))
    return type_id, header, encode(s)[start:]


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("key", list(SAMPLES))
def test_round_trip(key):
    m = SAMPLES[key]
    data = encode(m)
    assert isinstance(data, bytes)
    out = decode(data)
    assert type(out) is type(m) and out == m
    assert decode(data, type(m)) == m
    assert encode(out) == data  # canonical: one message, one encoding


@pytest.mark.parametrize("key", list(SAMPLES))
def test_decode_accepts_bytearray_and_memoryview(key):
    data = encode(SAMPLES[key])
    assert decode(bytearray(data)) == SAMPLES[key]
    assert decode(memoryview(data)) == SAMPLES[key]


def test_decoded_arrays_are_readonly_and_do_not_alias_mutable_input():
    s = SAMPLES["scan"]
    out = decode(encode(s))
    assert out.ranges.dtype == np.float32 and not out.ranges.flags.writeable
    buf = bytearray(encode(s))
    out2 = decode(buf)
    buf[-4:] = b"\xff\xff\xff\xff"
    assert out2 == s


def test_layout():
    s = SAMPLES["scan"]
    data = encode(s)
    type_id, header, start = split(data)
    assert type_id == TYPE_IDS[LaserScan2D]
    desc = header["ranges"]["$nd"]
    assert desc == {"dtype": "<f4", "shape": [1081], "offset": 0, "nbytes": 1081 * 4}
    assert start % 8 == 0 and len(data) == start + 1081 * 4
    assert np.array_equal(np.frombuffer(data[start:], "<f4"), s.ranges)
    assert header["mount"] == {"x": 0.2, "y": 0.0, "theta": 0.01}  # nested model inline
    assert len(data) < 1081 * 4 + 400  # arrays are never JSON lists


def test_layout_multiple_arrays_are_aligned():
    t = Trajectory2D(robot="r1", stamps=[1.0, 2.0, 3.0], poses=np.zeros((3, 3)))
    data = encode(t)
    _, header, start = split(data)
    s, p = header["stamps"]["$nd"], header["poses"]["$nd"]
    assert (s["offset"], s["nbytes"]) == (0, 24)
    assert (p["offset"], p["nbytes"], p["shape"]) == (24, 72, [3, 3])
    odd = Odometry2D(stamp=1, x=0, y=0, theta=0, covariance=np.eye(3))
    assert split(encode(odd))[2] % 8 == 0


def test_nested_arrays_in_nested_models():
    data = encode(SAMPLES["ack"])
    _, header, _ = split(data)
    assert header["pose"]["covariance"]["$nd"]["shape"] == [3, 3]


def test_large_trajectory_round_trip():
    n = 200_000
    t = Trajectory2D(robot="r1", stamps=np.arange(n, dtype=np.float64), poses=np.random.default_rng(1).normal(size=(n, 3)))
    assert decode(encode(t), Trajectory2D) == t


def test_full_size_trajectory_fits_in_one_message():
    n = MAX_TRAJECTORY
    t = Trajectory2D(robot="r1", stamps=np.arange(n, dtype=np.float64), poses=np.zeros((n, 3)))
    data = encode(t)
    assert len(data) <= MAX_MESSAGE_BYTES
    assert len(decode(data, Trajectory2D)) == n


def test_encode_refuses_oversized(monkeypatch):
    import proto.wire

    monkeypatch.setattr(proto.wire, "MAX_MESSAGE_BYTES", 1000)
    with pytest.raises(EncodeError, match="MAX_MESSAGE_BYTES"):
        encode(SAMPLES["scan"])


def test_encode_rejects_non_models():
    with pytest.raises(TypeError):
        encode({"x": 1})
    with pytest.raises(TypeError):
        decode("ZL...")  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        decode(encode(SAMPLES["scan"]), dict)


# --------------------------------------------------------------------------- strictness


def test_expected_mismatch():
    data = encode(SAMPLES["odom_full"])
    with pytest.raises(DecodeError, match="expected LaserScan2D, got Odometry2D"):
        decode(data, LaserScan2D)
    with pytest.raises(DecodeError, match=r"expected one of \(LaserScan2D, ScanAck\), got Odometry2D"):
        decode(data, (LaserScan2D, ScanAck))
    assert decode(data, (LaserScan2D, Odometry2D)) == SAMPLES["odom_full"]


def _expect(exc_type, data, match=None):
    with pytest.raises(exc_type, match=match) as ei:
        decode(data)
    assert isinstance(ei.value, ProtoError)
    return ei.value


POSE_HEADER = {"x": 1.0, "y": 2.0, "theta": 0.5}
POSE_ID = TYPE_IDS[Pose2D]


@pytest.mark.parametrize(
    "data,match",
    [
        (b"", "truncated"),
        (b"ZL\x01", "truncated"),
        (frame(POSE_ID, POSE_HEADER, magic=b"XX"), "bad magic"),
        (frame(POSE_ID, POSE_HEADER, version=2), "unsupported wire version 2"),
        (frame(POSE_ID, POSE_HEADER, version=0), "unsupported wire version 0"),
        (frame(0, POSE_HEADER), "unknown message type id 0"),
        (frame(200, POSE_HEADER), "unknown message type id 200"),
        (frame(POSE_ID, POSE_HEADER)[:-1], "truncated"),
        (PREFIX.pack(b"ZL", 1, POSE_ID, 2**32 - 1) + b"{}", "truncated"),
        (frame(POSE_ID, b"\xff\xfe{}"), "UTF-8 JSON"),
        (frame(POSE_ID, b"{x: 1}"), "JSON"),
        (frame(POSE_ID, b""), "JSON"),
        (frame(POSE_ID, b"[1, 2, 3]"), "JSON object"),
        (frame(POSE_ID, b'"str"'), "JSON object"),
        (frame(POSE_ID, b'{"x":1,"x":2,"y":0,"theta":0}'), "duplicate"),
        (frame(POSE_ID, b'{"x":NaN,"y":0,"theta":0}'), "non-finite"),
        (frame(POSE_ID, b'{"x":Infinity,"y":0,"theta":0}'), "non-finite"),
        (frame(POSE_ID, POSE_HEADER) + b"\x00", "trailing garbage"),
        (frame(POSE_ID, b"[" * 100_000 + b"]" * 100_000), None),  # deep nesting
    ],
    ids=lambda v: v[:40] if isinstance(v, bytes) else v,
)
def test_framing_errors(data, match):
    _expect(DecodeError, data, match)


def _scan_with(mutate) -> bytes:
    type_id, header, payload = scan_parts()
    payload = mutate(header, payload)
    return frame(type_id, header, payload, pad=True)


@pytest.mark.parametrize(
    "mutate,match",
    [
        (lambda h, p: p[:-4], "out of bounds"),
        (lambda h, p: p + b"\0" * 8, "trailing garbage"),
        (lambda h, p: (h["ranges"]["$nd"].update(offset=8), p)[1], "offset 8, expected 0"),
        (lambda h, p: (h["ranges"]["$nd"].update(offset=-8), p)[1], "offset"),
        (lambda h, p: (h["ranges"]["$nd"].update(nbytes=60), p)[1], "needs 64 bytes, nbytes says 60"),
        (lambda h, p: (h["ranges"]["$nd"].update(shape=[17]), p)[1], "needs 68 bytes"),
        (lambda h, p: (h["ranges"]["$nd"].update(shape=[4, 4]), p)[1], None),  # frames fine, model says 1-D
        (lambda h, p: (h["ranges"]["$nd"].update(shape=[-16]), p)[1], "bad shape"),
        (lambda h, p: (h["ranges"]["$nd"].update(shape=[True] * 16), p)[1], "bad shape"),
        (lambda h, p: (h["ranges"]["$nd"].update(shape=16), p)[1], "bad shape"),
        (lambda h, p: (h["ranges"]["$nd"].update(shape=[1] * 5 + [16]), p)[1], "bad shape"),
        (lambda h, p: (h["ranges"]["$nd"].update(offset=0.0), p)[1], "integers"),
        (lambda h, p: (h["ranges"]["$nd"].update(dtype="<i4"), p)[1], "unsupported dtype"),
        (lambda h, p: (h["ranges"]["$nd"].update(dtype=">f4"), p)[1], "unsupported dtype"),
        (lambda h, p: (h["ranges"]["$nd"].update(dtype=4), p)[1], "unsupported dtype"),
        (lambda h, p: (h["ranges"]["$nd"].update(extra=1), p)[1], "descriptor"),
        (lambda h, p: (h["ranges"]["$nd"].pop("nbytes"), p)[1], "descriptor"),
        (lambda h, p: (h["ranges"].update(other=1), p)[1], "mixed"),
        (lambda h, p: (h.update(ranges={"$nd": [0, 64]}), p)[1], "descriptor"),
    ],
)
def test_array_framing_errors(mutate, match):
    data = _scan_with(mutate)
    if match is None:
        _expect(ValidationFailed, data, "1-D")
    else:
        _expect(DecodeError, data, match)


def test_nonzero_padding_rejected():
    data = bytearray(encode(SAMPLES["scan"]))
    _, _, start = split(bytes(data))
    hend = 8 + PREFIX.unpack_from(data)[3]
    assert start > hend, "sample header should need padding"
    data[hend] = 1
    _expect(DecodeError, bytes(data), "padding")


def test_gap_padding_between_arrays_rejected():
    # f8-only models never leave gaps, so hand-craft one: 4-byte <f4 stamps, poses at offset 8
    type_id, header, start = split(encode(Trajectory2D(robot="r1", stamps=[1.0], poses=[[0.0, 0.0, 0.0]])))
    header["stamps"]["$nd"].update(dtype="<f4", nbytes=4)
    payload = np.float32(1.0).tobytes() + b"\x01\x00\x00\x00" + bytes(24)
    _expect(DecodeError, frame(type_id, header, payload, pad=True), "padding")
    payload = np.float32(1.0).tobytes() + bytes(4) + bytes(24)
    assert decode(frame(type_id, header, payload, pad=True)).stamps.tolist() == [1.0]  # f4 widened


def test_field_errors_are_validation_failed():
    type_id, header, payload = scan_parts()
    bad = dict(header, stamp=-1.0)
    e = _expect(ValidationFailed, frame(type_id, bad, payload, pad=True), "stamp")
    assert "LaserScan2D" in str(e) and e.problems[0][0] == "stamp"
    _expect(ValidationFailed, frame(type_id, dict(header, surprise=1), payload, pad=True), "surprise")
    missing = {k: v for k, v in header.items() if k != "seq"}
    _expect(ValidationFailed, frame(type_id, missing, payload, pad=True), "seq")
    huge = json.dumps(dict(header, stamp=1.5)).replace('"stamp": 1.5', '"stamp": 1e400').encode()
    _expect(ValidationFailed, frame(type_id, huge, payload, pad=True), "stamp")  # parses as inf
    nan_payload = np.full(16, np.nan, dtype="<f4").tobytes()
    _expect(ValidationFailed, frame(type_id, header, nan_payload, pad=True), "NaN")


def test_arrays_as_json_lists_rejected():
    type_id, header, payload = scan_parts()
    listed = dict(header, ranges=np.frombuffer(payload, "<f4").tolist())
    _expect(ValidationFailed, frame(type_id, listed, b""), "binary array")


def test_array_descriptor_where_scalar_expected():
    type_id, header, payload = scan_parts()
    h = dict(header, stamp=header["ranges"], ranges=header["ranges"])
    h["ranges"] = {"$nd": dict(header["ranges"]["$nd"], offset=64)}
    _expect(ValidationFailed, frame(type_id, h, payload + payload, pad=True), "stamp")


def test_too_large():
    big = b"ZL" + bytes(MAX_MESSAGE_BYTES - 1)
    e = _expect(MessageTooLarge, big, "MAX_MESSAGE_BYTES")
    assert isinstance(e, DecodeError) and e.code == "oversized"
    _expect(MessageTooLarge, bytearray(big))


# --------------------------------------------------------------------------- fuzz


def _check(data: bytes):
    try:
        decode(data)
    except ProtoError:
        return False
    return True  # decoded: must then be a valid, re-encodable model


def test_fuzz_random_bytes():
    rng = random.Random(20240601)
    type_ids = list(TYPE_IDS.values()) + [0, 11, 255]
    for i in range(2000):
        n = rng.randrange(0, 400)
        body = rng.randbytes(n)
        if i % 2:  # get past the magic/version check so the header parser is exercised
            body = b"ZL\x01" + bytes([rng.choice(type_ids)]) + struct.pack("<I", rng.randrange(0, n + 16)) + body
        _check(body)


def test_fuzz_mutated_valid_messages():
    rng = random.Random(7)
    encoded = [encode(m) for m in SAMPLES.values()]
    decoded_ok = 0
    for i in range(2000):
        data = bytearray(rng.choice(encoded))
        if i % 2 == 0:
            cut = rng.randrange(0, len(data))
            with pytest.raises(ProtoError):
                decode(bytes(data[:cut]))  # any truncation is detected
            continue
        for _ in range(rng.randint(1, 3)):
            pos = rng.randrange(0, len(data))
            data[pos] ^= 1 << rng.randrange(8)
        if _check(bytes(data)):
            decoded_ok += 1
            out = decode(bytes(data))
            assert decode(encode(out)) == out
    assert decoded_ok < 1000  # most flips must be caught (array payload flips may be legal)


def test_fuzz_header_json_values():
    # structurally valid frames with hostile header values
    rng = random.Random(3)
    values = [None, True, -1, 0, 2**70, 1e308, -1e308, "", "x" * 3000, [], {}, [[]], {"$nd": {}}, {"$nd": None}]
    for _ in range(500):
        key = rng.choice(list(SAMPLES))
        m = SAMPLES[key]
        type_id, header, start = split(encode(m))
        payload = encode(m)[start:]
        field = rng.choice(list(header))
        header[field] = rng.choice(values)
        _check(frame(type_id, header, payload))


def test_peek_reads_type_seq_and_stamp_from_the_header_alone():
    from proto import wire
    from proto.models import LaserScan2D, Odometry2D

    scan = LaserScan2D(stamp=12.5, seq=7, angle_min=-1.0, angle_increment=0.01, range_min=0.1, range_max=20.0,
                       ranges=np.ones(100, np.float32))
    data = wire.encode(scan)
    assert wire.peek(data) == (LaserScan2D, 7, 12.5)
    # the arrays are never looked at: a frame truncated inside them still peeks
    assert wire.peek(data[: len(data) - 50]) == (LaserScan2D, 7, 12.5)
    assert wire.peek(wire.encode(Odometry2D(stamp=3.0, x=0.0, y=0.0, theta=0.0))) == (Odometry2D, None, 3.0)
    for junk in (b"", b"ZL", b"xx" + data[2:], data[:12], bytes(64), b"ZL\x01\x02\xff\xff\xff\x7f{"):
        assert wire.peek(junk) == (None, None, None)
