"""Frontier, A* and world planning (graph/planning.py)."""

import math

import numpy as np
import pytest

from maps.planning import PlanError, astar, cost_to_go, dijkstra, frontier, grid_graph, octile, plan
from maps.traversability import GridConfig, TraversabilityGrid, analyse
from tests.test_traversability import box, patch

SQRT2 = math.sqrt(2)


def check_path(passable, path, start, goal):
    """Start to goal through passable cells by 8-neighbour steps that cut no corner; the
    reported cost is the steps' cost."""
    cells = path.cells
    assert tuple(cells[0]) == tuple(start) and tuple(cells[-1]) == tuple(goal)
    h, w = passable.shape
    assert ((cells >= 0) & (cells < (h, w))).all()
    assert passable[cells[:, 0], cells[:, 1]].all()
    step = np.diff(cells, axis=0)
    assert (np.abs(step).max(1) == 1).all() if len(step) else True
    diag = (np.abs(step) == 1).all(1)
    a, s = cells[:-1][diag], step[diag]
    assert passable[a[:, 0] + s[:, 0], a[:, 1]].all() and passable[a[:, 0], a[:, 1] + s[:, 1]].all()
    assert math.isclose(path.cost, diag.sum() * SQRT2 + (~diag).sum(), abs_tol=1e-9)


# --------------------------------------------------------------------------- A*

def test_astar_equals_dijkstra_on_1000_random_grids():
    rng = np.random.default_rng(0)
    found = none = 0
    for k in range(1000):
        h, w = rng.integers(1, 32, 2)
        passable = rng.random((h, w)) > rng.uniform(0, 0.6)
        start, goal = tuple(rng.integers(0, (h, w))), tuple(rng.integers(0, (h, w)))
        if k % 3 == 0:                     # mostly with passable ends, to exercise the search
            passable[start] = passable[goal] = True
        a, d = astar(passable, start, goal), dijkstra(passable, start, goal)
        assert (a is None) == (d is None), (k, start, goal)
        if a is None:
            none += 1
            continue
        found += 1
        assert abs(a.cost - d.cost) <= 1e-9, (k, a.cost, d.cost)
        check_path(passable, a, start, goal)
        check_path(passable, d, start, goal)
    assert found > 300 and none > 100


def test_octile_is_admissible_and_consistent():
    rng = np.random.default_rng(1)
    for _ in range(100):
        h, w = rng.integers(2, 40, 2)
        passable = rng.random((h, w)) > rng.uniform(0, 0.5)
        goal = tuple(rng.integers(0, (h, w)))
        passable[goal] = True
        true = cost_to_go(passable, goal)
        est = octile(np.argwhere(np.ones((h, w), bool)), goal).reshape(h, w)
        finite = np.isfinite(true)
        assert (est[finite] <= true[finite] + 1e-9).all()
        # consistency: across every move, h drops by at most the move's cost
        g = grid_graph(passable)
        flat = est.ravel()
        assert (flat[g.row] <= g.data + flat[g.col] + 1e-12).all()
    assert octile(np.array([0, 0]), (3, 5)) == pytest.approx(2 + 3 * SQRT2)


def test_astar_does_not_cut_corners():
    passable = np.array([[1, 0], [0, 1]], bool)
    assert astar(passable, (0, 0), (1, 1)) is None and dijkstra(passable, (0, 0), (1, 1)) is None
    passable = np.array([[1, 1], [0, 1]], bool)
    p = astar(passable, (0, 0), (1, 1))
    assert p.cost == 2.0 and len(p.cells) == 3


def test_astar_open_grid_and_trivial_cases():
    p = astar(np.ones((50, 80), bool), (0, 0), (49, 79))
    assert p.cost == pytest.approx(30 + 49 * SQRT2)
    assert astar(np.ones((3, 3), bool), (1, 1), (1, 1)).cost == 0.0
    blocked = np.ones((3, 3), bool)
    blocked[2, 2] = False
    assert astar(blocked, (0, 0), (2, 2)) is None and astar(blocked, (2, 2), (0, 0)) is None
    with pytest.raises(ValueError):
        astar(blocked, (0, 0), (3, 0))


def test_astar_is_optimal_on_the_seeds_test_grid():
    # Figure 70: all safe but a diagonal band 30 < u + v < 40 with u > 10; the seed's
    # route was visibly sub-optimal (figure 71).
    n = 64
    u, v = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    passable = ~((30 < u + v) & (u + v < 40) & (u > 10))
    a, d = astar(passable, (1, 1), (n - 2, n - 2)), dijkstra(passable, (1, 1), (n - 2, n - 2))
    assert a.cost == pytest.approx(d.cost, abs=1e-9)
    check_path(passable, a, (1, 1), (n - 2, n - 2))


# --------------------------------------------------------------------------- frontier

def grid_of(reachable, explore, res=0.05):
    """A TraversabilityGrid with only the layers frontier reads set."""
    reachable, explore = np.asarray(reachable, bool), np.asarray(explore, bool)
    z = np.zeros_like(reachable)
    return TraversabilityGrid(origin=(0.0, 0.0), resolution=res, robot_cell=None, config=GridConfig(),
                              count=np.zeros(reachable.shape, int), scanned=explore | reachable,
                              occupied=reachable, obstacle=z, skewed=z, floor=reachable, drop=z, cliff=z,
                              shadow=z, dead=z, safe=reachable, reachable=reachable, explore=explore)


