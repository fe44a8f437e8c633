"""Lu-Milios global consistency: every pair of overlapping keyframes is a factor, and the
incremental solution is the batch optimum of that graph."""

import numpy as np
import pytest

from frontends.loop_closure import NeighbourConfig, NeighbourMatcher
from frontends.scan2d import make_scan_points, ranges_to_points
from proto.se2 import between
from evaluation.offline import feed
from evaluation.relations import load_relations, relation_error
from pipelines.mapping2d import PipelineConfig, LaserMapping
from tests.sim2d import box_room, cast

ANGLES = np.radians(np.arange(-90, 90, 1.0))
WALLS = np.vstack([box_room(12, 8), [[4, 0, 4, 3], [8, 8, 8, 5], [0, 4, 2, 4]]])


def _scan(pose, seed=0):
    r = cast(WALLS, pose, ANGLES, 30, 0.01, np.random.default_rng(seed)).astype(np.float32)
    return make_scan_points(ranges_to_points(r, ANGLES[0], np.radians(1.0), 0, 30))


def test_neighbours_are_near_not_the_anchor_facing_alike_and_spread():
    poses = np.array([[0.25 * i, 0.0, 0.0] for i in range(10)] + [[2.0, 0.3, np.pi]] + [[5.0, 0.0, 0.0]])
    m = NeighbourMatcher(NeighbourConfig(radius=1.0, max_neighbours=3, spacing=2, min_gap=2))
    # The new keyframe (row 12) at (2.2, 0.1, 0): its anchor (row 11) is not a neighbour.
    rows = m.candidates(poses, np.array([2.2, 0.1, 0.0]), 12)
    assert rows[0] == 9 and len(rows) == 3
    assert 10 not in rows                      # facing the other way: no overlap
    assert all(abs(a - b) >= 2 for a in rows for b in rows if a != b)
    assert all(np.hypot(*(poses[r, :2] - [2.2, 0.1])) < 1.0 for r in rows)
    assert m.candidates(poses, np.array([2.2, 0.1, 0.0]), 1) == []
    far = NeighbourMatcher(NeighbourConfig(radius=1.0, min_gap=5)).candidates(poses, np.array([2.2, 0.1, 0.0]), 12)
    assert far and max(far) <= 7


def test_a_neighbour_match_is_accurate_and_a_far_one_is_refused():
    pj, pk = np.array([6.0, 4.0, 0.0]), np.array([6.5, 3.8, np.radians(6)])
    sj, sk = _scan(pj, 1), _scan(pk, 2)
    truth = between(pj, pk)
    m = NeighbourMatcher()
    f = m.match(0, sj, 7, sk, truth + [0.05, -0.04, np.radians(1.0)])
    assert f is not None and f.from_key == 0 and f.to_key == 7 and f.robust
    assert np.hypot(*(f.delta[:2] - truth[:2])) < 0.02 and abs(f.delta[2] - truth[2]) < np.radians(0.3)
    # Honest weight: wider than the match's own covariance.
    assert np.all(np.linalg.eigvalsh(f.covariance) > 0)
    # A guess the estimate puts 40 cm off is not a neighbour match (it would be a loop).
    assert m.match(0, sj, 7, sk, truth + [0.4, 0.0, 0.0]) is None
    assert m.tried == 2 and m.accepted == 1


@pytest.fixture(scope="module")
def intel_300(intel_head):
    # Every overlapping pair, the local map's too (min_gap 2: the default, 15, adds few in
    # the first 300 s; tests/test_pipeline_realdata.py checks the default on 400 s).
    pipe = LaserMapping("intel", PipelineConfig(neighbours=NeighbourConfig(min_gap=2)))
    written = [r.stamp_written for r, _, _ in feed(pipe, intel_head.records, until=intel_head.records[0].stamp + 300.0)]
    return pipe, np.asarray(written)


@pytest.mark.realdata
def test_intel_with_neighbour_factors_is_the_batch_optimum(intel_300, data_dir):
    pipe, written = intel_300
    report = pipe.loop_report()
    assert pipe.config.neighbours.enabled and pipe.config.neighbours.min_gap == 2
    # Every keyframe but a few has neighbours beside its anchor.
    assert report["neighbour_factors"] > len(pipe.graph)
    assert sum(f.source == "lu-milios" for f in pipe.graph.factors + pipe.loops.book.queued) == report["neighbour_factors"]
    inc, batch = pipe.graph.poses(fresh=True), pipe.graph.batch_poses()
    d = inc - batch
    d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
    assert len(d) > 250
    assert np.hypot(d[:, 0], d[:, 1]).max() < 1e-3
    assert np.degrees(np.abs(d[:, 2])).max() < 0.01
    rel = load_relations(data_dir / "carmen" / "intel.relations")
    rel = rel[(rel[:, :2] >= written.min()).all(1) & (rel[:, :2] <= written.max()).all(1)]
    _, poses = pipe.trajectory()
    e = relation_error(written, poses, rel)
    assert len(rel) > 50 and e.trans_mean < 0.02 and e.rot_mean_deg < 0.3


@pytest.mark.realdata
def test_loop_report(intel_300):
    pipe, _ = intel_300
    r = pipe.loop_report()
    assert {"accepted", "rejected", "pending", "precision", "global_searches"} <= set(r)
    assert r["in_graph"] == pipe.graph.loop_closures > 0
    assert r["accepted"] == r["in_graph"] + r["queued"] + r["removed"]
    assert r["precision"] >= 0.99
    assert LaserMapping("fresh").loop_report()["precision"] is None
