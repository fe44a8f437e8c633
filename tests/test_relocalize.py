"""Relocalization (the kidnapped robot): simulated maps with ground truth, then a real Intel segment."""

import numpy as np
import pytest

from frontends.relocalize import Relocalizer, RelocalizerConfig
from proto.se2 import wrap

from tests.sim2d import box_room, scan_points

ANGLES = -np.pi + np.radians(1.0) * np.arange(360)      # a 360-deg laser at 1 deg
MAX_RANGE = 20.0
SIGMA = 0.01


def _box(x0, y0, x1, y1):
    return np.array([[x0, y0, x1, y0], [x1, y0, x1, y1], [x1, y1, x0, y1], [x0, y1, x0, y0]], float)


def _floor() -> np.ndarray:
    """A 20 m x 12 m floor: three rooms joined by doors, pillars, a slanted wall; nothing symmetric."""
    return np.concatenate([
        box_room(20.0, 12.0),
        [[8, 0, 8, 5], [8, 7, 8, 12],            # left | middle, door at y 5..7
         [14, 0, 14, 3], [14, 5, 14, 12],        # middle | right, door at y 3..5
         [0, 6, 3, 6], [5, 6, 8, 6],             # left room split, door at x 3..5
         [16, 9, 19, 11.5]],                     # a slanted wall in the right room
        _box(2.0, 2.0, 2.6, 2.4), _box(10.5, 8.0, 11.0, 9.5), _box(11.5, 2.0, 12.5, 2.3),
        _box(17.0, 1.0, 17.4, 1.4), _box(5.5, 9.0, 6.5, 9.4),
    ])


def _path() -> np.ndarray:
    """Waypoints through every room of the floor."""
    return np.array([[2.0, 4.0], [4.0, 5.0], [4.0, 7.5], [2.0, 9.5], [6.0, 10.5], [7.0, 6.5], [10.0, 6.0],
                     [12.0, 5.0], [12.5, 9.0], [13.0, 4.0], [16.0, 4.0], [18.0, 7.0], [15.5, 10.5]])


def _trajectory(waypoints: np.ndarray, step: float) -> np.ndarray:
    seg = np.diff(waypoints, axis=0)
    out = []
    for p, d in zip(waypoints[:-1], seg):
        n = max(int(np.ceil(np.hypot(*d) / step)), 1)
        heading = np.arctan2(d[1], d[0])
        out += [[*(p + d * k / n), heading] for k in range(n)]
    return np.array(out)


def _map(walls, poses, rng):
    return Relocalizer(poses, [scan_points(walls, p, ANGLES, MAX_RANGE, SIGMA, rng) for p in poses])


def _query(walls, pose, rng):
    return scan_points(walls, pose, ANGLES, MAX_RANGE, SIGMA, rng)


def _error(result, truth):
    return float(np.hypot(*(result.pose[:2] - truth[:2]))), float(np.degrees(abs(wrap(result.pose[2] - truth[2]))))


@pytest.fixture(scope="module")
def floor_map():
    rng = np.random.default_rng(1)
    walls = _floor()
    poses = _trajectory(_path(), 0.5)
    return walls, poses, _map(walls, poses, rng)


def test_pose_found_from_no_prior(floor_map):
    walls, poses, reloc = floor_map
    rng = np.random.default_rng(2)
    # Between keyframes, off the path and turned away from its heading: never a map scan.
    for row in (3, 20, 41, 57):
        truth = poses[row] + np.array([0.17, -0.12, np.radians(37.0)])
        r = reloc.relocalize(_query(walls, truth, rng))
        assert r.success, r.reason
        dxy, dth = _error(r, truth)
        assert dxy < 0.05 and dth < 0.5
        assert r.covariance.shape == (3, 3) and np.all(np.linalg.eigvalsh(r.covariance) > 0)
        assert np.sqrt(np.linalg.eigvalsh(r.covariance[:2, :2])[-1]) < 0.05
        assert 0.0 < r.confidence <= 1.0 and r.score > 0.8
        assert np.hypot(*(poses[r.keyframe, :2] - truth[:2])) < 0.5


def test_a_robot_turned_round_is_found(floor_map):
    walls, poses, reloc = floor_map
    rng = np.random.default_rng(3)
    for row in (10, 33):
        truth = poses[row] + np.array([0.05, 0.08, np.pi])
        truth[2] = wrap(truth[2])
        r = reloc.relocalize(_query(walls, truth, rng))
        assert r.success, r.reason
        dxy, dth = _error(r, truth)
        assert dxy < 0.05 and dth < 0.5


