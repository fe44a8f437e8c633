import numpy as np
import pytest

from frontends.laser2d import MATCHERS, Laser2DConfig, Laser2DFrontend
from frontends.loop_closure import LoopVerifier
from frontends.scan2d import make_scan_points, ranges_to_points
from proto.se2 import between, compose
from tests.sim2d import AMOS_ANGLES, box_room, cast, corridor, scan_points

ANGLES = np.radians(np.arange(-90, 90, 1.0))
WALLS = np.vstack([box_room(12, 8), [[4, 0, 4, 3], [8, 8, 8, 5], [0, 4, 2, 4], [6, 3, 7, 3]]])


def _points(pose, seed):
    r = cast(WALLS, pose, ANGLES, 30, 0.01, np.random.default_rng(seed)).astype(np.float32)
    return ranges_to_points(r, ANGLES[0], np.radians(1.0), 0.0, 30.0)


def _drive(n=60):
    return np.array([[2.0 + 0.05 * k, 2.0 + 0.02 * k, 0.01 * k] for k in range(n)])


def test_frontend_tracks_with_biased_odometry_and_makes_keyframes():
    truth = _drive()
    odom = truth.copy()
    odom[:, 2] *= 1.3                     # odometry over-estimates rotation
    fe = Laser2DFrontend(Laser2DConfig(keyframe_distance=0.3))
    kf_pose, est = {}, []
    results = [fe.process(_points(p, k), o, float(k)) for k, (p, o) in enumerate(zip(truth, odom))]
    for r in results:
        if r.new_keyframe is not None:
            kf_pose[r.new_keyframe.key] = r.new_keyframe.local_pose
        est.append(compose(kf_pose[r.anchor], r.relative))
    est = np.array(est)
    rel_truth = between(truth[0], truth[-1])
    rel_est = between(est[0], est[-1])
    assert np.hypot(*(rel_est[:2] - rel_truth[:2])) < 0.03
    assert abs(rel_est[2] - rel_truth[2]) < np.radians(0.5)
    factors = [r.factor for r in results if r.factor is not None]
    # ~3.2 m travelled, a keyframe every 0.3 m
    assert 8 <= len(factors) <= 14
    assert all(f.kind == "scan" and f.to_key == f.from_key + 1 for f in factors)
    assert fe.fallbacks == 0


def test_an_unmatchable_scan_falls_back_to_odometry():
    fe = Laser2DFrontend()
    fe.process(_points((2, 2, 0), 0), (2, 2, 0), 0.0)
    r = fe.process(np.zeros((3, 2)), (2.1, 2, 0), 1.0)     # too few points to match
    assert r.match is None and fe.fallbacks == 1
    assert np.allclose(r.relative, [0.1, 0, 0])


def test_loop_verifier_accepts_a_true_loop_and_rejects_a_wrong_place():
    v = LoopVerifier()
    ref = make_scan_points(_points((3.0, 2.0, 0.0), 1))
    cur = make_scan_points(_points((3.4, 2.3, 0.2), 2))
    truth = between(np.array([3.0, 2.0, 0.0]), np.array([3.4, 2.3, 0.2]))
    guess = truth + np.array([0.4, -0.3, np.radians(8)])      # drift the search must absorb
    ok = v.verify(0, [(np.zeros(3), ref)], 1, cur, guess)
    assert ok.accepted, ok.reason
    assert np.hypot(*(ok.factor.delta[:2] - truth[:2])) < 0.02
    assert ok.factor.kind == "loop" and ok.factor.robust
    # A scan from elsewhere in a different room does not verify.
    other = np.array([[x, y] for x in np.linspace(-3, 3, 60) for y in (-1.0, 1.5)])
    bad = v.verify(0, [(np.zeros(3), ref)], 1, make_scan_points(other), truth)
    assert not bad.accepted


# (IDC's point pairs claim the corridor's length, AMOS sec. 4.1, figure 9; with the roughness
# noise model its covariance no longer shrinks with the pairs' count, the match is flagged
# degenerate and the frontend follows odometry along.)
@pytest.mark.parametrize("matcher", MATCHERS)
def test_corridor_drive_follows_odometry_along_and_the_scan_across(matcher):
    # A corridor with its ends out of range: the scans fix y and heading, only
    # odometry knows x. Odometry over-reads x by 5 %: the frontend must follow it
    # along the corridor (the scan has nothing better) with a covariance that
    # says so, and correct its y drift across.
    walls = corridor(200.0, 2.0)
    rng = np.random.default_rng(11)
    truth = np.array([[0.1 * k, 1.0, 0.0] for k in range(25)])
    odom = truth * [1.05, 1.0, 1.0] + np.array([[0.0, 0.004 * k, 0.0] for k in range(25)])
    fe = Laser2DFrontend(Laser2DConfig(matcher=matcher))
    for k, (p, o) in enumerate(zip(truth, odom)):
        out = fe.process(scan_points(walls, p, AMOS_ANGLES, 30.0, 0.01, rng), o, float(k))
        assert np.all(np.isfinite(out.covariance)) and np.all(np.linalg.eigvalsh(out.covariance) > 0)
    along = out.local_pose[0] - odom[-1][0]
    across = out.local_pose[1] - odom[0][1]            # the corridor's centre line
    assert abs(along) < 0.1 * odom[-1][0], f"x {out.local_pose[0]:.3f} vs odometry {odom[-1][0]:.3f}"
    assert abs(across) < 0.02, f"y drift {across:.3f} not removed"
