"""Extended Cox on the AMOS paper's sec 4.1 room, a corridor, and scans with nothing to match."""

import numpy as np
import pytest

from frontends.matching import IDEAL_SENSOR

from frontends.cox import CoxConfig, ExtendedCox
from proto.se2 import compose, tangent_error
from tests.sim2d import sim_scan as scan
from tests.sim2d import AMOS_ANGLES, AMOS_REFERENCE, AMOS_TRUTH, box_room, corridor

ANGLES = AMOS_ANGLES
HONEST = CoxConfig(noise=IDEAL_SENSOR)  # the bare statistics
REF_POSE = AMOS_REFERENCE
TRUTH = AMOS_TRUTH


def amos_runs(matcher, pairs=100, seed=7):
    rng = np.random.default_rng(seed)
    walls, cur = box_room(10, 10), compose(REF_POSE, TRUTH)
    out = []
    for _ in range(pairs):
        ref = matcher.build_reference([(np.zeros(3), matcher.describe(scan(walls, REF_POSE, rng)))])
        out.append(matcher.match(ref, scan(walls, cur, rng), np.zeros(3)))
    return out


@pytest.fixture(scope="module")
def amos():
    return amos_runs(ExtendedCox(HONEST))


def test_amos_room_mean_and_spread(amos):
    est = np.array([r.pose for r in amos])
    assert all(r.converged and not r.degenerate for r in amos)
    mean, std = est.mean(0), est.std(0)
    assert np.all(np.abs(mean[:2] - TRUTH[:2]) < 0.002)
    assert abs(mean[2] - TRUTH[2]) < np.radians(0.02)
    assert std[0] <= 0.0028 and std[1] <= 0.0030 and std[2] <= np.radians(0.03)   # the paper's Cox


def test_amos_room_covariance_is_consistent(amos):
    nees = [tangent_error(r.pose, TRUTH) @ np.linalg.solve(r.covariance, tangent_error(r.pose, TRUTH)) for r in amos]
    assert 1.5 < np.mean(nees) < 6.0            # ideal 3


def test_default_scale_is_more_cautious(amos):
    rng = np.random.default_rng(1)
    walls = box_room(10, 10)
    m = ExtendedCox()
    ref = m.build_reference([(np.zeros(3), m.describe(scan(walls, REF_POSE, rng)))])
    res = m.match(ref, scan(walls, compose(REF_POSE, TRUTH), rng), np.zeros(3))
    assert np.all(np.diag(res.covariance) > np.diag(amos[0].covariance))


def test_corridor_is_degenerate_along_its_axis():
    rng = np.random.default_rng(3)
    walls = corridor(200, 3.0)
    m = ExtendedCox(HONEST)
    ref = m.build_reference([(np.zeros(3), m.describe(scan(walls, (0, 1.5, 0.0), rng, 0.01)))])
    res = m.match(ref, scan(walls, (0.3, 1.6, 0.01), rng, 0.01), np.array([0.3, 0.0, 0.0]))
    evals, evecs = np.linalg.eigh(res.covariance[:2, :2])
    assert abs(evecs[0, -1]) > 0.99           # largest along the corridor (x)
    assert evals[-1] > 1e4 * evals[0]
    assert res.degenerate
    # Across the corridor the scan still decides; along it the pose stays at the guess.
    assert abs(res.pose[1] - 0.1) < 0.01 and abs(res.pose[2] - 0.01) < np.radians(0.2)
    assert abs(res.pose[0] - 0.3) < 0.05


def test_prior_holds_a_corridor():
    rng = np.random.default_rng(4)
    walls = corridor(200, 3.0)
    m = ExtendedCox()
    ref = m.build_reference([(np.zeros(3), m.describe(scan(walls, (0, 1.5, 0.0), rng, 0.01)))])
    res = m.match(ref, scan(walls, (0.3, 1.6, 0.0), rng, 0.01), np.array([0.25, 0.0, 0.0]),
                  prior_covariance=np.diag([0.1, 0.1, 0.01]) ** 2)
    assert abs(res.pose[0] - 0.25) < 0.05 and abs(res.pose[1] - 0.1) < 0.01


def test_reference_from_several_placed_scans():
    rng = np.random.default_rng(6)
    walls = box_room(10, 8)
    m = ExtendedCox()
    a, b = np.array([2.0, 2.0, 0.1]), np.array([7.0, 5.0, -0.5])
    ref = m.build_reference([(a, m.describe(scan(walls, a, rng, 0.01))), (b, m.describe(scan(walls, b, rng, 0.01)))])
    truth = np.array([5.0, 3.5, 0.4])
    res = m.match(ref, scan(walls, truth, rng, 0.01), truth + [0.2, -0.15, 0.05])
    assert np.hypot(*(res.pose[:2] - truth[:2])) < 0.01 and abs(res.pose[2] - truth[2]) < np.radians(0.1)
    assert res.matcher == "cox" and res.inliers > 100