def test_a_place_not_in_the_map_is_a_failure(floor_map):
    walls, poses, reloc = floor_map
    rng = np.random.default_rng(4)
    # Somewhere else: a room of another shape with clutter the floor does not have.
    other = np.concatenate([box_room(7.0, 5.0), _box(1.0, 3.0, 1.3, 3.3), _box(4.0, 1.0, 4.6, 1.2),
                            [[5.5, 4.0, 6.5, 3.0]]])
    for pose in ([2.0, 2.0, 0.3], [5.0, 3.0, -2.0], [3.5, 1.5, 1.4]):
        r = reloc.relocalize(_query(other, np.array(pose), rng))
        assert not r.success, (pose, r.pose, r.score, r.margin)
        assert r.confidence == 0.0 and r.reason != "ok"


def test_two_identical_rooms_are_ambiguous_until_a_hint_picks_one():
    rng = np.random.default_rng(5)
    room = np.concatenate([box_room(6.0, 4.0), _box(1.0, 1.0, 1.5, 1.3), [[4.0, 4.0, 6.0, 2.5]]])
    shift = np.array([12.0, 0.0, 12.0, 0.0])
    walls = np.concatenate([room, room + shift])
    inside = _trajectory(np.array([[1.0, 2.5], [3.0, 2.0], [4.0, 1.0], [2.5, 3.0]]), 0.5)
    poses = np.concatenate([inside, inside + [12.0, 0.0, 0.0]])
    reloc = _map(walls, poses, rng)
    truth = np.array([14.6, 1.9, 0.7])                      # in the second room
    scan = _query(walls, truth, rng)
    blind = reloc.relocalize(scan)
    assert not blind.success and blind.reason.startswith("ambiguous")
    assert blind.candidates_tried >= 2
    cov = np.diag([1.0, 1.0, np.radians(20.0) ** 2])
    hinted = reloc.relocalize(scan, hint=[15.0, 2.5, 0.5], hint_covariance=cov)
    assert hinted.success, hinted.reason
    dxy, dth = _error(hinted, truth)
    assert dxy < 0.05 and dth < 0.5
    # A hint on the first room finds the same view there, at the copy's pose.
    other = reloc.relocalize(scan, hint=[3.0, 2.5, 0.5], hint_covariance=cov)
    assert other.success
    dxy, dth = _error(other, truth - [12.0, 0.0, 0.0])
    assert dxy < 0.05 and dth < 0.5
    # A hint where the map has no keyframe leaves nothing to search.
    nowhere = reloc.relocalize(scan, hint=[9.0, 10.0, 0.0], hint_covariance=cov)
    assert not nowhere.success and "region" in nowhere.reason
    # The heading interval is searched, not the full turn: 3 sigma of 20 deg around 180 deg off.
    wrong_way = reloc.relocalize(scan, hint=[15.0, 2.5, 0.7 + np.pi], hint_covariance=cov)
    assert not wrong_way.success or abs(wrap(wrong_way.pose[2] - (0.7 + np.pi))) <= np.radians(61)


def test_config_is_strict():
    with pytest.raises(ValueError):
        RelocalizerConfig(no_such_field=1)
    with pytest.raises(ValueError):
        Relocalizer(np.zeros((2, 3)), [np.zeros((5, 2))])


@pytest.mark.realdata
def test_intel_head_relocalizes_in_its_own_map(intel_head):
    """The offline pipeline's map of Intel's first 200 s; scans that were not keyframes, no prior."""
    from evaluation.offline import feed
    from pipelines.mapping2d import LaserMapping

    pipe = LaserMapping("intel")
    scans, keyframe = [], []
    for _, pts, out in feed(pipe, intel_head.records, until=intel_head.records[0].stamp + 200.0):
        keyframe.append(out.keyframe is not None)
        scans.append(pts)
    _, truth = pipe.trajectory()
    reloc = Relocalizer(pipe.graph.poses(), [k.scan for k in pipe.keyframes])
    rng = np.random.default_rng(0)
    rows = rng.choice(np.flatnonzero(~np.array(keyframe)), size=8, replace=False)
    correct = wrong = 0
    for i in rows:
        r = reloc.relocalize(scans[i])
        if r.success:
            dxy, dth = _error(r, truth[i])
            good = dxy < 0.3 and dth < 3.0
            correct += good
            wrong += not good
        assert r.seconds < 5.0
    assert wrong == 0
    assert correct >= 6
