"""tests.sim3d: the spinning-laser simulator and its ground truth (issue 5)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from frontends.spin_geometry import from_message
from proto import SpinningSweep, decode, encode
from tests.sim3d import (
    OdometryError,
    Scene,
    SpinLaser,
    cast,
    corridor,
    flat,
    footprint_clearance,
    min_clearance,
    open_field,
    simulate_drive,
    simulate_sweep,
    tour,
    trajectory,
)

LASER = SpinLaser()
# ~20 s in room A: along the south side, a 90 deg turn, north, a 90+ deg turn towards the middle
SHORT = [(1.2, 1.2), (4.6, 1.2), (4.6, 2.5), (3.0, 2.6)]
CHAIR_MOVE = (0.6, 0.3)


@pytest.fixture(scope="module")
def drive():
    scene = flat()
    return simulate_drive(scene, SHORT, seed=5, second_pass_scene=scene.moved("chair", *CHAIR_MOVE),
                          second_pass_from=14.0)


def world_points(drive, msg: SpinningSweep) -> np.ndarray:
    """A sweep's points in the world, each moved by the true pose at its scanline's time."""
    pts = from_message(msg)
    x, y, th = drive.truth_at(pts.times).T
    c, s = np.cos(th), np.sin(th)
    p = pts.points
    return np.column_stack([x + c * p[:, 0] - s * p[:, 1], y + s * p[:, 0] + c * p[:, 1], p[:, 2]])


# --------------------------------------------------------------------------- scenes and casting


def test_cast_against_a_known_box():
    box = Scene(np.array([[2.0, -1.0, -1.0, 3.0, 1.0, 1.0]]), ("cabinet",))
    o = np.zeros(3)
    d = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [1, 0.5, 0], [1, 0, 0.5]], float)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = cast(box, o, d, 30.0)
    np.testing.assert_allclose(r[[0, 3, 4]], [2.0, math.hypot(2, 1), math.hypot(2, 1)], rtol=0, atol=1e-12)
    assert np.isinf(r[1]) and np.isinf(r[2])
    assert np.isinf(cast(box, o, d[:1], max_range=1.5)).all()
    # a ray from inside a box ignores it; axis-parallel rays just inside a face still hit
    assert np.isinf(cast(box, [2.5, 0, 0], [1.0, 0, 0]))
    assert cast(box, [0, 0.999, -0.999], [1.0, 0, 0])[0] == 2.0


def test_cast_picks_the_nearest_of_several_boxes_and_chunks():
    boxes = np.array([[5.0, -1, -1, 6, 1, 1], [2.0, -1, -1, 3, 1, 1], [8.0, -9, -9, 9, 9, 9]])
    scene = Scene(boxes, ("wall",) * 3)
    n = 300_000  # several blocks
    rng = np.random.default_rng(0)
    d = np.column_stack([np.ones(n), rng.uniform(-0.2, 0.2, (n, 2))])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = cast(scene, np.zeros(3), d)
    np.testing.assert_allclose(r, 2.0 / d[:, 0], atol=1e-12)


def test_distance_to_box_surfaces():
    scene = Scene(np.array([[0.0, 0, 0, 1, 1, 1], [3.0, 0, 0, 4, 1, 1]]), ("table", "chair"))
    pts = np.array([
        [0.5, 0.5, 1.2],   # above a face
        [1.5, 1.5, 0.5],   # off an edge
        [-1.0, -1.0, -1.0],  # off a corner
        [0.5, 0.5, 0.9],   # inside, near the top
        [2.0, 0.5, 0.5],   # between the two boxes, nearer the first
        [3.0, 0.2, 0.7],   # on a face
    ])
    np.testing.assert_allclose(scene.distance(pts), [0.2, math.sqrt(0.5), math.sqrt(3), 0.1, 1.0, 0.0], atol=1e-12)
    d, idx = scene.nearest(pts)
    assert idx.tolist()[:5] == [0, 0, 0, 0, 0] and idx[5] == 1


def test_moved_shifts_only_the_named_boxes():
    scene = flat()
    moved = scene.moved("chair", *CHAIR_MOVE)
    chair = scene.select("chair")
    assert chair.sum() == 6  # seat, back, four legs
    np.testing.assert_allclose(moved.boxes[chair] - scene.boxes[chair], [[0.6, 0.3, 0, 0.6, 0.3, 0]] * 6)
    assert np.array_equal(moved.boxes[~chair], scene.boxes[~chair]) and moved.names == scene.names
    with pytest.raises(KeyError):
        scene.moved("sofa", 1.0, 0.0)


def test_flat_layout():
    scene = flat()
    assert {"wall", "floor", "ceiling", "table", "cabinet", "shelves", "chair"} <= set(scene.names)
    lo, hi = scene.boxes[:, :3].min(0), scene.boxes[:, 3:].max(0)
    np.testing.assert_allclose([lo, hi], [[-0.1, -0.1, -0.1], [12.1, 5.1, 2.7]])
    assert np.array_equal(flat(3).boxes, flat(3).boxes) and not np.array_equal(flat(3).boxes, flat(4).boxes)
    assert np.array_equal(flat(3).select("wall"), flat(4).select("wall"))


def test_planes_are_the_visible_faces():
    planes = flat().planes()
    for n, offset, fmin, fmax in planes:
        assert np.linalg.norm(n) == 1.0
        assert n @ fmin + offset == pytest.approx(0.0) and n @ fmax + offset == pytest.approx(0.0)
    keyed = {(tuple(n), round(off, 6)) for n, off, _, _ in planes}
    assert ((0.0, 0.0, 1.0), 0.0) in keyed        # the floor, seen from above
    assert ((0.0, 0.0, -1.0), 2.6) in keyed       # the ceiling, seen from below
    assert ((1.0, 0.0, 0.0), 0.0) in keyed        # the west wall's inner side (x = 0)
    assert ((0.0, 0.0, -1.0), -0.1) not in keyed  # the underside of the floor
    assert ((-1.0, 0.0, 0.0), 0.1) not in keyed   # the west wall's outer side (x = -0.1)
    big = flat().planes(min_area=1.0)
    assert 10 <= len(big) < len(planes)
    assert any(n[2] == 1.0 for n, *_ in open_field().planes())  # open sky: the ground is visible


# --------------------------------------------------------------------------- sweeps


def test_sweep_is_deterministic_given_the_seed():
    a = simulate_sweep(flat(), (3.0, 2.5, 0.2), seed=1)
    b = simulate_sweep(flat(), (3.0, 2.5, 0.2), seed=1)
    c = simulate_sweep(flat(), (3.0, 2.5, 0.2), seed=2)
    assert a == b and a != c
    assert a.ranges.shape == (60, 1081) and a.stamp == a.line_stamps[-1]
    assert decode(encode(a)) == a  # a real, valid wire message


def test_culled_casting_matches_the_plain_cast():
    # simulate_sweep only casts each line against the boxes its plane crosses
    exact = SpinLaser(range_noise=0.0)
    msg = simulate_sweep(flat(), (8.0, 1.5, 2.0), laser=exact)
    pts = from_message(msg)
    t = msg.mount.matrix()
    assert len(pts) == 60 * 1081
    c, s = math.cos(2.0), math.sin(2.0)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    origin = rot @ t[:3, 3] + [8.0, 1.5, 0.0]
    world = pts.points @ rot.T + [8.0, 1.5, 0.0]
    dirs = (world - origin) / pts.ranges[:, None]
    np.testing.assert_allclose(cast(flat(), origin, dirs, 30.0), pts.ranges, atol=2e-5)  # float32 ranges


def test_corridor_sweep_is_walls_floor_and_ceiling():
    scene = corridor()
    pts = from_message(simulate_sweep(scene, (0.0, 0.0, 0.0)))
    assert pts.valid_fraction > 0.99  # only the two ends of a 40 m corridor give no return
    d, idx = scene.nearest(pts.points)  # robot at the origin: base_link = world
    assert d.max() < 4 * LASER.range_noise
    names = np.array(scene.names)[idx]
    assert set(names) == {"wall", "floor", "ceiling"}
    assert (names == "wall").mean() > 0.3


def test_open_field_sweep_mostly_no_return():
    pts = from_message(simulate_sweep(open_field(), (0.0, 0.0, 0.0)))
    assert 0 < pts.valid_fraction < 0.5


# --------------------------------------------------------------------------- a drive


def test_drive_shape_and_timing(drive):
    assert 18.0 < drive.duration < 25.0
    assert np.all(np.diff(drive.truth_stamps) <= 0.01)                        # >= 100 Hz
    np.testing.assert_allclose(np.diff(drive.odom_stamps), 1 / OdometryError().rate_hz)
    assert drive.truth_stamps[0] == drive.odom_stamps[0] == 1000.0
    assert len(drive.sweeps) == int(drive.duration / LASER.sweep_period)
    stamps = np.array([m.stamp for m in drive.sweeps])
    np.testing.assert_allclose(np.diff(stamps), LASER.sweep_period, atol=1e-9)
    np.testing.assert_allclose(drive.sweep_truth, drive.truth_at(stamps), atol=1e-12)
    np.testing.assert_allclose(drive.truth_at(drive.truth_stamps[7]), drive.truth_poses[7])
    assert drive.truth_at(stamps).shape == (len(stamps), 3) and drive.odom_at(1001.0).shape == (3,)


def test_consecutive_sweeps_continue(drive):
    k = LASER.lines_per_sweep
    for i, (a, b) in enumerate(zip(drive.sweeps, drive.sweeps[1:])):
        assert (a.seq, b.seq) == (i, i + 1)
        assert b.line_stamps[0] - a.line_stamps[-1] == pytest.approx(LASER.line_period)
        step = np.mod(b.line_angles[0] - a.line_angles[-1], 2 * math.pi)
        assert step == pytest.approx(math.pi / k)
    angles = np.concatenate([m.line_angles for m in drive.sweeps])
    assert angles.min() >= 0.0 and angles.max() < 2 * math.pi  # wrapped, as an encoder reports
    np.testing.assert_allclose(np.diff(np.unwrap(angles)), math.pi / k)


def test_odometry_over_estimates_rotation(drive):
    truth = drive.truth_at(drive.odom_stamps)
    np.testing.assert_allclose(drive.odom_poses[0], truth[0])
    turned = np.abs(np.diff(truth[:, 2])).sum()
    assert turned > math.radians(150)  # the drive does turn
    ratio = np.abs(np.diff(drive.odom_poses[:, 2])).sum() / turned
    assert ratio == pytest.approx(OdometryError().rotation_scale, abs=0.01)
    travelled = np.linalg.norm(np.diff(truth[:, :2], axis=0), axis=1).sum()
    odom_step = np.linalg.norm(np.diff(drive.odom_poses[:, :2], axis=0), axis=1).sum()
    assert odom_step == pytest.approx(travelled, rel=0.02)
    assert np.linalg.norm(drive.odom_poses[-1, :2] - truth[-1, :2]) > 0.1  # so the pose drifts


def test_drive_is_deterministic_given_the_seed(drive):
    again = simulate_drive(flat(), SHORT[:2], seed=5)
    other = simulate_drive(flat(), SHORT[:2], seed=6)
    assert again.sweeps[0] == simulate_drive(flat(), SHORT[:2], seed=5).sweeps[0]
    assert np.array_equal(again.odom_poses, simulate_drive(flat(), SHORT[:2], seed=5).odom_poses)
    assert again.sweeps[0] != other.sweeps[0] and not np.array_equal(again.odom_poses, other.odom_poses)
    assert np.array_equal(again.truth_poses, other.truth_poses)  # the noise is the laser's and the wheels'


def test_sweeps_deskewed_with_the_truth_lie_on_the_scene(drive):
    # the robot turns during these sweeps: only each line's own pose puts every point on a surface
    turning = [m for m, a, b in zip(drive.sweeps, drive.truth_at([m.line_stamps[0] for m in drive.sweeps]),
                                    drive.sweep_truth) if abs(b[2] - a[2]) > 0.3]
    assert turning
    msg = turning[0]
    world = world_points(drive, msg)
    assert drive.scene.distance(world).max() < 4 * LASER.range_noise
    # whereas one pose for the whole sweep (no deskewing) leaves far points metres off
    pts = from_message(msg)
    x, y, th = drive.truth_at(msg.stamp)
    c, s = math.cos(th), math.sin(th)
    rigid = np.column_stack([x + c * pts.points[:, 0] - s * pts.points[:, 1],
                             y + s * pts.points[:, 0] + c * pts.points[:, 1], pts.points[:, 2]])
    assert np.percentile(drive.scene.distance(rigid), 90) > 0.1


def test_second_pass_sees_the_moved_chair(drive):
    switch = drive.second_pass_from
    assert switch == 1014.0
    late = [m for m in drive.sweeps if m.line_stamps[0] >= switch]
    early = [m for m in drive.sweeps if m.stamp < switch]
    assert late and early
    moved = drive.second_pass_scene
    on_new = moved.distance(world_points(drive, late[-1]))
    on_old = drive.scene.distance(world_points(drive, late[-1]))
    assert on_new.max() < 4 * LASER.range_noise and on_old.max() > 0.1
    assert drive.scene.distance(world_points(drive, early[0])).max() < 4 * LASER.range_noise


# --------------------------------------------------------------------------- the tour


def test_tour_lasts_minutes_and_keeps_clear():
    scene = flat()
    wp = tour(scene)
    assert wp.shape[1] == 2 and np.array_equal(wp[0], wp[-1])
    assert min_clearance(scene, wp) >= 0.5
    poses = trajectory(wp)  # the drive's truth, without casting a single sweep
    assert poses.shape[0] / 200.0 > 180.0  # seconds: several minutes
    assert footprint_clearance(scene, poses[:, :2]) > 0.5  # the arcs cut no corners into furniture
    assert len(tour(scene, passes=3)) > len(wp)
    for seed in (1, 2):
        tour(flat(seed))
    with pytest.raises(ValueError, match="within"):
        tour(scene.moved("chair", 0.0, -1.0))  # the chair in the way
