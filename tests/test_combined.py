"""The combined matcher picks Cox where the scans are polygonal and IDC elsewhere, and says which."""

import numpy as np
import pytest

from frontends.combined import CombinedConfig, CombinedMatcher
from frontends.cox import ExtendedCox
from frontends.idc import ExtendedIDC
from frontends.matching import IDEAL_SENSOR
from frontends.cox import CoxConfig
from frontends.idc import IDCConfig
from proto.se2 import compose
from tests.sim2d import AMOS_ANGLES, AMOS_TRUTH, amos_pair, scan_points


def matcher(**kw):
    return CombinedMatcher(ExtendedCox(CoxConfig(noise=IDEAL_SENSOR)), ExtendedIDC(IDCConfig(noise=IDEAL_SENSOR)),
                           CombinedConfig(**kw))


def pillars(count=80, size=0.15, seed=0, extent=6.0):
    """A hall of small square pillars: no wall long enough for a line segment."""
    rng = np.random.default_rng(seed)
    c = rng.uniform(-extent, extent, size=(count, 2))
    c = c[np.hypot(c[:, 0], c[:, 1]) > 1.5]
    h = size / 2
    corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    return np.array([[*(p + corners[i]), *(p + corners[(i + 1) % 4])] for p in c for i in range(4)])


def with_pillars():
    """The paper's room with six pillars along two walls: mostly, not only, walls."""
    from tests.sim2d import box_room
    h = 0.15
    corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    centres = [(8.5, 2), (8.5, 4), (8.5, 6), (8.5, 8), (2, 8.5), (5, 8.5)]
    posts = [[*(np.add(c, corners[i])), *(np.add(c, corners[(i + 1) % 4]))] for c in centres for i in range(4)]
    return np.vstack([box_room(10.0, 10.0), np.array(posts)])


def match(m, ref_pts, cur_pts, guess=np.zeros(3)):
    return m.match(m.build_reference([(np.zeros(3), m.describe(ref_pts))]), cur_pts, guess)


def test_polygonal_room_goes_to_cox():
    ref, cur = amos_pair(np.random.default_rng(1))
    r = match(matcher(), ref, cur)
    assert r.matcher == "combined/cox"
    assert np.allclose(r.pose, AMOS_TRUTH, atol=(0.01, 0.01, np.radians(0.1)))


def test_pillar_hall_goes_to_idc():
    rng = np.random.default_rng(2)
    walls = pillars()
    truth = np.array([0.2, -0.1, np.radians(3.0)])
    a = np.array([0.0, 0.0, 0.0])
    ref = scan_points(walls, a, AMOS_ANGLES, 30.0, 0.01, rng)
    cur = scan_points(walls, compose(a, truth), AMOS_ANGLES, 30.0, 0.01, rng)
    m = matcher()
    r = match(m, ref, cur)
    assert r.matcher == "combined/idc"
    assert np.allclose(r.pose, truth, atol=(0.02, 0.02, np.radians(0.3)))


@pytest.mark.parametrize("threshold, chosen", [(0.5, "combined/cox"), (0.99, "combined/idc")])
def test_threshold_is_configurable(threshold, chosen):
    rng = np.random.default_rng(3)
    walls = with_pillars()
    a = np.array([2.0, 2.0, 0.0])
    ref = scan_points(walls, a, AMOS_ANGLES, 30.0, 0.01, rng)
    cur = scan_points(walls, compose(a, AMOS_TRUTH), AMOS_ANGLES, 30.0, 0.01, rng)
    r = match(matcher(min_line_fraction=threshold), ref, cur)
    assert r.matcher == chosen
    assert np.allclose(r.pose, AMOS_TRUTH, atol=(0.01, 0.01, np.radians(0.1)))


def test_cox_failure_falls_back_to_idc():
    ref, cur = amos_pair(np.random.default_rng(4))
    m = matcher(min_line_fraction=0.0)
    # 15 points: too few for Cox, which says so; IDC is asked instead.
    r = match(m, ref, cur[:15])
    assert r.matcher == "combined/idc"
    off = matcher(min_line_fraction=0.0, idc_on_cox_failure=False)
    assert match(off, ref, cur[:15]).matcher == "combined/cox"
