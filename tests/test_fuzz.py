"""Fuzzing the service (issue 7): malformed input on every key while a valid robot replays a
real Intel segment, and the fixes it led to. The full 10,000 cases: benchmarks/bench_fuzz.py."""

from __future__ import annotations

import time
from collections import Counter

import pytest

from proto import keys, wire
from proto.errors import ValidationFailed
from proto.models import MAX_STAMP, LaserScan2D, Odometry2D, ScanAck, SpinningSweep, TurntableFrame
from tests.fuzz import (CATEGORIES, SCAN_TYPES, Context, _construct, _set, expected_errors_by_code, frame, generate,
                        head, run_replay, sweep, tally, trajectory_difference)
from tests.test_service_support import T0, harness, odom, reframe, scan, status_of, wait_until  # noqa: F401

ROBOT = "intel"
SCANS = (LaserScan2D, SpinningSweep, TurntableFrame)


# --------------------------------------------------------------------------- the fuzz, short form


@pytest.mark.integration
@pytest.mark.realdata
@pytest.mark.timeout(240)
def test_malformed_input_on_every_key_leaves_a_replaying_robot_undisturbed(intel_head):
    log = head(intel_head, 60.0)
    n = 400
    clean = run_replay(log, ROBOT)
    run = run_replay(log, ROBOT, generate(7, Context.of(log, ROBOT, n)), n)

    assert clean.replay_error is None and clean.valid_refused() == []
    assert run.replay_error is None and run.alive and run.crashes == 0
    assert run.valid_refused() == [], run.valid_refused()
    wrong = [v for v in run.verdicts if v.result != "expected" or v.accepted]
    assert not wrong, [(v.case.category, v.case.key, v.case.what, v.case.code, v.result, v.got, v.accepted)
                       for v in wrong[:10]]
    assert len(run.verdicts) == n and not run.unmatched and not run.ghosts_created
    # the counts agree: the valid robot's own, and those of keys naming no robot it has
    assert run.robot_status.errors_by_code == expected_errors_by_code(run.verdicts, ROBOT)
    assert run.status.unattributed_errors == Counter(
        v.case.code for v in run.verdicts if not v.case.query and v.case.target != "valid")
    # the valid robot ends where a clean replay of the same segment ends
    dxy, dtheta = trajectory_difference(clean.trajectory, run.trajectory)
    assert dxy < 1e-3 and dtheta < 1e-3, (dxy, dtheta)
    assert len(run.trajectory) == len(log.scans)
    # and the fuzz reached every category, every input type, the valid robot's keys and others'
    per_category = tally(run.verdicts, lambda c: c.category)
    assert set(per_category) == {name for name, _ in CATEGORIES if name != "query"} | {"bad_query", "query_no_answer"}
    labels = set(tally(run.verdicts, lambda c: c.label))
    assert {"odom", "bad layout"} | {f"scan {t}" for t in SCAN_TYPES} <= labels
    assert {"pose?", "trajectory?", "status?", "map?", "relocalize?", "plan?", "explore?", "zenloc/status?"} <= labels
    targets = Counter(v.case.target for v in run.verdicts)
    assert min(targets[t] for t in ("valid", "ghost", "bad_name")) >= 8, targets


def test_the_generator_is_seeded_and_says_what_it_expects():
    ctx = Context("r1", "laser", 1000.0, 1100.0, 300)
    a, b = list(generate(3, ctx)), list(generate(3, ctx))
    same = [(c.key, c.payload, c.parameters, c.code) for c in a]
    assert same == [(c.key, c.payload, c.parameters, c.code) for c in b]
    assert [c.payload for c in a] != [c.payload for c in generate(4, ctx)]
    for c in a:  # what the contract alone decides, checked without a service
        if c.query or c.target == "bad_name" or c.code not in ("decode", "validation"):
            continue
        if c.category == "wrong_type" and c.code == "validation":
            continue  # well-formed: refused by the robot it is sent to
        with pytest.raises(Exception) as info:
            wire.decode(c.payload, expected=Odometry2D if c.label == "odom" else SCANS)
        assert getattr(info.value, "code", None) == c.code, (c.category, c.what, info.value)


# --------------------------------------------------------------------------- what the fuzz found


def test_refusals_no_robot_status_counts_are_in_the_service_status(harness):
    h = harness()
    h.put("zenloc/a b/odom", wire.encode(odom(0)))   # no valid robot in the key: no errors key
    h.put(keys.odom("newbie"), b"junk")              # a robot it does not create
    assert wait_until(lambda: h.get_one(keys.status())[1].unattributed_errors == {"invalid_key": 1, "decode": 1})
    assert h.service.robots == []


