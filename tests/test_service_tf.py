"""REP-105: the service publishes map -> odom, the graph's correction to the robot's odometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from proto import keys
from proto.models import ErrorReply, Odometry2D, PoseEstimate2D, Transform2D
from tests.test_service_support import Collector, harness, odom, scan  # noqa: F401 (fixture)

pytestmark = pytest.mark.timeout(120)


def _compose(a, b) -> np.ndarray:
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2]])


def test_no_transform_before_a_scan(harness):
    h = harness()
    h.send("r1", odom(0))
    h.idle(r1=1)
    ok, reply = h.get_one(keys.tf("r1"))
    assert not ok and isinstance(reply, ErrorReply) and reply.code == "not_ready"
    ok, reply = h.get_one(keys.tf("r1") + "?x=1")
    assert not ok and reply.code == "validation"


def test_map_to_odom_lifts_odometry_onto_the_fused_pose(harness):
    """Odometry that over-states travel: the scans pin the robot in the room, so the fused
    pose stays put while odometry drifts; map -> odom is exactly that difference."""
    h = harness()
    tfs = h.collect(keys.tf("r1"), Transform2D)
    poses = h.collect(keys.pose("r1"), PoseEstimate2D)
    n = 0
    last_odom = None
    for i in range(12):
        # the robot stands still in the room; its odometry creeps along x and turns
        last_odom = Odometry2D(stamp=odom(2 * i).stamp, x=0.02 * i, y=0.0, theta=0.004 * i)
        h.send("r1", last_odom)
        h.send("r1", scan(2 * i + 1, seq=i, with_odom=False))
        n += 2
    h.send("r1", Odometry2D(stamp=odom(30).stamp, x=last_odom.x, y=0.0, theta=last_odom.theta))
    h.idle(r1=n + 1)
    got = tfs.wait_count(1)
    assert all(t.frame_id == "map" and t.child_frame_id == "odom" for t in got)
    # a transform only when it moved: fewer than one per odometry message
    assert len(got) <= 13
    last_fused = lambda items: [p for p in items if p.source == "fused" and p.stamp == odom(30).stamp]  # noqa: E731
    assert poses.wait_for(last_fused), [(p.source, p.stamp) for p in poses.snapshot()[-3:]]
    fused = last_fused(poses.snapshot())[-1]
    ok, latest = h.get_one(keys.tf("r1"))
    assert ok and tfs.wait_for(lambda items: items[-1] == latest), "the query answers the last one published"
    lifted = _compose(latest.as_array(), (last_odom.x, last_odom.y, last_odom.theta))
    # within the publishing threshold (0.1 mm, 1e-5 rad)
    assert np.abs(lifted[:2] - fused.as_array()[:2]).max() < 2e-4
    assert abs(math.remainder(lifted[2] - fused.theta, math.tau)) < 2e-5
    # and it is a real correction: odometry crept 22 cm, the scans say the robot did not move
    assert abs(latest.x) > 0.1
