"""Fuzzing the service (issue 7): malformed input on every key while a valid robot replays a
real Intel segment, and the fixes it led to. The full 10,000 cases: benchmarks/bench_fuzz.py."""

from __future__ import annotations

from proto import keys, wire
from tests.test_service_support import harness, odom, wait_until  # noqa: F401


# --------------------------------------------------------------------------- what the fuzz found


def test_refusals_no_robot_status_counts_are_in_the_service_status(harness):
    h = harness()
    h.put("zenloc/a b/odom", wire.encode(odom(0)))   # no valid robot in the key: no errors key
    h.put(keys.odom("newbie"), b"junk")              # a robot it does not create
    assert wait_until(lambda: h.get_one(keys.status())[1].unattributed_errors == {"invalid_key": 1, "decode": 1})
    assert h.service.robots == []
