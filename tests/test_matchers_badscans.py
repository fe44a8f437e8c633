"""Bad scans through every 2D matcher: flagged, with a covariance that says so, never an exception."""

import numpy as np
import pytest

from frontends.laser2d import MATCHERS, Laser2DConfig, Laser2DFrontend, make_matcher
from tests.sim2d import AMOS_ANGLES, amos_pair, corridor, scan_points


def _matcher(name):
    return make_matcher(name, Laser2DConfig(matcher=name))


def _reference(m, pts):
    return m.build_reference([(np.zeros(3), m.describe(pts))])


@pytest.fixture(scope="module")
def room():
    return amos_pair(np.random.default_rng(3))


@pytest.mark.parametrize("name", MATCHERS)
@pytest.mark.parametrize("points", [np.zeros((0, 2)), np.array([[1.0, 0], [1, 0.1], [1, 0.2], [1, 0.3], [1, 0.4]])],
                         ids=["no-points", "five-points"])
def test_too_few_points_is_a_flagged_failure(name, points, room):
    m = _matcher(name)
    guess = np.array([0.1, 0.2, 0.3])
    r = m.match(_reference(m, room[0]), points, guess)
    assert r.degenerate and not r.usable(0.25)
    assert np.allclose(r.pose, guess)                         # a failure stays where it was told
    assert np.sqrt(np.linalg.eigvalsh(r.covariance[:2, :2])[-1]) >= 1.0  # metres: says nothing


@pytest.mark.parametrize("name", MATCHERS)
def test_empty_reference_is_a_flagged_failure(name, room):
    m = _matcher(name)
    r = m.match(_reference(m, np.zeros((0, 2))), room[1], np.zeros(3))
    assert r.degenerate and not r.usable(0.25)


@pytest.mark.parametrize("name", MATCHERS)
def test_random_garbage_is_never_confidently_wrong(name, room):
    rng = np.random.default_rng(5)
    m = _matcher(name)
    garbage = rng.uniform(-8, 8, size=(300, 2))
    r = m.match(_reference(m, room[0]), garbage, np.zeros(3))
    if r.usable(0.25):
        # If it claims a match, the truth-free check: its own residuals must be small.
        assert r.rmse < 0.05
    assert np.all(np.isfinite(r.covariance))


@pytest.mark.parametrize("name", MATCHERS)
def test_featureless_corridor_is_uncertain_along_it(name):
    rng = np.random.default_rng(7)
    walls = corridor(200.0, 2.0)
    ref = scan_points(walls, (0.0, 1.0, 0.0), AMOS_ANGLES, 30.0, 0.025, rng)
    cur = scan_points(walls, (0.5, 1.0, 0.0), AMOS_ANGLES, 30.0, 0.025, rng)
    m = _matcher(name)
    r = m.match(_reference(m, ref), cur, np.array([0.4, 0.0, 0.0]))
    lam, vec = np.linalg.eigh(r.covariance[:2, :2])
    assert abs(vec[0, 1]) > 0.95                  # the major axis lies along the corridor
    assert np.sqrt(lam[1]) > 3 * np.sqrt(lam[0])  # and is much longer than across


@pytest.mark.parametrize("name", MATCHERS)
def test_frontend_survives_bad_scans(name, room):
    fe = Laser2DFrontend(Laser2DConfig(matcher=name))
    fe.process(room[0], np.zeros(3), 0.0)
    for i, pts in enumerate([np.zeros((0, 2)), room[0][:5], np.full((50, 2), 3.0), room[1]]):
        out = fe.process(pts, np.array([0.01 * i, 0.0, 0.0]), 0.1 * (i + 1))
        assert np.all(np.isfinite(out.covariance))


@pytest.mark.parametrize("name", MATCHERS)
def test_pipeline_keeps_going_through_bad_scans(name, room):
    from pipelines.mapping2d import PipelineConfig, LaserMapping
    pipe = LaserMapping("r1", PipelineConfig(laser=Laser2DConfig(matcher=name)))
    bad = [np.zeros((0, 2)), room[0][:4], np.full((60, 2), 29.9), np.random.default_rng(1).uniform(-9, 9, (200, 2))]
    for k, pts in enumerate([room[0], *bad, room[1]]):
        out = pipe.add_scan(float(k), pts, (0.02 * k, 0.0, 0.0))
        assert np.all(np.isfinite(out.pose)) and np.all(np.isfinite(out.covariance))
