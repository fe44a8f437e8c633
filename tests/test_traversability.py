"""The traversability grid (graph/traversability.py) on hand-made clouds and a turntable scan."""

import zlib

import numpy as np
import pytest

from maps.planning import frontier, plan
from maps.traversability import Cell, GridConfig, analyse

ROBOT_RADIUS = GridConfig().robot_radius


# --------------------------------------------------------------------------- clouds

def patch(rng, x0, y0, x1, y1, per_cm2, z=0.0, noise=0.002):
    """Uniform points on a horizontal rectangle at height z, per_cm2 points per cm^2."""
    n = int(round((x1 - x0) * (y1 - y0) * 1e4 * per_cm2))
    pts = np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n), np.full(n, z)])
    return pts + np.column_stack([np.zeros((n, 2)), rng.normal(0, noise, n)])


def box(rng, x0, y0, x1, y1, height, per_cm2):
    """A box's top and four sides (points on the sides at the same density per cm^2)."""
    sides = []
    for (ax, ay, bx, by) in ((x0, y0, x1, y0), (x1, y0, x1, y1), (x1, y1, x0, y1), (x0, y1, x0, y0)):
        n = int(np.hypot(bx - ax, by - ay) * height * 1e4 * per_cm2)
        t, z = rng.uniform(0, 1, n), rng.uniform(0, height, n)
        sides.append(np.column_stack([ax + t * (bx - ax), ay + t * (by - ay), z]))
    return np.vstack([patch(rng, x0, y0, x1, y1, per_cm2, z=height)] + sides)


def turntable_room(n=40_000, robot=(1.2, 1.0), room=(4.0, 2.5), boxes=None, r_max=3.0, r_min=0.1,
                   wall_height=0.35, noise=0.002, seed=0):
    """(N, 3) world points of one turntable line-laser scan from robot in a box room.

    Rays at uniform angles and uniform ranges in [r_min, r_max] (so the density falls as
    1/r, like a turntable scan: dense near the robot, sparse far away) land on the floor
    unless a box or wall is hit first, which then gets a point at a random height of
    its face (hidden floor behind it stays unscanned); boxes are (x0, y0, x1, y1, height).
    """
    rng = np.random.default_rng(seed)
    if boxes is None:
        boxes = [(2.2, 0.3, 2.6, 0.8, 0.2), (0.3, 1.7, 0.9, 2.1, 0.15), (2.8, 1.6, 3.3, 2.0, 0.25)]
    boxes = np.asarray(boxes, float).reshape(-1, 5)
    origin = np.asarray(robot, float)
    th = rng.uniform(0, 2 * np.pi, n)
    r = rng.uniform(r_min, r_max, n)
    u = np.column_stack([np.cos(th), np.sin(th)])
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / u
        wall = np.where(u > 0, np.asarray(room) - origin, -origin) * inv       # room exit per axis
        t_hit = np.nanmin(np.where(np.isfinite(wall), wall, np.inf), 1)
        top = np.full(n, wall_height)
        for x0, y0, x1, y1, height in boxes:                                     # slab test per box
            a, b = (np.array([x0, y0]) - origin) * inv, (np.array([x1, y1]) - origin) * inv
            near, far = np.nanmax(np.minimum(a, b), 1), np.nanmin(np.maximum(a, b), 1)
            hit = (near <= far) & (near > 0) & (near < t_hit)
            t_hit, top = np.where(hit, near, t_hit), np.where(hit, height, top)
    on_floor = r < t_hit
    keep = on_floor | (t_hit < r_max)
    xy = origin + u * np.where(on_floor, r, t_hit)[:, None]
    z = np.where(on_floor, 0.0, rng.uniform(0, 1, n) * top)
    pts = np.column_stack([xy, z])[keep]
    return pts + rng.normal(0, noise, pts.shape)


def cells_where(grid, fn):
    """Boolean (H, W): fn(x, y) at every cell centre."""
    h, w = grid.shape
    xy = grid.centre_of(np.stack(np.meshgrid(np.arange(h), np.arange(w), indexing="ij"), -1))
    return fn(xy[..., 0], xy[..., 1])


def dist_to_rect(x, y, x0, y0, x1, y1):
    return np.hypot(np.maximum(np.maximum(x0 - x, x - x1), 0), np.maximum(np.maximum(y0 - y, y - y1), 0))


# --------------------------------------------------------------------------- states

