from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pydantic
import pytest

import proto
from proto import (
    MAX_BEAMS,
    MAX_TRAJECTORY,
    ErrorReply,
    LaserScan2D,
    Odometry2D,
    Pose2D,
    PoseEstimate2D,
    PoseQuery,
    ProtoError,
    RobotStatus,
    ScanAck,
    ServiceStatus,
    Trajectory2D,
    ValidationFailed,
    parse_pose_query,
)
from tests.test_proto_samples import COV, pose_estimate, samples, scan_kwargs

REPO = Path(__file__).resolve().parents[1]
BAD_FLOATS = [math.nan, math.inf, -math.inf]
SAMPLES = samples()


def rebuild(model, **over):
    """Re-validate a model's fields with some replaced (bypasses nothing)."""
    data = {f: getattr(model, f) for f in type(model).model_fields}
    data.update(over)
    return type(model)(**data)


def _float_fields(cls) -> list[str]:
    return [n for n, f in cls.model_fields.items() if f.annotation is float or "float" in repr(f.annotation)]


# every (sample, float field) pair, with Optional fields filled in by the sample
FLOAT_CASES = [
    (key, field)
    for key, model in SAMPLES.items()
    for field in _float_fields(type(model))
    if getattr(model, field) is not None
]


def test_float_case_discovery_is_complete():
    seen = {(type(SAMPLES[k]).__name__, f) for k, f in FLOAT_CASES}
    for expected in [
        ("Pose2D", "theta"),
        ("LaserScan2D", "angle_increment"),
        ("LaserScan2D", "range_max"),
        ("Odometry2D", "omega"),
        ("PoseEstimate2D", "x"),
        ("ScanAck", "processing_ms"),
        ("ErrorReply", "stamp"),
        ("RobotStatus", "last_stamp"),
        ("ServiceStatus", "uptime_s"),
        ("PoseQuery", "stamp"),
    ]:
        assert expected in seen


# --------------------------------------------------------------------------- generic


@pytest.mark.parametrize("key", list(SAMPLES))
def test_revalidation_round_trip(key):
    m = SAMPLES[key]
    assert rebuild(m) == m
    assert type(m).model_validate(m.model_dump()) == m
    hash(m)  # frozen models with arrays are still hashable


@pytest.mark.parametrize("key", list(SAMPLES))
def test_json_dump_round_trip(key):
    # not the wire format, but handy for logs and the JSON schema
    m = SAMPLES[key]
    assert type(m).model_validate_json(m.model_dump_json()) == m
    type(m).model_json_schema()


@pytest.mark.parametrize("key", list(SAMPLES))
def test_extra_fields_rejected(key):
    m = SAMPLES[key]
    with pytest.raises(pydantic.ValidationError, match="Extra inputs are not permitted"):
        rebuild(m, surprise=1)


@pytest.mark.parametrize("key", list(SAMPLES))
def test_frozen(key):
    m = SAMPLES[key]
    field = next(iter(type(m).model_fields))
    with pytest.raises(pydantic.ValidationError):
        setattr(m, field, getattr(m, field))


@pytest.mark.parametrize("key,field", FLOAT_CASES)
@pytest.mark.parametrize("bad", BAD_FLOATS, ids=["nan", "inf", "-inf"])
def test_non_finite_float_rejected(key, field, bad):
    with pytest.raises(pydantic.ValidationError) as ei:
        rebuild(SAMPLES[key], **{field: bad})
    assert field in str(ei.value)


@pytest.mark.parametrize("bad", BAD_FLOATS, ids=["nan", "inf", "-inf"])
def test_non_finite_nested_rejected(bad):
    with pytest.raises(pydantic.ValidationError, match="mount"):
        LaserScan2D(**scan_kwargs(mount={"x": bad, "y": 0, "theta": 0}))
    with pytest.raises(pydantic.ValidationError, match="pose"):
        rebuild(SAMPLES["ack"], pose=pose_estimate().model_dump() | {"theta": bad})


ARRAY_CASES = [
    ("scan", "ranges", lambda a, v: a.__setitem__(5, v)),
    ("odom_full", "covariance", lambda a, v: a.__setitem__((0, 0), v)),
    ("pose_estimate", "covariance", lambda a, v: a.__setitem__((2, 2), v)),
    ("trajectory", "stamps", lambda a, v: a.__setitem__(-1, v)),
    ("trajectory", "poses", lambda a, v: a.__setitem__((3, 2), v)),
]


@pytest.mark.parametrize("key,field,poke", ARRAY_CASES, ids=[f"{k}.{f}" for k, f, _ in ARRAY_CASES])
@pytest.mark.parametrize("bad", BAD_FLOATS, ids=["nan", "inf", "-inf"])
def test_non_finite_array_rejected(key, field, poke, bad):
    a = np.array(getattr(SAMPLES[key], field))
    poke(a, bad)
    with pytest.raises(pydantic.ValidationError, match=field):
        rebuild(SAMPLES[key], **{field: a})


