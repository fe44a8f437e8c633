"""The transport-free pipeline on the first minutes of the real Intel log."""

import numpy as np
import pytest

from frontends.scan2d import ranges_to_points
from formats.carmen import OdomRecord
from proto.errors import NotReady, TimeBackwards
from evaluation.relations import load_relations, relation_error
from pipelines.mapping2d import LaserMapping

pytestmark = pytest.mark.realdata


def _points(r, pipe):
    return ranges_to_points(r.ranges, r.angle_min, r.angle_increment, 0.0, r.range_max, r.mount,
                            pipe.config.laser.max_range)


@pytest.fixture(scope="module")
def run_head(intel_head):
    pipe = LaserMapping("intel")
    outcomes = []
    pipe.published = []   # the fused pose after each odometry message, once in the map frame
    for r in intel_head.records:
        if isinstance(r, OdomRecord):
            out = pipe.add_odometry(r.stamp, (r.x, r.y, r.theta))
            if out.in_map:
                pipe.published.append(out.pose)
        else:
            outcomes.append(pipe.add_scan(r.stamp, _points(r, pipe), r.odom))
    return pipe, outcomes


def test_every_scan_gets_a_pose_and_beats_odometry(run_head, intel_head, data_dir):
    pipe, outcomes = run_head
    scans = intel_head.scans
    stamps, poses = pipe.trajectory()
    assert len(stamps) == len(scans) == len(outcomes)
    written = np.array([s.stamp_written for s in scans])
    rel = load_relations(data_dir / "carmen" / "intel.relations")
    inside = np.isin(np.round(rel[:, 0], 6), np.round(written, 6)) & np.isin(np.round(rel[:, 1], 6), np.round(written, 6))
    rel = rel[inside]
    assert len(rel) > 50
    ours = relation_error(written, poses, rel)
    odom = relation_error(written, np.array([s.odom for s in scans]), rel)
    assert ours.trans_mean < 0.03 and ours.rot_mean_deg < 0.6
    assert ours.trans_mean < 0.25 * odom.trans_mean and ours.rot_mean_deg < 0.25 * odom.rot_mean_deg
    assert pipe.loops_accepted > 0
    assert all(np.all(np.isfinite(o.covariance)) for o in outcomes)


def test_published_pose_stays_close_to_the_graph_and_never_jumps(run_head):
    pipe, _ = run_head
    fused = np.array(pipe.published)
    steps = np.hypot(*np.diff(fused[:, :2], axis=0).T)
    assert steps.max() < 0.3     # odometry at ~10 Hz moves < 0.1 m; corrections slide
    now = pipe.fused_pose()
    pose, cov = now.pose, now.covariance
    _, traj = pipe.trajectory()
    assert np.hypot(*(pose[:2] - traj[-1, :2])) < 0.2
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_time_going_backwards_is_refused_and_changes_nothing(run_head):
    pipe, _ = run_head
    n = len(pipe.graph.scans)
    stamp = pipe.fused_pose().stamp
    with pytest.raises(TimeBackwards):
        pipe.add_scan(stamp - 100.0, np.zeros((50, 2)), (0, 0, 0))
    with pytest.raises(TimeBackwards):
        pipe.add_odometry(stamp - 100.0, (0, 0, 0))
    assert len(pipe.graph.scans) == n


def test_a_scan_before_any_odometry_is_not_ready():
    pipe = LaserMapping("fresh")
    with pytest.raises(NotReady):
        pipe.add_scan(1.0, np.zeros((50, 2)))
    assert pipe.fused_pose() is None   # no pose in the map frame yet


def test_incremental_graph_is_the_batch_optimum(run_head):
    # Lu-Milios' global consistency: iSAM2's estimate is the optimum of the whole graph.
    pipe, _ = run_head
    inc, batch = pipe.graph.poses(fresh=True), pipe.graph.batch_poses()
    assert len(inc) == len(batch) > 300 and pipe.graph.loop_closures > 0
    d = inc - batch
    d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
    print(f"largest difference {np.hypot(d[:, 0], d[:, 1]).max() * 1e3:.3f} mm, "
          f"{np.degrees(np.abs(d[:, 2])).max():.4f} deg")
    assert np.hypot(d[:, 0], d[:, 1]).max() < 1e-3
    assert np.degrees(np.abs(d[:, 2])).max() < 0.01