def test_flat_floor_is_occupied_and_safe():
    rng = np.random.default_rng(1)
    # A dense floor inside the sparse fringe a scan's range limit leaves.
    pts = np.vstack([patch(rng, -1, -1, 1, 1, 2.0),
                     patch(rng, -1.4, -1.4, 1.4, 1.4, 0.1)])
    g = analyse(pts, (0, 0))
    inner = cells_where(g, lambda x, y: (np.abs(x) < 1) & (np.abs(y) < 1))
    assert g.occupied[inner].all() and not g.obstacle[inner].any() and not g.skewed[inner].any()
    assert not g.cliff.any()
    assert g.safe[inner].all() and g.reachable[inner].all()


def test_a_floor_floating_in_unknown_space_is_a_table_top():
    # Dense floor that ends in unknown space with no sparse fringe: its edge is a cliff edge
    # (the seed's bridge, 6.2.1), so a robot radius along the border is not safe.
    rng = np.random.default_rng(2)
    g = analyse(patch(rng, -1, -1, 1, 1, 2.0), (0, 0))
    edge = cells_where(g, lambda x, y: 1 - np.maximum(np.abs(x), np.abs(y)))   # m to the edge
    assert g.occupied[edge > 0].all()
    assert not g.safe[edge < ROBOT_RADIUS].any()
    assert g.safe[edge > ROBOT_RADIUS + g.resolution].all()
    loose = analyse(patch(rng, -1, -1, 1, 1, 2.0), (0, 0), GridConfig(edge_cliffs=False))
    assert loose.safe[edge > 0].all()


def test_a_box_is_an_obstacle_with_a_robot_radius_shadow():
    rng = np.random.default_rng(3)
    b = (0.4, -0.2, 0.8, 0.2)
    pts = np.vstack([patch(rng, -1.5, -1.5, 1.5, 1.5, 1.0), box(rng, *b, 0.2, 1.0)])
    g = analyse(pts, (-0.8, 0), bounds=(-1.5, -1.5, 1.5, 1.5), config=GridConfig(edge_cliffs=False))
    d = cells_where(g, lambda x, y: dist_to_rect(x, y, *b))
    inside = cells_where(g, lambda x, y: (x > b[0]) & (x < b[2]) & (y > b[1]) & (y < b[3]))
    assert g.obstacle[inside].all()
    assert not g.obstacle[d > g.resolution].any()
    assert g.shadow[d < ROBOT_RADIUS].all() and not g.safe[d < ROBOT_RADIUS].any()
    margin = ROBOT_RADIUS + g.config.safety_margin      # the shadow: the robot's radius plus the margin
    assert g.shadow[d < margin].all()
    free = (d > margin + 1.5 * g.resolution) & cells_where(g, lambda x, y: np.maximum(abs(x), abs(y)) < 1.3)
    assert g.safe[free].all() and g.reachable[free].all()
    assert (g.as_codes()[inside] == Cell.OBSTACLE).all()


def test_a_low_bump_is_not_an_obstacle_but_a_step_is():
    rng = np.random.default_rng(4)
    pts = np.vstack([patch(rng, -1, -1, 1, 1, 1.0),
                     patch(rng, 0.2, 0.2, 0.4, 0.4, 1.0, z=0.01),       # a mat: inside the floor band
                     patch(rng, -0.4, -0.4, -0.2, -0.2, 1.0, z=0.06)])  # a step up of 6 cm
    g = analyse(pts, (0, 0), GridConfig(edge_cliffs=False))
    mat = cells_where(g, lambda x, y: (x > 0.2) & (x < 0.4) & (y > 0.2) & (y < 0.4))
    step = cells_where(g, lambda x, y: (x > -0.4) & (x < -0.2) & (y > -0.4) & (y < -0.2))
    assert not g.obstacle[mat].any()
    assert g.obstacle[step].all()


def test_a_half_covered_cell_at_an_edge_is_skewed():
    rng = np.random.default_rng(5)
    res = 0.05
    pts = patch(rng, -0.5, -0.5, 0.5 + res / 2, 0.5, 12.0)      # the column [0.5, 0.55) half covered
    g = analyse(pts, (0, 0), bounds=(-0.6, -0.6, 0.6, 0.6), config=GridConfig(resolution=res))
    half = cells_where(g, lambda x, y: (x > 0.5) & (x < 0.55) & (np.abs(y) < 0.5))
    full = cells_where(g, lambda x, y: (np.abs(x) < 0.5) & (np.abs(y) < 0.5))
    assert g.occupied[half].all() and g.skewed[half].all()
    assert not g.skewed[full].any()
    assert not g.safe[half].any()


