"""Pose3D and SpinningSweep: geometry helpers, validation and the wire (issue 5)."""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pydantic
import pytest

import proto
from proto import (
    MAX_BEAMS,
    MAX_SWEEP_LINES,
    MAX_SWEEP_POINTS,
    TYPE_IDS,
    Pose3D,
    SpinningSweep,
    ValidationFailed,
    decode,
    encode,
)
from tests.test_proto_samples import sweep_kwargs

PREFIX = struct.Struct("<2sBBI")
SEED_SWEEP = dict(lines=60, beams=1081)  # the seed's Hokuyo: 60 scanlines x 1081 beams per half turn


def seed_kwargs(**over):
    kw = sweep_kwargs(**SEED_SWEEP, angle_increment=math.radians(0.25))
    kw.update(over)
    return kw


def refused(match: str, **over):
    """The kwargs are refused both when built locally and when they arrive on the wire."""
    kw = sweep_kwargs(**over)
    with pytest.raises(pydantic.ValidationError, match=match):
        SpinningSweep(**kw)
    with pytest.raises(ValidationFailed, match=match):
        decode(_unchecked_message(kw))


_SENTINEL = 12345.678125  # stands in for a non-finite scalar, which JSON cannot carry


def _unchecked_message(kw: dict) -> bytes:
    """What a sender without validation would put on the wire (non-finite scalars as 1e400 = inf)."""
    def finite(v):
        if isinstance(v, dict):
            return {k: finite(x) for k, x in v.items()}
        return _SENTINEL if isinstance(v, float) and not math.isfinite(v) else v

    arrays = {k: np.asarray(v, dtype=np.float32 if k == "ranges" else np.float64)
              for k, v in kw.items() if k in ("ranges", "line_angles", "line_stamps")}
    scalars = {k: finite(v) for k, v in kw.items() if k not in arrays}
    data = encode(SpinningSweep.model_construct(**scalars, **arrays))
    _, _, type_id, hlen = PREFIX.unpack_from(data)
    header = data[8: 8 + hlen].replace(repr(_SENTINEL).encode(), b"1e400")
    return _frame(type_id, header, data[-(-(8 + hlen) // 8) * 8:])


def _frame(type_id: int, header: bytes, payload: bytes) -> bytes:
    msg = PREFIX.pack(b"ZL", 1, type_id, len(header)) + header
    return msg + bytes(-len(msg) % 8) + payload


# --------------------------------------------------------------------------- Pose3D


def test_pose3d_identity_and_translation():
    assert np.array_equal(Pose3D().matrix(), np.eye(4))
    m = Pose3D(x=1, y=2, z=3).matrix()
    assert m.dtype == np.float64 and m.shape == (4, 4)
    assert m[:3, 3].tolist() == [1.0, 2.0, 3.0]


def test_pose3d_axes():
    # yaw turns x towards y; positive pitch tips x down (ROS: Ry(p) x = (cos p, 0, -sin p))
    np.testing.assert_allclose(Pose3D(yaw=math.pi / 2).rotation() @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    p = math.radians(20)
    np.testing.assert_allclose(Pose3D(pitch=p).rotation() @ [1, 0, 0], [math.cos(p), 0, -math.sin(p)])
    np.testing.assert_allclose(Pose3D(roll=math.pi / 2).rotation() @ [0, 1, 0], [0, 0, 1], atol=1e-15)


def test_pose3d_order_is_rz_ry_rx():
    r, p, y = 0.3, -0.7, 2.1
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    R = Pose3D(roll=r, pitch=p, yaw=y).rotation()
    np.testing.assert_allclose(R, rz @ ry @ rx, atol=1e-15)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-15)


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_pose3d_refuses_non_finite(bad):
    for f in ("x", "y", "z", "roll", "pitch", "yaw"):
        with pytest.raises(pydantic.ValidationError, match=f):
            Pose3D(**{f: bad})


# --------------------------------------------------------------------------- SpinningSweep


def test_seed_size_round_trip_is_compact_and_zero_copy():
    m = SpinningSweep(**seed_kwargs())
    data = encode(m)
    assert TYPE_IDS[Pose3D] == 13 and TYPE_IDS[SpinningSweep] == 14
    assert len(data) < 280_000  # 60 x 1081 float32 = 259 kB; angles and stamps add ~1 kB
    out = decode(data, SpinningSweep)
    assert out == m and encode(out) == data
    assert out.ranges.dtype == np.float32 and out.ranges.shape == (60, 1081)
    assert not out.ranges.flags.writeable
    # a view into the received bytes, not a copy (the 1-D arrays behave the same)
    assert np.shares_memory(out.ranges, np.frombuffer(data, np.uint8))
    assert np.shares_memory(out.line_stamps, np.frombuffer(data, np.uint8))


def test_defaults_helpers_and_exports():
    m = SpinningSweep(**sweep_kwargs(lines=2, beams=5, angle_min=-0.2, angle_increment=0.1, range_min=0.5,
                                     range_max=10.0, ranges=[[0.0, 0.4, 0.5, 10.0, 11.0], [1, 2, 3, 4, 5]]))
    assert m.frame_id == "spin_laser" and m.laser == Pose3D()
    assert (m.lines, m.beams) == (2, 5)
    np.testing.assert_allclose(m.beam_angles(), [-0.2, -0.1, 0.0, 0.1, 0.2])
    assert m.valid_mask().tolist() == [[False, False, True, True, False], [True] * 5]
    assert proto.MAX_SWEEP_LINES == 4096 and proto.MAX_SWEEP_POINTS == 2_000_000
    for name in ("Pose3D", "SpinningSweep", "MAX_SWEEP_LINES", "MAX_SWEEP_POINTS"):
        assert name in proto.__all__ and name in proto.models.__all__


def test_arrays_are_private_copies_and_accept_lists():
    src = np.ones((6, 32), dtype=np.float32)
    m = SpinningSweep(**sweep_kwargs(ranges=src))
    src[0, 0] = 7.0
    assert m.ranges[0, 0] == 1.0 and not m.ranges.flags.writeable
    m2 = SpinningSweep(**sweep_kwargs(lines=2, beams=3, ranges=[[1, 2, 3], [4, 5, 6]]))
    assert m2.ranges.dtype == np.float32 and m2.line_angles.dtype == np.float64


def test_limits_accepted():
    SpinningSweep(**_with_lines(MAX_SWEEP_LINES, beams=MAX_SWEEP_POINTS // MAX_SWEEP_LINES, angle_increment=0.001))
    SpinningSweep(**_with_lines(1000, beams=2000, angle_increment=0.003))  # exactly MAX_SWEEP_POINTS
    SpinningSweep(**_with_lines(1, beams=MAX_BEAMS, angle_increment=2 * math.pi / MAX_BEAMS, angle_min=-math.pi))
    t = sweep_kwargs(lines=1, beams=1)["stamp"]
    SpinningSweep(**sweep_kwargs(lines=1, beams=1, line_stamps=[t - 10.0]))  # exactly MAX_SWEEP_SECONDS
    SpinningSweep(**sweep_kwargs(lines=3, beams=1, line_stamps=[t, t, t]))  # repeated stamps are fine
    SpinningSweep(**sweep_kwargs(lines=1, beams=1, line_angles=[1e4]))  # an encoder that never wraps


@pytest.mark.parametrize("field", ["ranges", "line_angles", "line_stamps"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_arrays_refused(field, bad):
    a = np.array(sweep_kwargs()[field])
    a.flat[-1] = bad
    refused(f"{field}[\\s\\S]*NaN or inf", **{field: a})


@pytest.mark.parametrize("field", ["stamp", "angle_min", "angle_increment", "range_min", "range_max"])
def test_non_finite_scalars_refused(field):
    refused(field, **{field: math.nan})


def test_stamp_rules():
    t = sweep_kwargs()["line_stamps"]
    refused("non-decreasing", line_stamps=t[::-1].copy())
    refused("<= stamp", stamp=float(t[-2]))
    refused("more than 10 s", line_stamps=t - 10.5)
    refused("stamp", stamp=0.0)


def test_shapes_refused():
    k = sweep_kwargs()
    refused("2-D", ranges=k["ranges"].ravel())
    refused("2-D", ranges=k["ranges"][None])
    refused("1-D", line_angles=k["line_angles"][:, None])
    refused("1-D", line_stamps=np.tile(k["line_stamps"], (2, 1)))
    refused("scanlines", ranges=np.ones((0, 32), np.float32))
    refused("beams", ranges=np.ones((6, 0), np.float32))
    refused("6 scanlines of ranges but 5 line_angles", line_angles=k["line_angles"][:5])
    refused("6 scanlines of ranges but 6 line_angles and 7 line_stamps",
            line_stamps=np.append(k["line_stamps"], k["stamp"]))
    refused("6 scanlines of ranges but 5 line_angles", line_angles=k["line_angles"][:5],
            line_stamps=k["line_stamps"][:5])


def test_sizes_refused():
    refused("scanlines", **_with_lines(MAX_SWEEP_LINES + 1))
    refused("MAX_SWEEP_POINTS", **_with_lines(2001, beams=1000, angle_increment=0.003))
    refused("beams", ranges=np.ones((6, MAX_BEAMS + 1), np.float32), angle_increment=1e-4)
    refused("exceeds 2\\*pi", ranges=np.ones((6, 1081), np.float32), angle_increment=0.01)


def _with_lines(lines: int, beams: int = 1, **over) -> dict:
    k = sweep_kwargs(lines=1, beams=beams, **over)
    return dict(k, ranges=np.ones((lines, beams), np.float32), line_angles=np.zeros(lines),
                line_stamps=np.full(lines, k["stamp"]), **over)


def test_values_refused():
    r = np.array(sweep_kwargs()["ranges"])
    r[2, 3] = -0.01
    refused(">= 0", ranges=r)
    refused("range_max must be > range_min", range_min=5.0, range_max=5.0)
    refused("angle_increment", angle_increment=0.0)
    refused("angle_increment", angle_increment=0.3)
    refused("angle_min", angle_min=7.0)
    refused("range_max", range_max=2000.0)
    refused("frame_id", frame_id="bad frame")
    refused("seq", seq=-1)
    refused("mount.pitch", mount={"pitch": math.nan})


def test_mount_is_required():
    kw = sweep_kwargs()
    del kw["mount"]
    with pytest.raises(pydantic.ValidationError, match="mount"):
        SpinningSweep(**kw)


def test_extra_fields_refused_locally_and_on_the_wire():
    with pytest.raises(pydantic.ValidationError, match="Extra inputs"):
        SpinningSweep(**sweep_kwargs(surprise=1))
    with pytest.raises(pydantic.ValidationError, match="Extra inputs"):
        SpinningSweep(**sweep_kwargs(mount={"z": 1.0, "w": 1.0}))
    data = encode(SpinningSweep(**sweep_kwargs()))
    _, _, type_id, hlen = PREFIX.unpack_from(data)
    header = json.loads(data[8: 8 + hlen])
    payload = data[-(-(8 + hlen) // 8) * 8:]
    for bad in (dict(header, surprise=1), dict(header, laser=dict(header["laser"], w=0.0))):
        msg = _frame(type_id, json.dumps(bad, separators=(",", ":")).encode(), payload)
        with pytest.raises(ValidationFailed, match="surprise|w"):
            decode(msg)


def test_ranges_as_json_lists_refused_on_the_wire():
    data = encode(SpinningSweep(**sweep_kwargs(lines=2, beams=3)))
    _, _, type_id, hlen = PREFIX.unpack_from(data)
    header = json.loads(data[8: 8 + hlen])
    start = -(-(8 + hlen) // 8) * 8
    header["ranges"] = np.frombuffer(data[-24:], "<f4").reshape(2, 3).tolist()
    msg = _frame(type_id, json.dumps(header, separators=(",", ":")).encode(),
                 data[start: start + 32])  # the two 1-D arrays only
    with pytest.raises(ValidationFailed, match="binary array"):
        decode(msg)
