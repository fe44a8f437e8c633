import numpy as np
import pytest

from proto.factors import RelativePoseFactor
from proto.se2 import between, compose
from graph.loops import LoopConsistency, LoopSearchConfig, loop_candidates

COV = np.diag([1e-4, 1e-4, 1e-5])


def test_candidates_are_old_near_and_spread():
    poses = np.array([[0.1 * i, 0.0, 0.0] for i in range(50)] + [[0.05 * i, 0.5, 0.0] for i in range(50)])
    path = np.arange(100) * 0.1
    cfg = LoopSearchConfig(min_separation=40, radius=1.0, max_candidates=2, spacing=10)
    rows = loop_candidates(poses, path, 99, cfg)
    assert rows and all(r <= 59 for r in rows)
    assert len(rows) == 2 and abs(rows[0] - rows[1]) >= 10
    assert loop_candidates(poses, path, 30, cfg) == []


def _world(n=40):
    return np.array([[0.3 * i, 0.0, 0.0] for i in range(n)])


def test_a_small_correction_is_accepted_alone():
    poses = _world()
    c = LoopConsistency()
    f = RelativePoseFactor(2, 35, between(poses[2], poses[35]) + [0.05, 0, 0], COV, "loop", True)
    assert c.offer(f, poses, 35) == [f]


def test_a_large_correction_waits_for_a_loop_that_agrees():
    truth = _world()
    est = truth.copy()
    est[30:] = compose(np.array([0.0, 0.0, 0.0]), est[30:] + [0.8, 0.4, 0.0])   # the recent chain drifted
    c = LoopConsistency()
    f1 = RelativePoseFactor(2, 35, between(truth[2], truth[35]), COV, "loop", True)
    assert c.offer(f1, est, 35) == []             # large: held
    wrong = RelativePoseFactor(4, 36, between(truth[4], truth[36]) + [0.6, -0.5, 0.1], COV, "loop", True)
    assert c.offer(wrong, est, 36) == []          # disagrees with f1: held too
    f2 = RelativePoseFactor(5, 37, between(truth[5], truth[37]), COV, "loop", True)
    out = c.offer(f2, est, 37)
    assert f1 in out and f2 in out and wrong not in out
    # Unconfirmed loops expire.
    c.offer(RelativePoseFactor(1, 39, between(truth[1], truth[39]) + [2.0, 0, 0], COV, "loop", True), est, 39 + 50)
    assert c.expired >= 1


def test_the_covariance_gate_allows_what_the_graph_is_unsure_of():
    from graph.loops import overlap_gate, search_window
    rel = np.array([5.0, 0.0, 0.3])
    tight = np.diag([0.1**2, 0.1**2, 0.01**2])
    loose = np.diag([2.0**2, 2.0**2, 0.2**2])
    # 5 m apart, 2 m overlap: 3 m to explain; 30 sigma for a tight graph, 1.5 for a loose one.
    assert overlap_gate(rel, tight, 2.0) > 13.8 > overlap_gate(rel, loose, 2.0)
    assert overlap_gate([1.5, 0.5, 0.0], tight, 2.0) == 0.0        # already overlapping
    # The covariance is in k's tangent: rotated into j's frame before gating.
    along_y = np.diag([1.0, 1e-4, 1e-4])                           # k unsure along its own x
    turned = np.array([0.0, 3.0, np.pi / 2])                        # k's x is j's y
    assert overlap_gate(turned, along_y, 0.5) < 13.8 < overlap_gate([3.0, 0.0, np.pi / 2], along_y, 0.5)
    xy, th = search_window(loose, 13.8)
    assert xy == pytest.approx(2.0 * np.sqrt(13.8)) and th == pytest.approx(0.2 * np.sqrt(13.8))


def test_nearest_rows_are_old_spread_and_away_from_the_taken():
    from graph.loops import nearest_rows
    poses = np.array([[0.1 * i, 0.0, 0.0] for i in range(50)] + [[0.05 * i, 0.5, 0.0] for i in range(50)])
    rows = nearest_rows(poses, 99, 59, 3.0, 3, 10, exclude=[49])
    assert len(rows) == 3 and all(r < 59 for r in rows)
    assert all(abs(r - 49) >= 10 for r in rows)
    assert all(abs(a - b) >= 10 for a in rows for b in rows if a != b)
    assert nearest_rows(poses, 99, 0, 3.0, 3, 10) == []