def test_a_few_points_off_centre_are_not_significant_skew():
    # Three points in one corner of a cell: off the centre, but three points cannot tell.
    pts = np.array([[0.01, 0.01, 0], [0.012, 0.015, 0], [0.015, 0.011, 0]])
    g = analyse(pts, (1, 1), bounds=(0, 0, 2, 2), config=GridConfig(occupied_per_cm2=0.1))
    assert g.occupied[0, 0] and not g.skewed[0, 0]


def test_sparse_ring_at_the_scans_edge_is_explore():
    rng = np.random.default_rng(6)
    pts = np.vstack([patch(rng, -1, -1, 1, 1, 2.0), patch(rng, -1.4, -1.4, 1.4, 1.4, 0.1)])
    g = analyse(pts, (0, 0))
    ring = cells_where(g, lambda x, y: (np.maximum(abs(x), abs(y)) > 1.0) & (np.maximum(abs(x), abs(y)) < 1.4))
    assert g.explore[~ring].sum() == 0
    scanned_ring = ring & g.scanned & ~g.occupied
    assert g.explore[scanned_ring].mean() > 0.95
    f = frontier(g)
    assert f is not None and g.reachable[f.target_cell]


@pytest.mark.parametrize("occluded", [False, True])
@pytest.mark.parametrize("edge_cliffs", [True, False])
def test_a_drop_and_a_robot_radius_before_it_are_not_safe(occluded, edge_cliffs):
    # The robot on a table top (x < 1); the floor 30 cm below seen from x = 1 on, or, when the
    # table's edge hides the floor right under it, from x = 1.4 on (unknown in between).
    rng = np.random.default_rng(7)
    lower = 1.4 if occluded else 1.0
    pts = np.vstack([patch(rng, -1, -1, 1, 1, 2.0), patch(rng, -1.4, -1.4, 1.0, 1.4, 0.1),
                     patch(rng, lower, -1.4, 2.0, 1.4, 1.0, z=-0.3)])
    g = analyse(pts, (0, 0), GridConfig(edge_cliffs=edge_cliffs))
    x = cells_where(g, lambda x, y: x)
    band = np.abs(cells_where(g, lambda x, y: y)) < 0.8
    lower_floor = (x > lower) & (x < 2.0) & band
    assert g.drop[lower_floor].all() and g.cliff[lower_floor].all()
    if occluded and not edge_cliffs:
        # The literal rule (only undecided space touching a drop) leaves the table's edge
        # "safe" when the floor below is hidden: the seed's bug, why edge_cliffs is on.
        assert g.safe[(x > 1 - ROBOT_RADIUS) & (x < 1) & band].any()
        return
    assert not g.safe[(x > 1 - ROBOT_RADIUS) & band].any()
    assert g.safe[(x < 1 - ROBOT_RADIUS - 1.5 * g.resolution) & (x > -0.8) & band].all()


def test_sparse_cells_next_to_a_drop_are_cliff_not_explore():
    # The seed's bridge: explore cells at the edge of a cliff (6.2.1, figure 77).
    rng = np.random.default_rng(8)
    pts = np.vstack([patch(rng, -1, -1, 1, 1, 2.0), patch(rng, -1.4, -1.4, 1.4, 1.4, 0.1),
                     patch(rng, 1.4, -1.4, 2.0, 1.4, 1.0, z=-0.3)])
    g = analyse(pts, (0, 0))
    edge = cells_where(g, lambda x, y: (x > 1.35) & (x < 1.4) & (np.abs(y) < 1.3))
    assert g.cliff[edge & g.scanned & ~g.occupied].all()
    assert not g.explore[edge].any() and not g.safe[edge].any()


def test_overhangs_above_the_clearance_are_ignored():
    rng = np.random.default_rng(9)
    pts = np.vstack([patch(rng, -1, -1, 1, 1, 1.0), patch(rng, 0.2, -0.5, 0.8, 0.5, 1.0, z=0.7)])  # a table top
    g = analyse(pts, (0, 0), GridConfig(edge_cliffs=False))
    assert not g.obstacle.any() and g.safe[cells_where(g, lambda x, y: np.maximum(abs(x), abs(y)) < 1)].all()


