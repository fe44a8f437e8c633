import numpy as np
import pytest

from frontends.idc import ExtendedIDC, IDCConfig
from frontends.matching import IDEAL_SENSOR, UNINFORMATIVE
from frontends.reduce import reduce_points
from proto.se2 import compose, tangent_error
from tests.sim2d import AMOS_ANGLES, AMOS_TRUTH, box_room, corridor, sim_scan

ANGLES = AMOS_ANGLES
HONEST = IDCConfig(noise=IDEAL_SENSOR)  # the bare Hessian
TRUTH = AMOS_TRUTH


def scan_at(walls, pose, sigma, rng, angles=ANGLES):
    return sim_scan(walls, pose, rng, sigma, angles)


def test_reduction_merges_clouds_keeps_order_and_gaps():
    rng = np.random.default_rng(0)
    wall = np.column_stack([np.linspace(0, 2, 201), 1.0 + rng.normal(0, 0.01, 201)])   # 1 cm spacing
    far = np.column_stack([np.linspace(3, 4, 11), np.full(11, 1.0)])                   # 10 cm spacing
    red = reduce_points(np.vstack([wall, far]), size=0.1, max_gap=0.5)
    assert 15 <= (red.points[:, 0] < 2.5).sum() <= 25        # ~2 m of wall in ~10 cm pieces
    assert np.all(np.diff(red.points[:, 0]) > 0)              # beam order kept
    assert red.counts.sum() == 212
    gap = np.flatnonzero(red.points[:, 0] < 2.5)[-1]
    assert not red.linked[gap] and red.linked[:gap].all()     # the 1 m jump is not one surface
    assert np.abs(red.points[:gap + 1, 1] - 1.0).max() < 0.01  # centres are smoother than the points
    assert len(reduce_points(np.zeros((0, 2)))) == 0


def test_amos_benchmark_mean_and_spread():
    """AMOS sec 4.1: 10 m room, scans near a corner, (282 mm, 282 mm, 4 deg) from an identity
    guess, sigma 25 mm. The paper's ext. IDC: mean (274, 283) mm 4.0 deg, std 3.6/3.1 mm 0.04 deg."""
    walls = box_room(10, 10)
    ref_pose = np.array([2.0, 2.0, 0.0])
    cur_pose = compose(ref_pose, TRUTH)
    m = ExtendedIDC(HONEST)
    rng = np.random.default_rng(7)
    est, nees = [], []
    for _ in range(100):
        ref = m.build_reference([(np.zeros(3), m.describe(scan_at(walls, ref_pose, 0.025, rng)))])
        res = m.match(ref, scan_at(walls, cur_pose, 0.025, rng), np.zeros(3))
        assert res.converged and not res.degenerate and res.matcher == "idc"
        est.append(res.pose)
        e = tangent_error(res.pose, TRUTH)
        nees.append(e @ np.linalg.solve(res.covariance, e))
    est = np.array(est)
    mean, std = est.mean(axis=0), est.std(axis=0)
    assert np.all(np.abs(mean[:2] - TRUTH[:2]) < 0.002)
    assert abs(mean[2] - TRUTH[2]) < np.radians(0.02)
    assert std[0] < 0.0036 and std[1] < 0.0031 and std[2] < np.radians(0.04)
    # Bare Hessian on independent simulated noise: NEES within 0.5x-2x of the ideal 3
    # (a little high: the reference's own noise is shared by all pairs).
    assert 1.5 < np.mean(nees) < 6.0


def test_default_covariance_is_conservative():
    walls = box_room(10, 10)
    rng = np.random.default_rng(3)
    m = ExtendedIDC()
    ref = m.build_reference([(np.zeros(3), m.describe(scan_at(walls, (2, 2, 0), 0.025, rng)))])
    res = m.match(ref, scan_at(walls, compose((2, 2, 0), TRUTH), 0.025, rng), np.zeros(3))
    bare = ExtendedIDC(HONEST).match(ref, scan_at(walls, compose((2, 2, 0), TRUTH), 0.025, rng), np.zeros(3))
    assert np.all(np.diag(res.covariance) > 10 * np.diag(bare.covariance))
    assert np.all(np.diag(res.covariance) >= np.array(IDCConfig().noise.floor))


