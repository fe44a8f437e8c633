"""One scan is one transaction: when a step of it fails (a graph update the solver cannot
take), the robot is put back as it was before the scan, the scan is refused, and the robot
goes on as if that scan had never come (a real Intel segment)."""

from __future__ import annotations

import numpy as np
import pytest

from formats.carmen import OdomRecord
from frontends.scan2d import ranges_to_points
from graph.pose_graph import PoseGraph2D
from pipelines.mapping2d import LaserMapping
from proto.errors import GraphFailed, TimeBackwards
from proto.factors import RelativePoseFactor

pytestmark = pytest.mark.realdata


def _run(records, fail_at_keyframe=None, skip_stamp=None):
    pipe = LaserMapping("intel")
    failed = []
    real = pipe.graph.add_keyframe

    def add_keyframe(key, stamp, initial, factors=()):
        if key == fail_at_keyframe and not failed:
            real(key, stamp, initial, factors)          # the update goes in, then something breaks
            raise RuntimeError("Indeterminant linear system detected while working near variable 7")
        return real(key, stamp, initial, factors)

    pipe.graph.add_keyframe = add_keyframe
    for r in records:
        if isinstance(r, OdomRecord):
            pipe.add_odometry(r.stamp, (r.x, r.y, r.theta))
        elif r.stamp != skip_stamp:
            pts = ranges_to_points(r.ranges, r.angle_min, r.angle_increment, 0.0, r.range_max, r.mount,
                                   pipe.config.laser.max_range)
            try:
                pipe.add_scan(r.stamp, pts, r.odom)
            except GraphFailed:
                failed.append(r.stamp)
    return pipe, failed


def test_a_failed_graph_update_leaves_the_robot_as_before_that_scan(intel_head):
    records = [r for r in intel_head.records if r.stamp - intel_head.records[0].stamp < 120]
    broken, failed = _run(records, fail_at_keyframe=40)
    assert len(failed) == 1 and broken.failed_scans == 1
    clean, none = _run(records, skip_stamp=failed[0])    # the same log without that scan
    assert none == []
    s1, p1 = broken.trajectory()
    s2, p2 = clean.trajectory()
    np.testing.assert_array_equal(s1, s2)
    d = np.hypot(*(p1[:, :2] - p2[:, :2]).T)
    assert d.max() < 0.005                               # a rebuilt graph: the same optimum
    assert len(broken.graph) == len(clean.graph) and len(broken.keyframes) == len(clean.keyframes)
    assert len(broken.places) == len(clean.places) == len(clean.keyframes)   # its place forgotten too
    assert [f.kind for f in broken.graph.factors] == [f.kind for f in clean.graph.factors]


def test_refused_input_changes_nothing_and_costs_no_rebuild(intel_head):
    records = [r for r in intel_head.records if r.stamp - intel_head.records[0].stamp < 30]
    pipe, _ = _run(records)
    before = (pipe.graph.checkpoint(), pipe.frontend.checkpoint()[2], pipe.scans_processed)
    isam = pipe.graph.isam
    with pytest.raises(TimeBackwards):
        pipe.add_scan(records[0].stamp, np.zeros((50, 2)), (0.0, 0.0, 0.0))
    assert (pipe.graph.checkpoint(), pipe.frontend.checkpoint()[2], pipe.scans_processed) == before
    assert pipe.graph.isam is isam and pipe.failed_scans == 0


def test_graph_rollback_forgets_what_came_after_the_mark():
    g = PoseGraph2D()
    for k in range(5):
        f = [RelativePoseFactor(k - 1, k, np.array([1.0, 0, 0]), np.eye(3) * 1e-4, "scan")] if k else []
        g.add_keyframe(k, float(k), np.array([float(k), 0.0, 0.0]), f)
        g.add_scan(float(k), k, np.zeros(3))
    mark = g.checkpoint()
    loop = RelativePoseFactor(0, 4, np.array([4.0, 0.1, 0]), np.eye(3) * 1e-4, "loop", robust=True)
    g.add_keyframe(5, 5.0, np.array([5.0, 0.0, 0.0]),
                   [RelativePoseFactor(4, 5, np.array([1.0, 0, 0]), np.eye(3) * 1e-4, "scan"), loop])
    g.add_scan(5.0, 5, np.zeros(3))
    assert g.rollback(mark) and g.checkpoint() == mark and not g.rollback(mark)
    assert g.keys == [0, 1, 2, 3, 4] and len(g.scans) == 5 and g.loop_closures == 0
    np.testing.assert_allclose(g.poses()[:, 0], np.arange(5.0), atol=1e-6)
    g.add_keyframe(5, 5.0, np.array([5.0, 0.0, 0.0]),
                   [RelativePoseFactor(4, 5, np.array([1.0, 0, 0]), np.eye(3) * 1e-4, "scan")])
    assert g.pose(5, fresh=True) == pytest.approx([5.0, 0.0, 0.0], abs=1e-6)
