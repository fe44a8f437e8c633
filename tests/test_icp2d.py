import numpy as np

from frontends.matching import IDEAL_SENSOR

from frontends.icp2d import ICPConfig, PointToLineICP, Reference
from frontends.scan2d import make_scan_points, ranges_to_points
from proto.se2 import between
from tests.sim2d import box_room, cast, corridor

ANGLES = np.radians(np.arange(-90, 90, 0.5))
HONEST = ICPConfig(noise=IDEAL_SENSOR)  # the bare Hessian


def scan_at(walls, pose, sigma=0.01, seed=0):
    r = cast(walls, pose, ANGLES, 30.0, sigma, np.random.default_rng(seed))
    return ranges_to_points(r.astype(np.float32), ANGLES[0], ANGLES[1] - ANGLES[0], 0.0, 30.0)


def reference_of(points):
    s = make_scan_points(points)
    return Reference.build(s.points, s.normals, s.weights)


def test_recovers_displacement_in_a_room():
    walls = box_room(10, 10)
    ref_pose, cur_pose = np.array([2.0, 2.0, np.radians(45)]), np.array([2.282, 2.282, np.radians(49)])
    truth = between(ref_pose, cur_pose)
    ref = reference_of(scan_at(walls, ref_pose, seed=1))
    res = PointToLineICP().match(ref, scan_at(walls, cur_pose, seed=2), np.zeros(3))
    assert res.converged
    assert np.hypot(*(res.pose[:2] - truth[:2])) < 0.01
    assert abs(res.pose[2] - truth[2]) < np.radians(0.1)


def test_covariance_is_largest_along_a_corridor():
    walls = corridor(200, 3.0)
    ref = reference_of(scan_at(walls, (0, 1.5, 0.0), seed=3))
    res = PointToLineICP(HONEST).match(ref, scan_at(walls, (0.3, 1.5, 0.0), seed=4), np.array([0.3, 0.0, 0.0]))
    evals, evecs = np.linalg.eigh(res.covariance[:2, :2])
    major = evecs[:, -1]
    assert abs(major[0]) > 0.99            # along the corridor (x)
    assert evals[-1] > 50 * evals[0]       # sigma along >= 7x sigma across


def test_hessian_covariance_tracks_the_spread_of_errors():
    """With the simulator's independent range noise, the bare Hessian covariance is within a
    small factor of the spread of errors (NEES ideal 3; a little above, since the reference
    scan's own noise is shared by all residuals). Real scans need more; see
    test_covariance_realdata.py for the default's calibration."""
    walls = box_room(8, 6)
    ref_pose, cur_pose = np.array([3.0, 2.0, 0.3]), np.array([3.3, 2.2, 0.35])
    truth = between(ref_pose, cur_pose)
    nees = []
    for k in range(60):
        ref = reference_of(scan_at(walls, ref_pose, 0.02, 100 + k))
        res = PointToLineICP(HONEST).match(ref, scan_at(walls, cur_pose, 0.02, 200 + k), np.zeros(3))
        c, s = np.cos(res.pose[2]), np.sin(res.pose[2])
        dw = res.pose - truth
        e = np.array([c * dw[0] + s * dw[1], -s * dw[0] + c * dw[1], dw[2]])  # in the scan's tangent
        nees.append(e @ np.linalg.solve(res.covariance, e))
    mean = float(np.mean(nees))
    assert 1.5 < mean < 12.0, mean


def test_too_few_points_is_not_converged():
    walls = box_room(10, 10)
    ref = reference_of(scan_at(walls, (5, 5, 0)))
    res = PointToLineICP().match(ref, np.array([[100.0, 100.0]] * 5), np.zeros(3))
    assert not res.converged
    assert res.inliers < 20


def test_a_prior_holds_the_degenerate_direction_only():
    walls = corridor(200, 3.0)
    ref = reference_of(scan_at(walls, (0, 1.5, 0.0), seed=5))
    cur = scan_at(walls, (0.3, 1.52, 0.0), seed=6)
    guess = np.array([0.3, 0.1, 0.0])          # right along the corridor, 8 cm off across it
    prior = np.diag([0.05**2, 0.05**2, np.radians(2) ** 2])
    res = PointToLineICP().match(ref, cur, guess, prior_covariance=prior)
    assert abs(res.pose[0] - 0.3) < 0.02       # held where the scan says nothing
    assert abs(res.pose[1] - 0.02) < 0.01      # the scan wins across the corridor
    # The covariance is the scan's own: still large along the corridor.
    assert np.sqrt(res.covariance[0, 0]) > 5 * np.sqrt(res.covariance[1, 1])