def test_frontier_picks_the_largest_clump_touching_the_reachable_region():
    h, w = 40, 40
    reach = np.zeros((h, w), bool)
    reach[5:20, 5:20] = True
    explore = np.zeros((h, w), bool)
    explore[20, 5:10] = True                  # 5 cells, touching
    explore[5:17, 20] = True                  # 12 cells, touching
    explore[26:28, 26:28] = True              # 4 cells, 6 cells off the corner: beyond a robot radius + 1
    explore[30:40, 30:40] = True              # 100 cells, not touching
    f = frontier(grid_of(reach, explore))
    assert f.cells.shape == (12, 2) and (f.cells[:, 1] == 20).all()
    assert f.area == pytest.approx(12 * 0.05 ** 2)
    assert f.clumps == 2
    # The target is the reachable cell nearest to the clump's centroid (brute force).
    g = grid_of(reach, explore)
    cells = np.argwhere(reach)
    best = cells[np.argmin(np.linalg.norm(g.centre_of(cells) - f.centroid, axis=1))]
    assert f.target_cell == tuple(best) and reach[f.target_cell]
    assert np.allclose(f.target, g.centre_of(best))


def test_frontier_counts_clumps_within_a_robot_radius():
    # the shadow ring keeps the robot a radius (3 cells at 5 cm) from unknown space: a
    # frontier beyond it is still reachable enough to look at from the ring's inside
    reach = np.zeros((30, 30), bool)
    reach[:10, :10] = True
    explore = np.zeros((30, 30), bool)
    explore[13:16, :5] = True                 # 3 rows of shadow between: counts
    explore[20:23, :5] = True                 # 10 rows away: does not
    f = frontier(grid_of(reach, explore))
    assert f is not None and f.clumps == 1 and (f.cells[:, 0] < 16).all()


def test_frontier_diagonal_contact_counts():
    reach = np.zeros((10, 10), bool)
    reach[:5, :5] = True
    explore = np.zeros((10, 10), bool)
    explore[5:8, 5:8] = True                  # touches (4, 4) diagonally only
    f = frontier(grid_of(reach, explore))
    assert f is not None and f.cells.shape == (9, 2) and f.target_cell == (4, 4)


def test_frontier_none_when_nothing_is_left():
    reach = np.zeros((20, 20), bool)
    reach[:10] = True
    explore = np.zeros((20, 20), bool)
    assert frontier(grid_of(reach, explore)) is None                      # explored
    explore[15:, 15:] = True
    assert frontier(grid_of(reach, explore)) is None                      # out of reach
    explore[10, 0] = True                                                 # 1 cell: below min area
    assert frontier(grid_of(reach, explore)) is None
    assert frontier(grid_of(reach, explore), GridConfig(min_frontier_area=0)) is not None
    assert frontier(grid_of(np.zeros((20, 20), bool), explore)) is None   # robot nowhere


# --------------------------------------------------------------------------- plan

@pytest.fixture(scope="module")
def room():
    """Floor with a box and a wall with a gap too narrow for the robot; a sparse fringe."""
    rng = np.random.default_rng(3)
    pts = np.vstack([patch(rng, -1.5, -1.5, 1.5, 1.5, 1.0), patch(rng, -1.9, -1.9, 1.9, 1.9, 0.1),
                     box(rng, -0.4, -0.2, 0.0, 0.6, 0.2, 1.0),
                     box(rng, 0.8, -1.9, 0.85, -0.1, 0.3, 1.0), box(rng, 0.8, 0.1, 0.85, 1.9, 0.3, 1.0)])
    return analyse(pts, (-1.0, 0.0))


def test_plan_goes_around_the_box(room):
    r = plan(room, (0.4, 0.2), (-1.0, 0.0))
    assert r.xy.shape == (len(r.cells), 2)
    assert tuple(r.cells[0]) == room.robot_cell and tuple(r.cells[-1]) == tuple(room.cell_of((0.4, 0.2)))
    assert room.reachable[tuple(r.cells.T)].all() and not room.shadow[tuple(r.cells.T)].any()
    check_path(room.reachable, dijkstra(room.reachable, r.cells[0], r.cells[-1]), r.cells[0], r.cells[-1])
    assert r.length == pytest.approx(dijkstra(room.reachable, r.cells[0], r.cells[-1]).cost * room.resolution)
    assert r.length > 1.4                      # the straight line crosses the box


@pytest.mark.parametrize("goal, robot, reason", [
    ((5.0, 0.0), (-1.0, 0.0), "goal_outside"),
    ((-0.2, 0.2), (-1.0, 0.0), "goal_not_reachable"),     # in the box
    ((1.2, 0.0), (-1.0, 0.0), "goal_not_reachable"),      # safe, behind the narrow gap
    ((-1.0, 0.0), (-0.2, 0.2), "start_not_safe"),         # the robot in the box
    ((-1.0, 0.0), (1.2, 0.0), "start_not_safe"),          # safe, but not the analysed region
    ((-1.0, 0.0), (9.0, 9.0), "start_outside"),
])
def test_plan_refuses_with_a_reason(room, goal, robot, reason):
    with pytest.raises(PlanError) as e:
        plan(room, goal, robot)
    assert e.value.reason == reason and isinstance(e.value, ValueError)
    if goal == (1.2, 0.0):
        assert room.safe[tuple(room.cell_of(goal))]


def test_plan_to_the_frontier(room):
    f = frontier(room)
    assert f is not None
    r = plan(room, f.target, (-1.0, 0.0))
    assert np.allclose(r.xy[-1], f.target)