def test_error_types_and_codes():
    assert issubclass(ProtoError, ValueError)
    for cls, code in [
        (proto.DecodeError, "decode"),
        (proto.ValidationFailed, "validation"),
        (proto.InvalidName, "invalid_name"),
        (proto.InvalidKey, "invalid_key"),
        (proto.MessageTooLarge, "oversized"),
    ]:
        assert issubclass(cls, ProtoError) and cls.code == code
    assert issubclass(proto.MessageTooLarge, proto.DecodeError)


def test_proto_imports_no_heavy_dependencies():
    code = "import proto, sys; assert not any(m in sys.modules for m in ('zenoh','gtsam','scipy','filterpy'))"
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True)


# --------------------------------------------------------------------------- Pose2D


def test_pose2d():
    p = Pose2D(x=1, y=2, theta=7.0)  # theta deliberately not normalised
    assert p.theta == 7.0
    arr = p.as_array()
    assert arr.dtype == np.float64 and arr.tolist() == [1.0, 2.0, 7.0]
    assert Pose2D().as_array().tolist() == [0.0, 0.0, 0.0]


# --------------------------------------------------------------------------- LaserScan2D


def test_scan_arrays_are_float32_readonly_and_private():
    src = np.linspace(1.0, 2.0, 100)  # float64, writeable
    s = LaserScan2D(**scan_kwargs(n=100, ranges=src))
    assert s.ranges.dtype == np.float32 and s.ranges.ndim == 1
    assert not s.ranges.flags.writeable
    with pytest.raises(ValueError):
        s.ranges[0] = 5.0
    src32 = np.ones(100, dtype=np.float32)
    s2 = LaserScan2D(**scan_kwargs(n=100, ranges=src32))
    src32[0] = 99.0  # caller's array must not alias the model's
    assert s2.ranges[0] == 1.0


def test_scan_accepts_lists():
    s = LaserScan2D(**scan_kwargs(n=3, ranges=[1, 2.5, 3]))
    assert s.ranges.tolist() == [1.0, 2.5, 3.0]


def test_scan_angles_and_valid_mask():
    s = LaserScan2D(**scan_kwargs(n=5, angle_min=-0.2, angle_increment=0.1, range_min=0.5, range_max=10,
                                  ranges=[0.0, 0.4, 0.5, 10.0, 11.0]))
    assert s.angles().dtype == np.float64
    np.testing.assert_allclose(s.angles(), [-0.2, -0.1, 0.0, 0.1, 0.2])
    assert s.valid_mask().tolist() == [False, False, True, True, False]
    zero_min = LaserScan2D(**scan_kwargs(n=2, range_min=0.0, ranges=[0.0, 1.0]))
    assert zero_min.valid_mask().tolist() == [False, True]  # 0 = no echo


def test_scan_defaults():
    kw = scan_kwargs()
    del kw["frame_id"], kw["mount"]
    s = LaserScan2D(**kw)
    assert s.frame_id == "laser" and s.mount == Pose2D()


@pytest.mark.parametrize(
    "over,match",
    [
        ({"ranges": []}, "1..8192"),
        ({"ranges": np.ones(MAX_BEAMS + 1, np.float32)}, "1..8192"),
        ({"ranges": np.ones((10, 2))}, "1-D"),
        ({"ranges": [1.0, -0.1, 2.0]}, ">= 0"),
        ({"ranges": [1e39, 1.0]}, "NaN or inf"),  # overflows float32
        ({"ranges": ["a", "b"]}, "numeric"),
        ({"ranges": [True, False]}, "numeric"),
        ({"ranges": [[1.0], [1.0, 2.0]]}, "numeric"),  # ragged
        ({"ranges": None}, "numeric"),
        ({"stamp": 0.0}, "greater than 0"),
        ({"stamp": -5.0}, "greater than 0"),
        ({"seq": -1}, "greater than or equal"),
        ({"seq": 2**63}, "less than or equal"),
        ({"angle_increment": 0.0}, "angle_increment"),
        ({"angle_increment": 0.25}, "angle_increment"),
        ({"angle_increment": -0.25}, "angle_increment"),
        ({"angle_min": 7.0}, "angle_min"),
        ({"range_min": -0.1}, "range_min"),
        ({"range_min": 30.0, "range_max": 30.0}, "range_max must be > range_min"),
        ({"range_max": 1000.5}, "range_max"),
        ({"frame_id": "front/laser"}, "frame_id"),
        ({"frame_id": ""}, "frame_id"),
    ],
)
def test_scan_rejects(over, match):
    with pytest.raises(pydantic.ValidationError, match=match):
        LaserScan2D(**scan_kwargs(**over))