def test_the_dead_zone_and_earlier_positions_are_safe():
    # Nothing scanned under the robot (the scanner's blind disc) nor where it stood before.
    rng = np.random.default_rng(10)
    pts = patch(rng, -1.5, -1, 1.5, 1, 1.0)
    keep = (np.hypot(pts[:, 0], pts[:, 1]) > 0.15) & (np.hypot(pts[:, 0] - 0.8, pts[:, 1]) > 0.15)
    g = analyse(pts[keep], (0, 0), known_safe=[(0.8, 0.0)])
    for cx in (0.0, 0.8):
        c = g.cell_of((cx, 0.0))
        assert g.dead[tuple(c)] and g.safe[tuple(c)] and g.reachable[tuple(c)]
    assert g.robot_cell == tuple(g.cell_of((0.0, 0.0)))
    # Without the earlier position its blind disc is an unknown hole, not safe.
    g2 = analyse(pts[keep], (0, 0))
    assert not g2.safe[tuple(g2.cell_of((0.8, 0.0)))]


# --------------------------------------------------------------------------- attributes

@pytest.mark.parametrize("gap, reachable", [(0.2, False), (0.7, True)])
def test_reachable_excludes_a_pocket_behind_a_gap_narrower_than_the_robot(gap, reachable):
    rng = np.random.default_rng(11)
    # A wall at x = 0.5 from y = -1.5 to 1.5 with a gap of the given width around y = 0.
    wall = [box(rng, 0.5, -1.5, 0.55, -gap / 2, 0.3, 1.0), box(rng, 0.5, gap / 2, 0.55, 1.5, 0.3, 1.0)]
    pts = np.vstack([patch(rng, -1.5, -1.5, 1.5, 1.5, 1.0)] + wall)
    g = analyse(pts, (-0.8, 0), GridConfig(edge_cliffs=False), bounds=(-1.5, -1.5, 1.5, 1.5))
    pocket = tuple(g.cell_of((1.1, 0.8)))
    assert g.safe[pocket]
    assert g.reachable[pocket] == reachable
    codes = g.as_codes()
    assert codes[pocket] == (Cell.REACHABLE if reachable else Cell.SAFE)


def test_resolution_independence():
    # One scene at 2.5, 5 and 10 cm cells: floor, a box, a drop, a sparse fringe. The
    # thresholds suit the cloud's density at every cell size (>= 6 points in a 2.5 cm
    # fringe cell); shadows differ by half a cell (robot radius + half a cell).
    rng = np.random.default_rng(12)
    b = (0.4, -0.3, 0.7, 0.3)
    pts = np.vstack([patch(rng, -1.2, -1.2, 1.2, 1.2, 8.0),
                     patch(rng, -1.6, -1.6, 1.2, 1.6, 1.0),
                     patch(rng, 1.2, -1.6, 1.6, 1.6, 8.0, z=-0.3),
                     box(rng, *b, 0.2, 8.0)])
    grids = {res: analyse(pts, (-0.5, 0), GridConfig(resolution=res, occupied_per_cm2=2.0),
                          bounds=(-1.6, -1.6, 1.6, 1.6)) for res in (0.025, 0.05, 0.1)}
    coarse = grids[0.1]
    centres = coarse.centre_of(np.argwhere(np.ones(coarse.shape, bool)))
    codes = {res: g.as_codes()[tuple(g.cell_of(centres).T)] for res, g in grids.items()}
    # Interior of areas: the 10 cm cell and its 8 neighbours agree at 10 cm.
    c10 = coarse.as_codes()
    pad = np.pad(c10, 1, mode="edge")
    uniform = np.all([pad[1 + dr:1 + dr + c10.shape[0], 1 + dc:1 + dc + c10.shape[1]] == c10
                      for dr in (-1, 0, 1) for dc in (-1, 0, 1)], axis=0).ravel()
    for res in (0.025, 0.05):
        same = codes[res] == codes[0.1]
        assert same[uniform].mean() > 0.98, (res, same[uniform].mean())
    probes = {(-0.5, 0.0): Cell.REACHABLE, (-1.0, 1.0): Cell.REACHABLE, (0.55, 0.0): Cell.OBSTACLE,
              (0.3, 0.0): Cell.SHADOW, (0.55, 0.4): Cell.SHADOW, (0.0, 0.7): Cell.REACHABLE,
              (1.4, 0.0): Cell.CLIFF, (1.1, 0.9): Cell.SHADOW, (-1.4, 0.0): Cell.EXPLORE,
              (-1.4, -1.4): Cell.EXPLORE}
    for res, g in grids.items():
        got = {p: Cell(int(g.as_codes()[tuple(g.cell_of(p))])) for p in probes}
        assert got == probes, res


# --------------------------------------------------------------------------- output

