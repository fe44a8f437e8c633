"""Extended ccf on the AMOS paper's sec 4.1 room, a non-perpendicular room, a corridor, bad scans."""

import numpy as np
import pytest

from frontends.matching import IDEAL_SENSOR

from frontends.ccf import CCFConfig, ExtendedCCF
from proto.se2 import compose, tangent_error
from tests.sim2d import sim_scan as scan
from tests.sim2d import AMOS_ANGLES, AMOS_REFERENCE, AMOS_TRUTH, box_room, corridor

ANGLES = AMOS_ANGLES
HONEST = CCFConfig(noise=IDEAL_SENSOR)
REF_POSE = AMOS_REFERENCE
TRUTH = AMOS_TRUTH


@pytest.fixture(scope="module")
def amos():
    m, rng = ExtendedCCF(HONEST), np.random.default_rng(11)
    walls, cur = box_room(10, 10), compose(REF_POSE, TRUTH)
    out = []
    for _ in range(100):
        ref = m.build_reference([(np.zeros(3), m.describe(scan(walls, REF_POSE, rng)))])
        out.append(m.match(ref, scan(walls, cur, rng), np.zeros(3)))
    return out


def test_amos_room_beats_the_bins(amos):
    est = np.array([r.pose for r in amos])
    assert not any(r.degenerate for r in amos)
    mean, std = est.mean(0), est.std(0)
    assert np.all(np.abs(mean[:2] - TRUTH[:2]) < 0.002)          # the paper's ccf: 280 for 282
    assert abs(mean[2] - TRUTH[2]) < np.radians(0.02)
    assert std[0] <= 0.0028 and std[1] <= 0.0030 and std[2] <= np.radians(0.04)
    assert std[0] > 0 and std[1] > 0                               # a continuous estimate, not a bin


def test_amos_room_covariance_is_consistent(amos):
    nees = [tangent_error(r.pose, TRUTH) @ np.linalg.solve(r.covariance, tangent_error(r.pose, TRUTH)) for r in amos]
    assert 1.5 < np.mean(nees) < 6.0
    assert all(r.inliers > 400 and r.rmse < 0.04 for r in amos)


def test_non_perpendicular_room():
    # A parallelogram: walls at 0 and 60 degrees.
    c = np.array([[0, 0], [10, 0], [10 + 4, 7], [4, 7]], float)
    walls = np.array([[*c[i], *c[(i + 1) % 4]] for i in range(4)])
    rng = np.random.default_rng(12)
    m = ExtendedCCF(HONEST)
    a = np.array([5.0, 2.0, 0.2])
    truth = np.array([0.3, -0.2, np.radians(-6.0)])
    ref = m.build_reference([(np.zeros(3), m.describe(scan(walls, a, rng, 0.01)))])
    res = m.match(ref, scan(walls, compose(a, truth), rng, 0.01), np.zeros(3))
    assert not res.degenerate
    assert np.hypot(*(res.pose[:2] - truth[:2])) < 0.005 and abs(res.pose[2] - truth[2]) < np.radians(0.05)


def test_corridor_is_degenerate_along_its_axis():
    rng = np.random.default_rng(3)
    walls = corridor(200, 3.0)
    m = ExtendedCCF(HONEST)
    ref = m.build_reference([(np.zeros(3), m.describe(scan(walls, (0, 1.5, 0.0), rng, 0.01)))])
    res = m.match(ref, scan(walls, (0.3, 1.6, 0.01), rng, 0.01), np.array([0.3, 0.0, 0.0]))
    evals, evecs = np.linalg.eigh(res.covariance[:2, :2])
    assert abs(evecs[0, -1]) > 0.99
    assert evals[-1] > 1e4 * evals[0]
    assert res.degenerate
    assert abs(res.pose[1] - 0.1) < 0.01 and abs(res.pose[0] - 0.3) < 1e-9
