"""Where to go next and how to get there on a TraversabilityGrid (Project 88, 5.4.3, 5.5).

``frontier`` picks the largest clump of explore cells touching the reachable region and
the reachable cell nearest to its centroid. ``astar`` is an optimal 8-connected A* (the
seed's was not, 6.1.4): straight steps cost 1, diagonal sqrt(2) (cells; metres = x
resolution), octile heuristic (admissible and consistent for these costs), closed set.

Corners: a diagonal step needs both orthogonal cells it passes between to be passable.
Cutting a corner would sweep the robot's disc over the blocked cell's corner, and it keeps
the moves' connectivity equal to 4-connectivity, which is how ``analyse`` labels the
reachable region. ``dijkstra`` is the reference: the same graph built vectorized and
solved by scipy.sparse.csgraph (C), sharing no code with ``astar``.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra as _csgraph_dijkstra

from maps.traversability import GridConfig, TraversabilityGrid, discs, shadows
from proto.errors import BadInput

SQRT2 = math.sqrt(2.0)
_RING8 = np.ones((3, 3), bool)
_RING4 = ndimage.generate_binary_structure(2, 1)


@dataclass(frozen=True)
class Frontier:
    cells: np.ndarray        # (M, 2) int (row, col) of the clump
    area: float              # m^2
    centroid: np.ndarray     # world xy of the clump's centroid
    target_cell: tuple[int, int]
    target: np.ndarray       # world xy of the reachable cell nearest to the centroid
    clumps: int              # clumps touching the reachable region (any size)


def frontier(grid: TraversabilityGrid, config: GridConfig | None = None, visited=None) -> Frontier | None:
    """The next place to scan from, or None: exploration is finished (no explore clump of
    at least ``min_frontier_area`` touches a reachable cell).

    visited: (M, 2) world xy the robot has scanned from. Explore cells within
    ``seen_radius`` of one are left out: still unknown after a scan from that close, they
    cannot be seen from where the robot can go (the floor beyond a drop, behind a bin).
    """
    config = config or grid.config
    explore = grid.explore
    if visited is not None and len(visited):
        near_scan = discs(grid.origin, grid.shape, grid.resolution, np.asarray(visited, float).reshape(-1, 2),
                          config.seen_radius)
        explore = explore & ~near_scan
    if not grid.reachable.any() or not explore.any():
        return None
    labels, k = ndimage.label(explore, _RING8)
    # within a robot radius (the shadow ring) and a cell of where the robot can go
    near = ndimage.binary_dilation(shadows(grid.reachable, config), _RING8)
    touch = np.unique(labels[near & explore])
    touch = touch[touch > 0]
    if not touch.size:
        return None
    labels, k = _cut_long_clumps(labels, touch, grid, config)
    touch = np.unique(labels[near & explore])
    touch = touch[touch > 0]
    sizes = np.bincount(labels.ravel(), minlength=k + 1)
    best = int(touch[np.argmax(sizes[touch])])          # ties: the lowest label
    area = float(sizes[best]) * grid.resolution ** 2
    if area < config.min_frontier_area:
        return None
    cells = np.argwhere(labels == best)
    centroid = grid.centre_of(cells.mean(0))
    reach = np.argwhere(grid.reachable & grid.safe)       # a target the robot can stand on
    d2 = ((grid.centre_of(reach) - centroid) ** 2).sum(1)
    t = reach[int(np.argmin(d2))]
    return Frontier(cells=cells, area=area, centroid=centroid, target_cell=(int(t[0]), int(t[1])),
                    target=grid.centre_of(t), clumps=int(touch.size))


def _cut_long_clumps(labels: np.ndarray, clumps: np.ndarray, grid: TraversabilityGrid, config: GridConfig):
    """Clumps longer than ``frontier_piece`` cut into pieces about that long (k-means on
    their cells, deterministic): the seed's "largest clump, its centroid" then points at a
    stretch of unknown, not at the middle of a ring of it."""
    out = labels.copy()
    k = int(labels.max())
    piece = config.frontier_piece / grid.resolution
    for c in clumps:
        cells = np.argwhere(labels == c).astype(float)
        extent = float(np.ptp(cells, axis=0).max()) if len(cells) else 0.0
        n = int(min(len(cells), np.ceil(len(cells) / max(piece, 1.0)))) if extent > piece else 1
        if n <= 1:
            continue
        # farthest-point seeds, then a few Lloyd steps (vectorized over cells and centres)
        centres = [cells[0]]
        for _ in range(n - 1):
            d = np.min(((cells[:, None] - np.array(centres)[None]) ** 2).sum(-1), axis=1)
            centres.append(cells[int(np.argmax(d))])
        centres = np.array(centres)
        for _ in range(8):
            assign = np.argmin(((cells[:, None] - centres[None]) ** 2).sum(-1), axis=1)
            centres = np.array([cells[assign == j].mean(0) if (assign == j).any() else centres[j]
                                for j in range(n)])
        rc = cells.astype(int)
        new = np.where(assign == 0, c, k + assign)
        out[rc[:, 0], rc[:, 1]] = new
        k += n - 1
    return out, k


# --------------------------------------------------------------------------- search

@dataclass(frozen=True)
class Path:
    cells: np.ndarray        # (K, 2) int (row, col), start first, goal last
    cost: float              # in cells: straight 1, diagonal sqrt(2)
    expanded: int = 0        # nodes closed (A* only)


def octile(cells, goal) -> np.ndarray:
    """The octile distance (cells) to goal: the exact cost on an empty 8-connected grid,
    so never above the true cost with obstacles (admissible), and it changes by at most
    a step's cost per step (consistent)."""
    rc = np.asarray(cells, float)
    d = np.abs(rc - np.asarray(goal, float))
    lo, hi = np.minimum(d[..., 0], d[..., 1]), np.maximum(d[..., 0], d[..., 1])
    return hi + (SQRT2 - 1.0) * lo


