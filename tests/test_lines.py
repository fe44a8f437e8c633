import numpy as np

from frontends.lines import LineConfig, extract_lines, line_filter, transform_lines
from frontends.scan2d import ranges_to_points
from proto.se2 import transform_points, wrap
from tests.sim2d import box_room, cast

ANGLES = -np.pi + np.radians(0.5) * np.arange(720)


def scan(walls, pose, sigma=0.025, seed=0, angles=ANGLES):
    r = cast(walls, pose, angles, 30.0, sigma, np.random.default_rng(seed))
    return ranges_to_points(r, angles[0], angles[1] - angles[0], 0.0, 30.0)


def wall_lines(walls, pose):
    """Each wall as (normal angle mod pi, |rho|) in the frame of pose."""
    p0 = transform_points(-np.array([0, 0, pose[2]]), walls[:, :2] - pose[:2])
    p1 = transform_points(-np.array([0, 0, pose[2]]), walls[:, 2:] - pose[:2])
    d = p1 - p0
    ang = np.arctan2(d[:, 1], d[:, 0])
    nrm = np.column_stack([-np.sin(ang), np.cos(ang)])
    return np.mod(ang, np.pi), np.abs((nrm * p0).sum(1))


def test_box_room_walls_recovered_and_corners_split():
    walls = box_room(10, 10)
    pose = np.array([2.0, 3.0, 0.3])
    pts = scan(walls, pose)
    L = extract_lines(pts)
    w_ang, w_rho = wall_lines(walls, pose)
    seen = set()
    for a, rho, rms, n in zip(L.angle, L.rho, L.rms, L.count):
        diff_a = np.abs(wrap(2 * (np.mod(a, np.pi) - w_ang))) / 2
        k = int(np.argmin(diff_a + np.abs(rho - w_rho)))
        # Every segment is one wall (no segment across a corner), within the noise.
        assert diff_a[k] < np.radians(0.3)
        assert abs(rho - w_rho[k]) < 0.01
        assert rms < 0.03 and n >= 8
        seen.add(k)
    assert seen == {0, 1, 2, 3}
    assert line_filter(pts, L).mean() > 0.9


def test_gap_splits_a_wall():
    x = np.concatenate([np.linspace(-3, -0.5, 60), np.linspace(0.5, 3, 60)])
    pts = np.column_stack([x, np.full_like(x, 2.0)])
    L = extract_lines(pts)
    assert len(L) == 2
    assert np.all(np.abs(L.rho - 2.0) < 1e-9)
    assert L.length.max() < 2.6


def test_clutter_rejected():
    rng = np.random.default_rng(3)
    x = np.linspace(-3, 3, 150)
    wall = np.column_stack([x, np.full_like(x, 2.0) + rng.normal(0, 0.01, x.size)])
    clutter = rng.uniform([1.0, -3.0], [2.0, -2.0], (40, 2))      # a plant: no line
    clutter = clutter[np.argsort(np.arctan2(clutter[:, 1], clutter[:, 0]))]
    pts = np.concatenate([clutter, wall])
    L = extract_lines(pts)
    mask = line_filter(pts, L)
    assert mask[40:].mean() > 0.95
    assert mask[:40].mean() < 0.3
    assert len(L) >= 1 and abs(L.rho[np.argmax(L.count)] - 2.0) < 0.01


def test_transform_matches_fitting_transformed_points():
    walls = box_room(8, 6)
    pts = scan(walls, (3.0, 2.0, 0.2), 0.01, 5)
    pose = np.array([1.0, -2.0, 0.7])
    a = transform_lines(pose, extract_lines(pts))
    b = extract_lines(transform_points(pose, pts))
    assert len(a) == len(b)
    assert np.allclose(np.abs((a.normal * b.centroid).sum(1) - a.rho), 0, atol=1e-6)
    assert np.allclose(np.mod(a.angle, np.pi), np.mod(b.angle, np.pi), atol=1e-6)
    assert np.allclose(a.length, b.length, atol=1e-6)


def test_small_inputs_do_not_raise():
    for pts in (np.zeros((0, 2)), np.ones((5, 2)), np.zeros((30, 2))):
        L = extract_lines(pts)
        assert len(L.point_segment) == len(pts)
    L = extract_lines(np.random.default_rng(0).uniform(-10, 10, (200, 2)))
    assert (L.point_segment >= 0).mean() < 0.3


def test_min_points_and_length_configurable():
    x = np.linspace(0, 0.5, 12)
    pts = np.column_stack([x, np.ones_like(x)])
    assert len(extract_lines(pts)) == 1
    assert len(extract_lines(pts, LineConfig(min_length=1.0))) == 0
    assert len(extract_lines(pts, LineConfig(min_points=20))) == 0
