import numpy as np

from frontends.factors import RelativePoseFactor
from frontends.se2 import between, compose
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