def _endpoints(passable, start, goal):
    """(passable as bool, start, goal as int tuples); passable None when an end is blocked."""
    passable = np.asarray(passable, bool)
    start, goal = (int(start[0]), int(start[1])), (int(goal[0]), int(goal[1]))
    _check(passable, start, goal)
    if not (passable[start] and passable[goal]):
        return None, start, goal
    return passable, start, goal


def _check(passable: np.ndarray, *cells) -> None:
    h, w = passable.shape
    for r, c in cells:
        if not (0 <= r < h and 0 <= c < w):
            raise ValueError(f"cell {(r, c)} outside the {h} x {w} grid")


def astar(passable, start, goal) -> Path | None:
    """Optimal 8-connected path over passable cells, or None (no path, or the start or
    goal cell not passable).

    The queue holds flat indices of a grid padded by one impassable cell, so the inner
    loop needs no bounds checks; g, parents and passability are Python lists, as
    indexing them in a Python loop is several times faster than indexing numpy arrays.
    Ties in f are broken towards the smaller h (deeper nodes): fewer expansions on open
    floor, still optimal.
    """
    passable, start, goal = _endpoints(passable, start, goal)
    if passable is None:
        return None
    h, w = passable.shape
    # Corner-free 8-moves connect exactly the 4-connected cells: one label answers "no
    # path" without exhausting the start's region in Python.
    labels, _ = ndimage.label(passable, _RING4)
    if labels[start] != labels[goal]:
        return None
    W = w + 2
    pad = np.zeros((h + 2, W), bool)
    pad[1:-1, 1:-1] = passable
    s, t = (start[0] + 1) * W + start[1] + 1, (goal[0] + 1) * W + goal[1] + 1
    dr = np.abs(np.arange(h + 2) - (goal[0] + 1))[:, None]
    dc = np.abs(np.arange(W) - (goal[1] + 1))[None, :]
    hh = (np.maximum(dr, dc) + (SQRT2 - 1.0) * np.minimum(dr, dc)).ravel().tolist()   # octile
    ok = pad.ravel().tolist()                  # passable
    free = ok[:]                               # passable and not closed
    straight = (-W, W, -1, 1)
    diagonal = ((-W - 1, -W, -1), (-W + 1, -W, 1), (W - 1, W, -1), (W + 1, W, 1))  # (step, sides)
    g = [math.inf] * pad.size
    parent = [-1] * pad.size
    g[s] = 0.0
    heap = [(hh[s], hh[s], s)]
    pop, push = heapq.heappop, heapq.heappush
    expanded = 0
    while heap:
        _, _, i = pop(heap)
        if not free[i]:
            continue                           # a stale entry of a closed node
        if i == t:
            break
        free[i] = False
        expanded += 1
        gi = g[i]
        ng = gi + 1.0
        for d in straight:
            j = i + d
            if free[j] and ng < g[j]:
                g[j] = ng
                parent[j] = i
                push(heap, (ng + hh[j], hh[j], j))
        ng = gi + SQRT2
        for d, a, b in diagonal:
            j = i + d
            if free[j] and ok[i + a] and ok[i + b] and ng < g[j]:
                g[j] = ng
                parent[j] = i
                push(heap, (ng + hh[j], hh[j], j))
    else:
        return None
    cells = [t]
    while cells[-1] != s:
        cells.append(parent[cells[-1]])
    flat = np.array(cells[::-1])
    return Path(cells=np.stack([flat // W - 1, flat % W - 1], 1), cost=float(g[t]), expanded=expanded)


def grid_graph(passable) -> coo_matrix:
    """The moves of ``astar`` as a symmetric sparse graph over flat cell indices."""
    passable = np.asarray(passable, bool)
    h, w = passable.shape
    idx = np.arange(h * w).reshape(h, w)
    src, dst, cost = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):          # one direction per edge
        r0, r1 = max(0, -dr), h - max(0, dr)
        c0, c1 = max(0, -dc), w - max(0, dc)
        a = (slice(r0, r1), slice(c0, c1))
        b = (slice(r0 + dr, r1 + dr), slice(c0 + dc, c1 + dc))
        ok = passable[a] & passable[b]
        if dr and dc:                                         # no corner cutting
            ok &= passable[r0 + dr:r1 + dr, c0:c1] & passable[r0:r1, c0 + dc:c1 + dc]
        src.append(idx[a][ok])
        dst.append(idx[b][ok])
        cost.append(np.full(int(ok.sum()), SQRT2 if dr and dc else 1.0))
    src, dst, cost = np.concatenate(src), np.concatenate(dst), np.concatenate(cost)
    return coo_matrix((np.r_[cost, cost], (np.r_[src, dst], np.r_[dst, src])), shape=(h * w, h * w))


def cost_to_go(passable, goal) -> np.ndarray:
    """(H, W) exact path cost from every cell to goal (inf where none)."""
    passable = np.asarray(passable, bool)
    _check(passable, goal)
    if not passable[tuple(goal)]:
        return np.full(passable.shape, np.inf)
    d = _csgraph_dijkstra(grid_graph(passable).tocsr(), indices=goal[0] * passable.shape[1] + goal[1])
    return d.reshape(passable.shape)


def dijkstra(passable, start, goal) -> Path | None:
    """Reference shortest path (scipy.sparse.csgraph), same moves and costs as ``astar``."""
    passable, start, goal = _endpoints(passable, start, goal)
    if passable is None:
        return None
    h, w = passable.shape
    s, t = start[0] * w + start[1], goal[0] * w + goal[1]
    dist, pred = _csgraph_dijkstra(grid_graph(passable).tocsr(), indices=s, return_predecessors=True)
    if not np.isfinite(dist[t]):
        return None
    cells = [t]
    while cells[-1] != s:
        cells.append(int(pred[cells[-1]]))
    flat = np.array(cells[::-1])
    return Path(cells=np.stack([flat // w, flat % w], 1), cost=float(dist[t]))


# --------------------------------------------------------------------------- world

Reason = Literal["goal_outside", "start_outside", "start_not_safe", "goal_not_reachable"]


class PlanError(BadInput, ValueError):
    """A route that cannot be planned; ``reason`` says why (a BadInput of the one hierarchy)."""

    def __init__(self, reason: Reason, message: str):
        super().__init__(f"{reason}: {message}")
        self.reason = reason


@dataclass(frozen=True)
class Route:
    xy: np.ndarray           # (K, 2) world metres, cell centres, start cell first
    cells: np.ndarray        # (K, 2) int (row, col)
    length: float            # metres


def plan(grid: TraversabilityGrid, goal_xy, robot_xy) -> Route:
    """A* from the robot to goal over reachable cells only (never unknown or cliff, and no
    shadow but the robot's way out of the spot it stands in; see analyse).

    Raises PlanError when the goal is outside the grid or not reachable, or the robot
    is outside it or not on a reachable cell (e.g. a grid analysed from elsewhere).
    """
    passable = grid.reachable      # safe cells, and the robot's way out of a spot it stands in
    start, goal = grid.cell_of(robot_xy), grid.cell_of(goal_xy)
    if not grid.inside(goal):
        raise PlanError("goal_outside", f"goal {tuple(np.round(goal_xy, 3))} is outside the grid {grid.extent}")
    if not grid.inside(start):
        raise PlanError("start_outside", f"robot {tuple(np.round(robot_xy, 3))} is outside the grid {grid.extent}")
    start, goal = (int(start[0]), int(start[1])), (int(goal[0]), int(goal[1]))
    if not passable[start]:
        why = "not safe" if not grid.safe[start] else "safe but not in the grid's reachable region"
        raise PlanError("start_not_safe", f"robot cell {start} is {why}")
    if not passable[goal]:
        raise PlanError("goal_not_reachable", f"goal cell {goal} is not a reachable cell")
    path = astar(passable, start, goal)
    if path is None:
        raise PlanError("goal_not_reachable", f"no path from {start} to {goal}")
    return Route(xy=grid.centre_of(path.cells), cells=path.cells, length=path.cost * grid.resolution)