def test_codes_rgb_and_png():
    rng = np.random.default_rng(13)
    pts = np.vstack([patch(rng, -1, -1, 1, 1, 1.0), patch(rng, -1.4, -1.4, 1.4, 1.4, 0.1),
                     box(rng, 0.4, -0.2, 0.6, 0.2, 0.2, 1.0)])
    g = analyse(pts, (-0.5, 0))
    codes = g.as_codes()
    assert codes.dtype == np.uint8 and codes.shape == g.shape
    assert set(np.unique(codes)) <= {int(c) for c in Cell}
    assert codes[g.robot_cell] == Cell.REACHABLE
    route = np.array([[-0.5, 0.0], [-0.5, 0.5]])
    rgb = g.to_rgb(route=route, target=(-0.5, 0.5))
    assert rgb.shape == g.shape + (3,) and rgb.dtype == np.uint8
    data = g.to_png(route=route, target=(-0.5, 0.5), scale=3)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert (h, w) == (3 * g.shape[0], 3 * g.shape[1])
    idat = data[33 + 8:-12 - 4]                                  # one IDAT chunk's body
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 1 + 3 * w)
    img = raw[:, 1:].reshape(h, w, 3)
    assert (img[::3, ::3] == rgb[::-1]).all()                    # north up


def test_cell_helpers_round_trip():
    g = analyse(np.zeros((0, 3)), (0.3, -0.2), bounds=(-1, -1, 1, 1))
    cells = np.array([[0, 0], [3, 7], [39, 39]])
    assert (g.cell_of(g.centre_of(cells)) == cells).all()
    assert g.inside(cells).all() and not g.inside(np.array([-1, 0])) and not g.inside(np.array([0, 40]))
    assert g.extent == (-1.0, -1.0, 1.0, 1.0)
    assert g.reachable.sum() == g.dead.sum() > 0                 # an empty cloud: only the dead zone


# --------------------------------------------------------------------------- a turntable scan

def test_turntable_room_route_keeps_clear_of_the_boxes():
    pts = turntable_room()
    g = analyse(pts, (1.2, 1.0))
    f = frontier(g)
    assert f is not None
    route = plan(g, f.target, (1.2, 1.0))
    assert g.reachable[tuple(route.cells.T)].all() and not g.shadow[tuple(route.cells.T)].any()
    tall = pts[pts[:, 2] > 0.05, :2]
    clearance = np.sqrt(((route.xy[:, None] - tall[None]) ** 2).sum(-1)).min()
    assert clearance > ROBOT_RADIUS


def test_exploration_of_a_room_finishes():
    """The seed's loop (5.1): scan, join, analyse, frontier, drive; until no frontier is left."""
    room = (6.0, 4.0)
    boxes = [(2.2, 0.3, 2.6, 0.8, 0.2), (0.3, 1.7, 0.9, 2.1, 0.15), (2.8, 1.6, 3.3, 2.0, 0.25),
             (4.5, 2.5, 5.0, 3.5, 0.3)]
    robot, world, stood = np.array([0.6, 0.5]), np.zeros((0, 3)), []
    for k in range(30):
        world = np.vstack([world, turntable_room(20_000, tuple(robot), room, boxes, r_max=1.8, seed=k)])
        g = analyse(world, robot, GridConfig(safety_margin=0.0), bounds=(0, 0) + room,
                    known_safe=np.reshape(stood, (-1, 2)))
        f = frontier(g)
        if f is None:
            break
        route = plan(g, f.target, robot)
        assert np.allclose(route.xy[-1], f.target)
        stood.append(robot)
        robot = f.target
    assert f is None and 3 < k < 30
    free = room[0] * room[1] - sum((x1 - x0) * (y1 - y0) for x0, y0, x1, y1, _ in boxes)
    # What is left unreachable: shadows along walls and boxes (a robot radius and a half cell).
    assert g.reachable.sum() * g.resolution ** 2 > 0.7 * free


def test_bad_input():
    pts = np.array([[0.0, 0.0, 0.0], [np.nan, 1.0, 0.0], [0.5, 0.5, np.inf]])
    g = analyse(pts, (0, 0))
    assert g.count.sum() == 1
    with pytest.raises(ValueError):
        analyse(np.array([[0.0, 0.0, 0.0], [5000.0, 5000.0, 0.0]]), (0, 0))  # a stray far point
    with pytest.raises(ValueError):
        analyse(pts, (0, 0), bounds=(1, 1, 0, 2))
    with pytest.raises(ValueError):
        GridConfig(resolution=0.05, unknown_field=1)
