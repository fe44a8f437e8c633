import numpy as np

from frontends.correlative import CorrelativeMatcher
from frontends.scan2d import ranges_to_points
from tests.sim2d import box_room, cast

ANGLES = np.radians(np.arange(-90, 90, 1.0))


def test_finds_a_far_off_match():
    walls = np.vstack([box_room(12, 8), [[4, 0, 4, 3], [8, 8, 8, 5], [0, 4, 2, 4]]])
    ref = ranges_to_points(cast(walls, (6, 4, 0.0), ANGLES, 30, 0.01).astype(np.float32), ANGLES[0], 1e-2 * 0 + np.radians(1), 0, 30)
    cur = ranges_to_points(cast(walls, (6.6, 3.6, np.radians(12)), ANGLES, 30, 0.01).astype(np.float32), ANGLES[0], np.radians(1), 0, 30)
    m = CorrelativeMatcher()
    res = m.match(m.grids(ref), cur, np.zeros(3))
    assert np.hypot(res.pose[0] - 0.6, res.pose[1] + 0.4) < 0.08
    assert abs(res.pose[2] - np.radians(12)) < np.radians(1.5)
    assert res.score > 0.7