def corridor_match(model, bare=True, guess=(0.3, 0.0, 0.0)):
    walls = corridor(200, 3.0)
    rng = np.random.default_rng(11)
    m = ExtendedIDC(HONEST.model_copy(update={"covariance_model": model}) if bare else IDCConfig())
    ref = m.build_reference([(np.zeros(3), m.describe(scan_at(walls, (0, 1.5, 0.0), 0.01, rng)))])
    return m.match(ref, scan_at(walls, (0.3, 1.5, 0.0), 0.01, rng), np.array(guess))


def test_corridor_projected_covariance_is_long_along_the_corridor_and_flagged():
    res = corridor_match("projected")
    evals, evecs = np.linalg.eigh(res.covariance[:2, :2])
    assert abs(evecs[0, -1]) > 0.99              # major axis along the corridor (x)
    assert evals[-1] > 1e4 * evals[0]
    assert abs(res.pose[1]) < 0.01 and abs(res.pose[2]) < np.radians(0.2)   # across and heading still fine
    # From a guess 0.3 m off along the corridor the scan cannot tell: the pose stays
    # there, and the default (calibrated) covariance says so and flags it.
    res = corridor_match("projected", bare=False, guess=(0.0, 0.0, 0.0))
    assert abs(res.pose[0]) < 0.05
    assert res.degenerate and np.sqrt(res.covariance[0, 0]) > 0.2


def test_corridor_point_to_point_covariance_is_overconfident():
    """The AMOS paper's complaint, reproduced: Lu & Milios' point-to-point Hessian claims the
    corridor's length is known to millimetres."""
    res = corridor_match("point")
    assert not res.degenerate
    assert np.sqrt(res.covariance[0, 0]) < 0.01


def test_prior_holds_the_guess_along_a_corridor():
    walls = corridor(200, 3.0)
    rng = np.random.default_rng(5)
    m = ExtendedIDC()
    ref = m.build_reference([(np.zeros(3), m.describe(scan_at(walls, (0, 1.5, 0.0), 0.01, rng)))])
    guess = np.array([0.35, 0.02, 0.01])
    res = m.match(ref, scan_at(walls, (0.3, 1.5, 0.0), 0.01, rng), guess, prior_covariance=np.diag([0.05, 0.05, 0.01]) ** 2)
    assert abs(res.pose[0] - guess[0]) < 0.05      # the length is the prior's
    assert abs(res.pose[1]) < 0.01                 # across from the scan


def test_multiple_placed_scans():
    walls = box_room(8, 6)
    rng = np.random.default_rng(9)
    m = ExtendedIDC()
    p1, p2 = np.array([3.0, 2.0, 0.1]), np.array([3.4, 2.3, 0.2])
    placed = [(p, m.describe(scan_at(walls, p, 0.01, rng))) for p in (p1, p2)]
    ref = m.build_reference(placed)
    truth = np.array([3.6, 2.5, 0.25])
    res = m.match(ref, scan_at(walls, truth, 0.01, rng), truth + [0.1, -0.1, 0.03])
    assert res.converged
    assert np.hypot(*(res.pose[:2] - truth[:2])) < 0.01 and abs(res.pose[2] - truth[2]) < np.radians(0.2)


@pytest.mark.parametrize("points", [np.zeros((0, 2)), np.random.default_rng(1).uniform(0, 5, (5, 2)),
                                    np.full((50, 2), np.nan), np.zeros((40, 2))])
def test_bad_scans_fail_without_exceptions(points):
    walls = box_room(10, 10)
    m = ExtendedIDC()
    ref = m.build_reference([(np.zeros(3), m.describe(scan_at(walls, (2, 2, 0), 0.01, np.random.default_rng(0))))])
    res = m.match(ref, points, np.array([0.1, 0.2, 0.3]))
    assert res.degenerate and not res.converged
    assert np.allclose(res.covariance, UNINFORMATIVE)


def test_garbage_is_not_a_confident_match():
    walls = box_room(10, 10)
    rng = np.random.default_rng(2)
    m = ExtendedIDC()
    ref = m.build_reference([(np.zeros(3), m.describe(scan_at(walls, (2, 2, 0), 0.01, rng)))])
    garbage = rng.uniform(-10, 10, (300, 2))
    res = m.match(ref, garbage, np.zeros(3))
    assert res.degenerate or res.rmse > 0.05 or res.inlier_ratio < 0.3
    empty = m.build_reference([])
    assert m.match(empty, scan_at(walls, (2, 2, 0), 0.01, rng), np.zeros(3)).degenerate
    assert m.match(ref, scan_at(walls, (2, 2, 0), 0.01, rng), np.array([np.nan, 0, 0])).degenerate
