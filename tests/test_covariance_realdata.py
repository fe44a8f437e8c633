"""The covariances zenloc reports, against the real error spread on the Intel relations
(the log the match covariance is fitted on) and on FR079's (out of sample).

Mapping: the graph's joint marginal of the two anchor keyframes, carried to the two scans
with their own match covariances, predicts each relation's error (NEES). The published pose
covariance (what a pose query returns) must bound the relation errors too.
Localization on a saved map is checked in tests/test_localization.py.
"""

import numpy as np
import pytest

from frontends.scan2d import ranges_to_points
from proto.se2 import between, compose, tangent_error, tangent_to_world
from formats.carmen import OdomRecord, read_carmen
from evaluation.relations import load_relations
from pipelines.mapping2d import LaserMapping

pytestmark = pytest.mark.realdata


def _jac(f, x, h=1e-6):
    base = f(x)
    J = np.zeros((3, len(x)))
    for k in range(len(x)):
        d = np.zeros(len(x))
        d[k] = h
        J[:, k] = -tangent_error(base, f(x + d)) / h
    return J


def _graph_nees(records, relations_path):
    """NEES of the graph (anchors' joint marginal + the two scans' own) and of the published
    covariance, per relation between two scans of ``records``."""
    pipe = LaserMapping("robot")
    rows = []  # per scan: written stamp, anchor, relative, local world cov, published cov
    for r in records:
        if isinstance(r, OdomRecord):
            pipe.add_odometry(r.stamp, (r.x, r.y, r.theta))
            continue
        pts = ranges_to_points(r.ranges, r.angle_min, r.angle_increment, 0.0, r.range_max, r.mount, 40.0)
        o = pipe.add_scan(r.stamp, pts, r.odom)
        rows.append((r.stamp_written, pipe.graph.scans.anchors[-1], pipe.graph.scans.relative[-1],
                     o.covariance - pipe._global_cov, pipe.published_covariance()))
    idx = {round(w, 6): i for i, (w, *_) in enumerate(rows)}
    rel = load_relations(relations_path)
    rel = [x for x in rel if round(x[0], 6) in idx and round(x[1], 6) in idx]
    assert len(rel) > 150
    _, poses = pipe.trajectory()
    pairs = [(rows[idx[round(t1, 6)]][1], rows[idx[round(t2, 6)]][1]) for t1, t2, *_ in rel]
    joints = pipe.graph.joint_marginals(pairs)
    g = pipe.graph
    nees_graph, nees_pub = [], []
    for (t1, t2, dx, dy, dth), joint in zip(rel, joints):
        i, j = idx[round(t1, 6)], idx[round(t2, 6)]
        (_, a1, r1, c1, p1), (_, a2, r2, c2, p2) = rows[i], rows[j]
        A1, A2 = g.pose(a1, fresh=True), g.pose(a2, fresh=True)
        err = tangent_error(between(compose(A1, r1), compose(A2, r2)), np.array([dx, dy, dth]))
        # anchors' joint marginal (tangent) -> world-additive, then through the two compositions
        W = np.zeros((6, 6))
        W[:3, :3], W[3:, 3:] = tangent_to_world(A1[2]), tangent_to_world(A2[2])
        Ja = _jac(lambda x: between(compose(x[:3], r1), compose(x[3:], r2)), np.concatenate([A1, A2]))
        Jp = _jac(lambda x: between(x[:3], x[3:]), np.concatenate([poses[i], poses[j]]))
        S = Ja @ W @ joint @ W.T @ Ja.T + Jp @ np.block([[c1, np.zeros((3, 3))], [np.zeros((3, 3)), c2]]) @ Jp.T
        nees_graph.append(float(err @ np.linalg.solve(S, err)))
        P = Jp @ np.block([[p1, np.zeros((3, 3))], [np.zeros((3, 3)), p2]]) @ Jp.T
        nees_pub.append(float(err @ np.linalg.solve(P, err)))
    nees_graph, nees_pub = np.array(nees_graph), np.array(nees_pub)
    print(f"\ngraph NEES mean {nees_graph.mean():.2f} median {np.median(nees_graph):.2f}, inside 95 %: "
          f"{np.mean(nees_graph < 7.815):.3f}; published: inside {np.mean(nees_pub < 7.815):.3f} ({len(rel)} relations)")
    return nees_graph, nees_pub


def test_graph_and_published_covariances_against_relations(intel_head, data_dir):
    nees_graph, nees_pub = _graph_nees(intel_head.records, data_dir / "carmen" / "intel.relations")
    inside = np.mean(nees_graph < 7.815)
    # honest: neither far too confident (most errors inside the 95 % ellipse) nor uninformative
    assert 0.85 <= inside <= 0.999 and 0.5 <= np.median(nees_graph) <= 4.0
    assert np.mean(nees_pub < 7.815) >= 0.95


def test_graph_covariance_against_relations_out_of_sample(data_dir):
    """FR079's first 200 s, a log the match covariance was not fitted on: the same bounds."""
    log = read_carmen(data_dir / "carmen" / "fr079.clf.bz2", max_seconds=200)
    nees_graph, nees_pub = _graph_nees(log.records, data_dir / "carmen" / "fr079.relations")
    inside = np.mean(nees_graph < 7.815)
    assert 0.85 <= inside <= 0.999 and 0.5 <= np.median(nees_graph) <= 4.0
    assert np.mean(nees_pub < 7.815) >= 0.95
