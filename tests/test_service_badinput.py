"""Every class of bad input on every listened key: an ErrorReply, a count, and a service
that keeps serving a good robot afterwards. Nothing bad reaches a pipeline."""

from __future__ import annotations

import os

import numpy as np
import pytest

from proto import keys, wire
from proto.models import MAX_BEAMS, LaserScan2D, Odometry2D, ScanAck
from tests.test_service_support import (  # noqa: F401 (fixture)
    T0,
    harness,
    odom,
    raw,
    reframe,
    scan,
    status_of,
    wait_until,
)

pytestmark = pytest.mark.timeout(60)


def _set(path: str, value):
    def mutate(header: dict) -> None:
        node = header
        *parents, leaf = path.split(".")
        for p in parents:
            node = node[p]
        node[leaf] = value
    return mutate


def _bad_odometry() -> dict[str, tuple[bytes, str]]:
    good = wire.encode(odom(0))
    with_cov = wire.encode(Odometry2D(stamp=T0, x=0, y=0, theta=0, covariance=np.eye(3) * 0.01))
    return {
        "random bytes": (os.urandom(64), "decode"),
        "empty": (b"", "decode"),
        "truncated": (good[:-5], "decode"),
        "truncated array": (with_cov[:-8], "decode"),
        "trailing garbage": (good + b"\0", "decode"),
        "NaN field": (reframe(good, _set("x", float("nan")), allow_nan=True), "decode"),
        "inf field": (reframe(good, _set("theta", float("inf")), allow_nan=True), "decode"),
        "overflow to inf": (reframe(good, _set("y", raw("1e400"))), "validation"),
        "NaN in covariance": (wire.encode(Odometry2D.model_construct(
            stamp=T0, x=0.0, y=0.0, theta=0.0, covariance=np.full((3, 3), np.nan), vx=None, vy=None,
            omega=None)), "validation"),
        "wrong covariance shape": (wire.encode(Odometry2D.model_construct(
            stamp=T0, x=0.0, y=0.0, theta=0.0, covariance=np.eye(2), vx=None, vy=None, omega=None)),
            "validation"),
        "extra field": (reframe(good, _set("z", 1.0)), "validation"),
        "missing field": (reframe(good, lambda h: h.pop("x")), "validation"),
        "text for a number": (reframe(good, _set("x", "one")), "validation"),
        "bool for a number": (reframe(good, _set("x", [True])), "validation"),
        "zero stamp": (reframe(good, _set("stamp", 0.0)), "validation"),
        "wrong message type": (wire.encode(scan(0)), "decode"),
        "oversized payload": (os.urandom(5 << 20), "oversized"),
    }