def test_scan_field_of_view():
    n = 1000
    full = 2 * np.pi / (n - 1)
    LaserScan2D(**scan_kwargs(n=n, angle_min=-np.pi, angle_increment=full, ranges=np.ones(n)))  # exactly 2*pi
    with pytest.raises(pydantic.ValidationError, match="field of view"):
        LaserScan2D(**scan_kwargs(n=n, angle_min=-np.pi, angle_increment=full * 1.001, ranges=np.ones(n)))
    with pytest.raises(pydantic.ValidationError, match="last beam"):
        LaserScan2D(**scan_kwargs(n=100, angle_min=6.0, angle_increment=0.01, ranges=np.ones(100)))
    # sweeping backwards from +pi is fine
    LaserScan2D(**scan_kwargs(n=100, angle_min=np.pi, angle_increment=-0.01, ranges=np.ones(100)))


def test_scan_accepts_max_beams():
    n = MAX_BEAMS
    s = LaserScan2D(**scan_kwargs(n=n, angle_increment=2 * np.pi / n, angle_min=-np.pi, ranges=np.ones(n)))
    assert s.ranges.size == MAX_BEAMS


# --------------------------------------------------------------------------- covariance


@pytest.mark.parametrize("cls", ["odom", "pose"])
@pytest.mark.parametrize(
    "cov,match",
    [
        (np.eye(2), "3x3"),
        (np.eye(3).ravel(), "3x3"),
        (np.array([[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]), "symmetric"),
        (np.diag([1.0, -0.5, 1.0]), "positive semi-definite"),
        (np.array([[1, 2, 0], [2, 1, 0], [0, 0, 1]]), "positive semi-definite"),
    ],
)
def test_covariance_rejects(cls, cov, match):
    with pytest.raises(pydantic.ValidationError, match=match):
        if cls == "odom":
            Odometry2D(stamp=1, x=0, y=0, theta=0, covariance=cov)
        else:
            pose_estimate(covariance=cov)


def test_covariance_tolerances_and_symmetrisation():
    c = COV.copy()
    c[0, 1] += 1e-12  # within 1e-9 relative
    p = pose_estimate(covariance=c)
    assert np.array_equal(p.covariance, p.covariance.T)
    assert p.covariance.dtype == np.float64 and not p.covariance.flags.writeable
    pose_estimate(covariance=np.zeros((3, 3)))  # singular but PSD
    pose_estimate(covariance=np.diag([1e6, 1e6, 0.0]))
    big_singular = np.outer([1e3, 2e3, 3e3], [1e3, 2e3, 3e3])  # rank 1, eigvalsh round-off ~1e-10
    pose_estimate(covariance=big_singular)


def test_covariance_required_for_estimate_optional_for_odom():
    assert SAMPLES["odom_min"].covariance is None
    with pytest.raises(pydantic.ValidationError, match="covariance"):
        PoseEstimate2D(stamp=1, x=0, y=0, theta=0, source="graph")


# --------------------------------------------------------------------------- others


def test_odometry_and_estimate_as_array():
    assert SAMPLES["odom_full"].as_array().tolist() == [1.0, 2.0, -0.5]
    assert SAMPLES["pose_estimate"].as_array().tolist() == [1.5, -2.0, 0.3]


def test_pose_estimate_source_and_frames():
    with pytest.raises(pydantic.ValidationError, match="source"):
        pose_estimate(source="magic")
    with pytest.raises(pydantic.ValidationError, match="child_frame_id"):
        pose_estimate(child_frame_id="base link")
    p = pose_estimate()
    assert (p.frame_id, p.child_frame_id) == ("map", "base_link")


def test_trajectory():
    t = SAMPLES["trajectory"]
    assert len(t) == 500 and t.poses.shape == (500, 3) and t.stamps.dtype == np.float64
    Trajectory2D(robot="r1", stamps=[1.0, 1.0, 2.0], poses=np.zeros((3, 3)))  # equal stamps OK
    for kw, match in [
        ({"stamps": [2.0, 1.0], "poses": np.zeros((2, 3))}, "non-decreasing"),
        ({"stamps": [1.0, 2.0], "poses": np.zeros((3, 3))}, "2 stamps but 3 poses"),
        ({"stamps": [1.0, 2.0], "poses": np.zeros((2, 2))}, r"\(N, 3\)"),
        ({"stamps": [1.0, 2.0], "poses": np.zeros(6)}, r"\(N, 3\)"),
        ({"stamps": np.zeros((2, 1)), "poses": np.zeros((2, 3))}, "1-D"),
        ({"stamps": [1.0], "poses": np.zeros((1, 3)), "robot": "r*"}, "robot"),
    ]:
        kw.setdefault("robot", "r1")
        with pytest.raises(pydantic.ValidationError, match=match):
            Trajectory2D(**kw)


def test_trajectory_size_limit():
    n = MAX_TRAJECTORY + 1
    with pytest.raises(pydantic.ValidationError, match="longer than"):
        Trajectory2D(robot="r1", stamps=np.arange(n, dtype=np.float64), poses=np.zeros((1, 3)))
    with pytest.raises(pydantic.ValidationError, match="longer than"):
        Trajectory2D(robot="r1", stamps=[0.0], poses=np.zeros((n, 3)))


def test_scan_ack():
    a = SAMPLES["ack"]
    assert a.pose == pose_estimate()
    with pytest.raises(pydantic.ValidationError, match="processing_ms"):
        rebuild(a, processing_ms=-1.0)


def test_error_reply():
    with pytest.raises(pydantic.ValidationError, match="message"):
        ErrorReply(code="internal", message="x" * 2001, key="", stamp=1.0)
    with pytest.raises(pydantic.ValidationError, match="code"):
        ErrorReply(code="no spaces", message="", key="", stamp=1.0)
    r = ErrorReply.make("backpressure", "y" * 5000, key="k" * 5000, seq=3)
    assert len(r.message) == 2000 and len(r.key) <= 1024 and r.seq == 3 and r.stamp > 0
    assert ErrorReply.from_exception(proto.InvalidKey("bad key")).code == "invalid_key"
    assert ErrorReply.from_exception(RuntimeError("boom")).code == "internal"


def test_status_models():
    s = SAMPLES["service_status"]
    assert [r.name for r in s.robots] == ["r1", "r2"]
    assert RobotStatus(name="r9").keyframes == 0
    with pytest.raises(pydantic.ValidationError, match="keyframes"):
        RobotStatus(name="r1", keyframes=-1)
    with pytest.raises(pydantic.ValidationError, match="errors_by_code"):
        RobotStatus(name="r1", errors_by_code={"decode": -1})
    with pytest.raises(pydantic.ValidationError, match="errors_by_code"):
        RobotStatus(name="r1", errors_by_code={"$nd": 1})
    with pytest.raises(pydantic.ValidationError, match="uptime_s"):
        ServiceStatus(version="1", uptime_s=-1.0)


def test_equality_compares_array_contents():
    a = LaserScan2D(**scan_kwargs(n=10, ranges=np.ones(10)))
    b = LaserScan2D(**scan_kwargs(n=10, ranges=np.ones(10)))
    c = LaserScan2D(**scan_kwargs(n=10, ranges=np.full(10, 2.0)))
    assert a == b and hash(a) == hash(b)
    assert a != c
    assert a != "not a scan"


# --------------------------------------------------------------------------- PoseQuery


@pytest.mark.parametrize(
    "params,stamp",
    [
        ("", None),
        ("stamp=976052883.08", 976052883.08),
        ("?stamp=12.5", 12.5),
        ("stamp=1e9", 1e9),
        ("_time=[..];stamp=3", 3.0),  # zenoh-reserved parameters are ignored
        ("stamp=4&", 4.0),
    ],
)
def test_parse_pose_query(params, stamp):
    assert parse_pose_query(params).stamp == stamp


@pytest.mark.parametrize(
    "params", ["stamp=", "stamp", "stamp=abc", "stamp=nan", "stamp=inf", "stamp=-1", "stamp=0", "stmap=1", "stamp=1;stamp=2"]
)
def test_parse_pose_query_rejects(params):
    with pytest.raises(ValidationFailed) as ei:
        parse_pose_query(params)
    assert "PoseQuery" in str(ei.value)


def test_pose_query_to_parameters_round_trip():
    q = PoseQuery(stamp=976052883.0812345)
    assert parse_pose_query(q.to_parameters()) == q
    assert PoseQuery().to_parameters() == ""


def test_relocalize_query_is_strict():
    from proto.errors import ValidationFailed
    from proto.models import parse_relocalize_query

    assert parse_relocalize_query("").hint is None
    q = parse_relocalize_query("x=1.5;y=-2;theta=0.1;sigma_xy=0.5")
    assert q.hint == (1.5, -2.0, 0.1) and q.sigma_xy == 0.5
    assert parse_relocalize_query(q.to_parameters()) == q
    for bad in ("x=1", "x=1;y=2", "x=nan;y=0;theta=0", "x=1;y=2;theta=3;sigma_xy=-1", "z=1", "x=1;x=2;y=0;theta=0",
                "x=;y=0;theta=0", "sigma_theta=inf"):
        with pytest.raises(ValidationFailed):
            parse_relocalize_query(bad)