@pytest.mark.parametrize("stamp", [1e12, 1.7e18, 1e300])
def test_absurd_absolute_stamps_are_refused_by_the_contract(harness, stamp):
    for msg in (odom(0), scan(0), sweep(T0, 1), frame(T0, 1)):
        data = wire.encode(msg)
        bad = (_construct(msg, stamp=stamp, line_stamps=msg.line_stamps - msg.stamp + stamp)
               if hasattr(msg, "line_stamps") else reframe(data, _set("stamp", stamp)))
        with pytest.raises(ValidationFailed, match="stamp"):
            wire.decode(bad)
    wire.decode(wire.encode(Odometry2D(stamp=MAX_STAMP, x=0.0, y=0.0, theta=0.0)))  # the limit itself is fine
    h = harness()
    errors = h.errors("nanos")
    h.put(keys.odom("nanos"), reframe(wire.encode(odom(0)), _set("stamp", stamp)))
    assert errors.wait_count(1)[0].code == "validation"
    assert "nanos" not in h.service.robots  # accepted, the robot would have lived on nanoseconds


def test_a_stamp_far_ahead_is_refused_and_the_robot_goes_on(harness):
    h = harness()
    errors = h.errors("r1")
    acks = h.collect(keys.ack("r1"), ScanAck)
    h.send("r1", odom(0))
    h.send("r1", scan(1, seq=1))
    h.send("r1", Odometry2D(stamp=T0 + 1e6, x=0.0, y=0.0, theta=0.0))   # 11 days ahead
    h.send("r1", scan(0, seq=99).model_copy(update={"stamp": T0 + 1e6}))
    h.send("r1", odom(2))   # accepted: the jump did not move the robot's clock
    h.send("r1", scan(3, seq=3))
    got = sorted(errors.wait_count(2), key=lambda e: e.key)
    assert [(e.code, e.key, e.seq) for e in got] == [("stamp_jump", "zenloc/r1/odom", None),
                                                      ("stamp_jump", "zenloc/r1/scan/laser", 99)]
    assert all("max_stamp_jump" in e.message for e in got)
    assert sorted((a.seq, a.accepted) for a in acks.wait_count(3)) == [(1, True), (3, True), (99, False)]
    h.idle(r1=6)
    st = status_of(h, "r1")
    assert (st.odom_rejected, st.scans_rejected, st.scans_processed) == (1, 1, 2)
    assert st.errors_by_code == {"stamp_jump": 2}


def test_the_stamp_jump_allowance_grows_with_the_wall_time_passed(harness):
    h = harness(max_stamp_jump=0.5)
    errors = h.errors("r1")
    h.send("r1", odom(0))
    h.send("r1", scan(0, seq=1).model_copy(update={"stamp": T0 + 3.0}))  # no scan yet: against the odometry
    time.sleep(1.0)
    h.send("r1", Odometry2D(stamp=T0 + 1.2, x=0.0, y=0.0, theta=0.0))  # 1.2 s ahead after 1 s: within 0.5 + 1
    h.send("r1", Odometry2D(stamp=T0 + 9.0, x=0.0, y=0.0, theta=0.0))  # 7.8 s ahead at once: not
    got = errors.wait_count(2)
    h.idle(r1=4)
    assert sorted((e.code, e.key) for e in got) == [("stamp_jump", "zenloc/r1/odom"),
                                                     ("stamp_jump", "zenloc/r1/scan/laser")]
    st = status_of(h, "r1")
    assert (st.odom_received, st.odom_rejected, st.last_stamp) == (3, 1, pytest.approx(T0 + 1.2))


@pytest.mark.parametrize("other", ["sweep", "frame"])
def test_a_scan_of_another_type_is_refused_before_it_moves_the_robots_clock(harness, other):
    h = harness()
    errors = h.errors("r1")
    acks = h.collect(keys.ack("r1"), ScanAck)
    h.send("r1", odom(0))
    h.send("r1", scan(1, seq=1))
    ahead = (sweep if other == "sweep" else frame)(T0 + 5.0, 77)  # well-formed, a few seconds ahead
    h.put(keys.scan("r1", "laser"), wire.encode(ahead))
    h.send("r1", scan(2, seq=2))
    err = errors.wait_count(1)[0]
    assert err.code == "validation" and err.seq == 77
    assert ("sweeps are refused" if other == "sweep" else "turntable frames are refused") in err.message
    assert sorted((a.seq, a.accepted) for a in acks.wait_count(3)) == [(1, True), (2, True), (77, False)]
    h.idle(r1=4)
    assert status_of(h, "r1").scans_processed == 2