def _bad_scans() -> dict[str, tuple[bytes, str]]:
    good = wire.encode(scan(0))
    fields = {k: getattr(scan(0), k) for k in LaserScan2D.model_fields}
    return {
        "random bytes": (os.urandom(300), "decode"),
        "truncated": (good[: len(good) // 2], "decode"),
        "NaN field": (reframe(good, _set("angle_min", float("nan")), allow_nan=True), "decode"),
        "NaN in mount": (reframe(good, _set("mount.x", float("nan")), allow_nan=True), "decode"),
        "inf range_max": (reframe(good, _set("range_max", raw("-1e400"))), "validation"),
        "NaN in ranges": (wire.encode(LaserScan2D.model_construct(
            **{**fields, "ranges": np.full(360, np.nan, np.float32)})), "validation"),
        "inf in ranges": (wire.encode(LaserScan2D.model_construct(
            **{**fields, "ranges": np.full(360, np.inf, np.float32)})), "validation"),
        "negative ranges": (wire.encode(LaserScan2D.model_construct(
            **{**fields, "ranges": -np.ones(360, np.float32)})), "validation"),
        "no beams": (wire.encode(LaserScan2D.model_construct(
            **{**fields, "ranges": np.zeros(0, np.float32)})), "validation"),
        "2-D ranges": (wire.encode(LaserScan2D.model_construct(
            **{**fields, "ranges": np.ones((2, 180), np.float32)})), "validation"),
        "too many beams": (wire.encode(LaserScan2D.model_construct(
            **{**fields, "ranges": np.ones(MAX_BEAMS + 1, np.float32), "angle_increment": 1e-4})),
            "validation"),
        "field of view over 2 pi": (reframe(good, _set("angle_increment", 0.2)), "validation"),
        "integer ranges dtype": (reframe(good, _set("ranges.$nd.dtype", "<i4")), "decode"),
        "extra field": (reframe(good, _set("intensities", [1.0])), "validation"),
        "negative seq": (reframe(good, _set("seq", -1)), "validation"),
        "bad frame_id": (reframe(good, _set("frame_id", "a/b")), "validation"),
        "wrong message type": (wire.encode(odom(0)), "decode"),
        "oversized payload": (os.urandom(5 << 20), "oversized"),
    }


BAD = [("odom", name, data, code) for name, (data, code) in _bad_odometry().items()] + \
      [("scan", name, data, code) for name, (data, code) in _bad_scans().items()]


@pytest.mark.parametrize("kind,name,data,code", BAD, ids=[f"{k}-{n}" for k, n, _, _ in BAD])
def test_bad_payload_gets_an_error_reply_and_never_reaches_the_pipeline(harness, kind, name, data, code):
    h = harness()
    errors = h.errors("r1")
    acks = h.collect(keys.ack("r1"), ScanAck)
    h.send("r1", odom(0))  # r1 exists, so its counters see the bad message too
    h.idle(r1=1)
    key = keys.odom("r1") if kind == "odom" else keys.scan("r1", "laser")
    h.put(key, data)
    err = errors.wait_count(1)[0]
    assert err.code == code, err
    assert err.key == key and err.message and err.stamp > 0
    st = status_of(h, "r1")
    if kind == "odom":
        assert (st.odom_received, st.odom_rejected) == (2, 1)
    else:
        assert (st.scans_received, st.scans_rejected, st.scans_processed) == (1, 1, 0)
    assert st.errors_by_code == {code: 1}
    assert st.keyframes == 0 and not acks.snapshot()  # undecodable: no seq to ack
    h.assert_serves("r1")
    h.assert_serves("good")


@pytest.mark.parametrize("kind", ["odom", "scan"])
def test_bad_input_from_a_new_robot_is_answered_without_creating_it(harness, kind):
    h = harness()
    errors = h.errors("newbie")
    key = keys.odom("newbie") if kind == "odom" else keys.scan("newbie", "laser")
    h.put(key, b"not a zenloc message")
    assert errors.wait_count(1)[0].code == "decode"
    assert "newbie" not in h.service.robots
    assert h.service.unattributed["decode"] == 1
    ok, err = h.get_one(keys.pose("newbie"))
    assert not ok and err.code == "unknown_robot"


def test_time_going_backwards_is_refused(harness):
    h = harness()
    errors = h.errors("r1")
    acks = h.collect(keys.ack("r1"), ScanAck)
    h.send("r1", odom(5))
    h.send("r1", odom(3))  # backwards
    h.send("r1", odom(5))  # equal is fine
    h.send("r1", scan(6, seq=1))
    h.send("r1", scan(4, seq=2))  # backwards
    got = sorted(errors.wait_count(2), key=lambda e: e.key)  # odom and scan arrive on separate threads
    assert [(e.code, e.key, e.seq) for e in got] == [("time_backwards", "zenloc/r1/odom", None),
                                                      ("time_backwards", "zenloc/r1/scan/laser", 2)]
    assert all("before the previous" in e.message for e in got)
    assert sorted((a.seq, a.accepted) for a in acks.wait_count(2)) == [(1, True), (2, False)]
    h.idle(r1=5)
    st = status_of(h, "r1")
    assert (st.odom_rejected, st.scans_rejected, st.scans_processed) == (1, 1, 1)
    ok, traj = h.get_one(keys.trajectory("r1"))
    assert ok and len(traj) == 1  # the refused scan never reached the graph
    h.assert_serves("r1")


@pytest.mark.parametrize("key", [
    "zenloc/*/odom",            # a wildcard put: no robot to answer
    "zenloc/a$*b/odom",
    "zenloc/a b/odom",
    "zenloc/" + "x" * 65 + "/odom",
    "zenloc/*/scan/laser",
    "zenloc/r$*/scan/*",
])
def test_invalid_robot_names_are_logged_and_counted(harness, key, caplog):
    h = harness()
    wild = h.collect("zenloc/**")
    h.put(key, wire.encode(odom(0) if key.endswith("odom") else scan(0)))
    assert wait_until(lambda: h.service.unattributed["invalid_key"] == 1)
    assert h.service.robots == []
    # the count comes first, the log line just after it on zenoh's thread: wait for it too
    assert wait_until(lambda: any("invalid_key" in r.getMessage() for r in caplog.records))
    h.assert_serves("good")
    published = [k for k in wild.keys if "/errors" in k or "/ack" in k]
    assert published == [], published


def test_zenoh_refuses_malformed_key_expressions_itself(harness):
    import zenoh

    h = harness()
    with pytest.raises(zenoh.ZError):
        h.put("zenloc/a*b/odom", wire.encode(odom(0)))
    h.assert_serves("good")


@pytest.mark.parametrize("key", ["zenloc/r1/odometry", "zenloc/r1/odom/extra", "zenloc/r1/scan"])
def test_wrong_key_layout_is_answered_on_the_robots_errors(harness, key):
    h = harness()
    errors = h.errors("r1")
    h.put(key, wire.encode(odom(0)))
    err = errors.wait_count(1)[0]
    assert err.code == "invalid_key" and err.key == key
    h.assert_serves("r1")


def test_invalid_sensor_name_is_answered_on_the_robots_errors(harness):
    h = harness()
    errors = h.errors("r1")
    h.put("zenloc/r1/scan/front laser", wire.encode(scan(0)))
    err = errors.wait_count(1)[0]
    assert err.code == "invalid_key" and "sensor" in err.message
    h.assert_serves("r1")


def test_a_flood_of_bad_input_is_rate_limited_in_the_log(harness, caplog):
    h = harness()
    errors = h.errors("r1")
    for _ in range(200):
        h.put(keys.odom("r1"), b"junk")
    errors.wait_count(200, timeout=10)
    lines = [r for r in caplog.records if "refused" in r.getMessage()]
    assert 1 <= len(lines) <= 2, len(lines)  # one line per (robot, code) per 5 s
    h.assert_serves("r1")
    st = h.service.unattributed
    assert st["decode"] == 200
