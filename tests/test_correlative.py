import numpy as np
import pytest

from frontends.correlative import CorrelativeMatcher
from frontends.icp2d import PointToLineICP, Reference
from frontends.scan2d import make_scan_points, ranges_to_points
from tests.sim2d import box_room, cast

ANGLES = np.radians(np.arange(-90, 90, 1.0))


def _scan(walls, pose):
    r = cast(walls, pose, ANGLES, 30, 0.01).astype(np.float32)
    return ranges_to_points(r, ANGLES[0], np.radians(1.0), 0, 30)


def test_finds_a_far_off_match_that_icp_then_refines():
    walls = np.vstack([box_room(12, 8), [[4, 0, 4, 3], [8, 8, 8, 5], [0, 4, 2, 4]]])
    ref, cur = _scan(walls, (6, 4, 0.0)), _scan(walls, (6.6, 3.6, np.radians(12)))
    truth = np.array([0.6, -0.4, np.radians(12)])
    m = CorrelativeMatcher()
    coarse = m.match(m.grid(ref), cur, np.zeros(3))
    # Within one coarse cell and angle step of the truth...
    assert np.hypot(*(coarse.pose[:2] - truth[:2])) < 0.15
    assert abs(coarse.pose[2] - truth[2]) < np.radians(1.6)
    assert coarse.score > 0.7
    # ...where ICP alone from zero would not get, but from here it does.
    s = make_scan_points(ref)
    fine = PointToLineICP().match(Reference.build(s.points, s.normals, s.weights), cur, coarse.pose)
    assert np.hypot(*(fine.pose[:2] - truth[:2])) < 0.01 and abs(fine.pose[2] - truth[2]) < np.radians(0.2)


def test_branch_and_bound_finds_the_exhaustive_optimum_over_a_wide_window():
    from frontends.correlative import _search, _subsample, search_wide
    walls = np.vstack([box_room(12, 8), [[4, 0, 4, 3], [8, 8, 8, 5], [0, 4, 2, 4]]])
    ref, cur = _scan(walls, (6, 4, 0.0)), _scan(walls, (8.1, 2.6, np.radians(-33)))
    truth = np.array([2.1, -1.4, np.radians(-33)])
    m = CorrelativeMatcher()
    grid = m.grid(ref)
    pts = _subsample(cur, 60)
    full_pose, full_score = _search(grid, pts, np.zeros(3), 3.0, np.radians(40), np.radians(1.5))
    bnb_pose, bnb_score = search_wide(grid, pts, np.zeros(3), 3.0, np.radians(40), np.radians(1.5))
    assert bnb_score == pytest.approx(full_score, abs=1e-6)
    assert np.allclose(bnb_pose, full_pose)
    # The default window (1 m, 20 deg) cannot reach it; the wide one does.
    assert np.hypot(*(m.match(grid, cur, np.zeros(3)).pose[:2] - truth[:2])) > 0.5
    wide = m.match_wide(grid, cur, np.zeros(3), 3.0, np.radians(40))
    assert np.hypot(*(wide.pose[:2] - truth[:2])) < 0.15 and abs(wide.pose[2] - truth[2]) < np.radians(1.6)
