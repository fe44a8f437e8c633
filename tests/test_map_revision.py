"""What the service publishes for viewers: a MapRevision when a robot's map changed, its
accepted loop closures as segments on a query, and a read-only operator account."""

from __future__ import annotations

import numpy as np
import pytest

from client.access import AccessControl, acl_rules
from proto import keys, wire
from proto.errors import BadInput
from proto.models import LoopClosures2D, MapRevision
from tests.test_service_support import harness, odom, scan  # noqa: F401

pytestmark = pytest.mark.integration


def test_revision_follows_keyframes_and_loops_answer(harness):  # noqa: F811
    h = harness()
    revs = h.collect(keys.revision("r1"), MapRevision)
    # standing still: one keyframe at the start, then no change of the map
    for i in range(4):
        h.send("r1", odom(i))
        h.send("r1", scan(i))
    h.idle(r1=8)
    assert revs.wait_count(1)
    first = revs.snapshot()
    assert len(first) == 1 and first[0].revision == 1 and first[0].keyframes == 1 and first[0].kind == "laser2d"
    # driving 0.3 m per scan: a keyframe each time, so a new revision each time
    for i in range(4, 8):
        x = 0.3 * (i - 3)
        h.send("r1", odom(i, x=x))
        h.send("r1", scan(i, x=x))
    h.idle(r1=16)
    final = h.service.robot("r1").revision
    assert final >= 3
    assert revs.wait_for(lambda items: len(items) >= final)   # every revision published arrives
    got = revs.snapshot()
    assert [r.revision for r in got] == list(range(1, len(got) + 1))
    assert got[-1].keyframes > first[0].keyframes
    ok, loops = h.get_one(keys.loops("r1"))
    assert ok and isinstance(loops, LoopClosures2D) and loops.robot == "r1"
    assert loops.segments.shape[1] == 4 and loops.revision == got[-1].revision
    ok, err = h.get_one(keys.loops("r1") + "?x=1")
    assert not ok and err.code == "validation"


def test_loop_closures_message_round_trips_and_refuses_bad_segments():
    m = LoopClosures2D(robot="r1", stamp=1.0, revision=3, segments=np.arange(8.0).reshape(2, 4))
    back = wire.decode(wire.encode(m))
    assert back == m and back.segments.shape == (2, 4)
    for bad in (np.zeros((2, 3)), np.array([[0.0, 1.0, np.nan, 2.0]])):
        with pytest.raises(Exception):
            LoopClosures2D(robot="r1", stamp=1.0, segments=bad)
    assert keys.parse(keys.revision("r1")).kind == "revision"
    assert keys.parse(keys.loops("r1")).kind == "loops"


def test_operator_account_reads_everything_and_publishes_nothing(tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("zenloc:s\nr1:p\nops:o\n")
    ac = AccessControl.from_users(users, operators=["ops"])
    assert ac.robots == ["r1"] and ac.operators == ["ops"]
    rules = acl_rules(ac)
    by_id = {r["id"]: r for r in rules["rules"]}
    assert by_id["operator.asks"]["messages"] == ["declare_subscriber", "query"]
    assert by_id["operator.asks"]["flows"] == ["ingress"]
    # no rule an operator has lets it put anything in
    ops_rules = next(p["rules"] for p in rules["policies"] if p["subjects"] == ["operator.accounts"])
    assert not any("put" in by_id[r]["messages"] and "ingress" in by_id[r]["flows"] for r in ops_rules)
    with pytest.raises(BadInput, match="not in"):
        AccessControl.from_users(users, operators=["nobody"])
    with pytest.raises(Exception, match="two roles"):
        AccessControl(robots=["a"], operators=["a"])
