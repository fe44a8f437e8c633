import numpy as np
import pytest

from proto.se2 import between
from evaluation.relations import MissingPoseError, read_tum, relation_error, write_tum


def _relations_from(stamps, poses, pairs):
    rows = []
    for i, j in pairs:
        d = between(poses[i], poses[j])
        rows.append([stamps[i], stamps[j], d[0], d[1], d[2]])
    return np.array(rows)


def test_perfect_trajectory_has_zero_error_and_offsets_do_not_matter():
    rng = np.random.default_rng(0)
    stamps = np.arange(50) * 0.2 + 100.0
    poses = np.cumsum(rng.normal(0, 0.1, (50, 3)), axis=0)
    rel = _relations_from(stamps, poses, [(0, 10), (5, 40), (20, 21)])
    moved = poses.copy()
    moved[:, :2] += 5.0  # a global offset does not change relative poses
    e = relation_error(stamps, moved, rel)
    assert e.trans_mean < 1e-12 and e.rot_mean_deg < 1e-9 and e.count == 3


def test_known_error_and_missing_pose():
    stamps = np.array([1.0, 2.0])
    poses = np.array([[0, 0, 0], [1.0, 0, 0]])
    rel = np.array([[1.0, 2.0, 1.1, 0.0, np.radians(2)]])
    e = relation_error(stamps, poses, rel)
    assert e.trans_mean == pytest.approx(0.1) and e.rot_mean_deg == pytest.approx(2.0)
    with pytest.raises(MissingPoseError):
        relation_error(stamps, poses, np.array([[1.0, 3.0, 0, 0, 0]]))


def test_tum_round_trip(tmp_path):
    stamps = np.array([976052883.084537, 976052883.244112])
    poses = np.array([[1.0, 2.0, 3.0], [-1.0, 0.5, -2.5]])
    write_tum(tmp_path / "t.tum", stamps, poses)
    s, p = read_tum(tmp_path / "t.tum")
    assert np.allclose(s, stamps, atol=1e-6) and np.allclose(p, poses, atol=1e-8)
