import numpy as np

from frontends.projection import ProjectionConfig, projection_filter, projection_filter_placed, visible_from
from frontends.scan2d import ranges_to_points
from proto.se2 import between, transform_points
from tests.sim2d import box_room, cast

ANGLES = -np.pi + np.radians(0.5) * np.arange(720)
# A 10 m room split by an interior wall at x = 5 from y = 2 to y = 8.
WALLS = np.vstack([box_room(10, 10), [[5.0, 2.0, 5.0, 8.0]]])
A, B = np.array([2.0, 5.0, 0.0]), np.array([8.0, 5.0, 0.3])


def scan(pose, angles=ANGLES, sigma=0.01, seed=0):
    r = cast(WALLS, pose, angles, 30.0, sigma, np.random.default_rng(seed))
    return ranges_to_points(r, angles[0], angles[1] - angles[0], 0.0, 30.0)


def truly_visible(viewer_pose, points_world, own_pose):
    """Ground truth: the viewer's ray towards each point reaches it, on the side of the
    (thin) interior wall the point's own sensor saw."""
    d = points_world - viewer_pose[:2]
    ang = np.arctan2(d[:, 1], d[:, 0]) - viewer_pose[2]
    hit = cast(WALLS, viewer_pose, ang, 30.0)
    on_inner = (np.abs(points_world[:, 0] - 5.0) < 0.1) & (points_world[:, 1] > 2) & (points_world[:, 1] < 8)
    other_side = np.sign(viewer_pose[0] - 5.0) != np.sign(own_pose[0] - 5.0)
    return (np.hypot(d[:, 0], d[:, 1]) <= hit + 0.05) & ~(on_inner & other_side)


def test_point_behind_the_interior_wall_is_removed_and_shared_points_kept():
    pa, pb = scan(A, seed=1), scan(B, seed=2)
    guess = between(A, B)
    ref_mask, cur_mask = projection_filter(pa, pb, guess)
    # B's view of the right outer wall straight behind the interior wall is hidden from A.
    pb_world = transform_points(B, pb)
    behind = (np.abs(pb_world[:, 0] - 10.0) < 0.05) & (np.abs(pb_world[:, 1] - 5.0) < 1.0)
    assert behind.sum() > 5 and not cur_mask[behind].any()
    # Agreement with ray-cast ground truth, both ways.
    assert np.mean(cur_mask == truly_visible(A, pb_world, B)) > 0.95
    assert np.mean(ref_mask == truly_visible(B, transform_points(A, pa), A)) > 0.95
    # The top and bottom walls near the gaps are seen by both: kept.
    shared = (pb_world[:, 1] > 9.9) & (np.abs(pb_world[:, 0] - 5.0) < 1.0)
    assert shared.sum() > 5 and cur_mask[shared].all()


def test_field_of_view_is_respected():
    front = np.radians(np.arange(-90, 90, 0.5))
    pa = scan(A, front, seed=3)                     # a 180 deg sensor looking along +x
    query = np.array([[1.0, 0.5], [-1.0, 0.2], [-0.5, -1.0], [0.5, -1.0]])
    vis = visible_from(pa, query)
    assert vis.tolist() == [True, False, False, True]
    explicit = visible_from(pa, query, ProjectionConfig(fov=(-np.pi / 2, np.pi / 2)))
    assert explicit.tolist() == [True, False, False, True]


def test_gaps_and_max_range():
    ang = np.radians(np.arange(-180, 180, 1.0))
    r = np.full(len(ang), 5.0)
    r[(ang > 0.5) & (ang < 1.0)] = 100.0           # no return there
    pts = ranges_to_points(r, ang[0], ang[1] - ang[0], 0.0, 30.0)
    q = np.array([[3 * np.cos(0.75), 3 * np.sin(0.75)], [8 * np.cos(0.75), 8 * np.sin(0.75)],
                  [8.0, 0.0], [4.0, 0.0], [60.0 * np.cos(0.75), 60.0 * np.sin(0.75)]])
    vis = visible_from(pts, q, ProjectionConfig(max_range=30.0))
    assert vis.tolist() == [True, True, False, True, False]
    assert not visible_from(pts, q, ProjectionConfig(visible_in_gaps=False))[:2].any()


def test_back_faces_are_dropped():
    # A thin wall seen from both sides: B's points lie on the side facing away from A.
    walls = np.array([[5.0, 0.0, 5.0, 10.0]])
    ang = np.radians(np.arange(-60, 60, 0.5))
    pb = ranges_to_points(cast(walls, (8.0, 5.0, np.pi), ang, 30.0), ang[0], ang[1] - ang[0], 0.0, 30.0)
    pa = ranges_to_points(cast(walls, (2.0, 5.0, 0.0), ang, 30.0) + 0.2, ang[0], ang[1] - ang[0], 0.0, 30.0)
    cur_in_a = transform_points(between((2.0, 5.0, 0.0), (8.0, 5.0, np.pi)), pb)
    origin = between((2.0, 5.0, 0.0), (8.0, 5.0, np.pi))[:2]
    # Without the back-face test the points pass (within A's range + tolerance) ...
    assert visible_from(pa, cur_in_a, ProjectionConfig(back_faces=False), query_origin=origin).mean() > 0.9
    # ... with it they are dropped.
    assert visible_from(pa, cur_in_a, ProjectionConfig(), query_origin=origin).mean() < 0.05


def test_placed_references():
    pa, pb = scan(A, seed=4), scan(B, seed=5)
    cur_pose = np.array([8.0, 3.0, 0.0])           # right of the interior wall, like B
    pc = scan(cur_pose, seed=6)
    ref_masks, cur_mask = projection_filter_placed([(A, pa), (B, pb)], pc, cur_pose)
    assert len(ref_masks) == 2 and len(ref_masks[0]) == len(pa)
    # The current scan shares B's room half: it sees most of B and less of A.
    assert ref_masks[1].mean() > ref_masks[0].mean()
    # A current point is kept when one reference sees it: the union of the single masks.
    _, only_a = projection_filter(pa, pc, between(A, cur_pose))
    _, only_b = projection_filter(pb, pc, between(B, cur_pose))
    assert np.array_equal(cur_mask, only_a | only_b)
    pc_world = transform_points(cur_pose, pc)
    truth = truly_visible(A, pc_world, cur_pose) | truly_visible(B, pc_world, cur_pose)
    assert np.mean(cur_mask == truth) > 0.95


def test_degenerate_inputs():
    assert visible_from(np.zeros((0, 2)), np.ones((3, 2))).tolist() == [False] * 3
    assert visible_from(np.ones((5, 2)), np.zeros((0, 2))).shape == (0,)
    rm, cm = projection_filter(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(3))
    assert rm.shape == (0,) and cm.shape == (0,)
