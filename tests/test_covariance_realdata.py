"""The scan-match covariance against the spread of real errors (ground-truth relations)."""

import numpy as np
import pytest

from frontends.icp2d import PointToLineICP, Reference
from frontends.scan2d import make_scan_points, ranges_to_points
from frontends.se2 import between, wrap
from service.carmen import read_carmen
from service.metrics import load_relations

pytestmark = pytest.mark.realdata
CHI2_3_99 = 11.34


def _nees_on_relations(data_dir, name, seconds):
    log = read_carmen(data_dir / "carmen" / f"{name}.clf.bz2", max_seconds=seconds)
    rel = load_relations(data_dir / "carmen" / f"{name}.relations")
    by_stamp = {round(s.stamp_written, 6): s for s in log.scans}
    icp = PointToLineICP()
    out = []
    for t1, t2, x, y, th in rel:
        a, b = by_stamp.get(round(t1, 6)), by_stamp.get(round(t2, 6))
        if a is None or b is None:
            continue
        pa, pb = (ranges_to_points(s.ranges, s.angle_min, s.angle_increment, 0.0, s.range_max, s.mount, 40.0)
                  for s in (a, b))
        ref = make_scan_points(pa)
        m = icp.match(Reference.build(ref.points, ref.normals, ref.weights), pb,
                      between(np.array(a.odom), np.array(b.odom)))
        if m.inlier_ratio < 0.5:
            continue
        d = m.pose - np.array([x, y, th])
        d[2] = wrap(d[2])
        c, s = np.cos(m.pose[2]), np.sin(m.pose[2])
        e = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])   # in the scan's tangent
        out.append(e @ np.linalg.solve(m.covariance, e))
    return np.array(out)


def test_intel_match_covariance_is_honest(data_dir):
    nees = _nees_on_relations(data_dir, "intel", 300)
    assert len(nees) > 150
    assert 1.0 < np.median(nees) < 5.0          # chi-square(3) median: 2.37
    assert np.mean(nees > CHI2_3_99) < 0.05      # 1 % ideally


def test_fr079_match_covariance_is_not_far_off(data_dir):
    # FR079's residual errors are larger than Intel's for the same fit: the
    # default is tuned between the two, so FR079 comes out somewhat optimistic.
    nees = _nees_on_relations(data_dir, "fr079", 300)
    assert len(nees) > 150
    assert 1.0 < np.median(nees) < 8.0
    assert np.mean(nees > CHI2_3_99) < 0.25
