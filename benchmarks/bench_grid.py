"""Traversability grid, frontier and A* (graph/traversability.py, graph/planning.py) against
the Project 88 seed's figures (6.1.3: 1.6 s + 0.5 s to grid and analyse 40,000 points over
10 m^2 at 5 cm, 2.9 s for the target finder; its A* was sub-optimal).

    .venv/bin/python benchmarks/bench_grid.py [--repeats 30] [--random 1000] [--png out.png] [--markdown]

Cases:

* analyse: one turntable scan (tests.test_traversability.turntable_room: 40,000 points in
  a 4 x 2.5 m room with three boxes, density falling as 1/range, 2 mm noise) at 5 cm;
* frontier: on that grid;
* plan: A* in world coordinates from the robot to the frontier's target;
* A* 200 x 200: start and goal in opposite corners, (a) 40 random boxes, (b) the same
  with three walls leaving gaps at alternate ends (a serpentine: the octile heuristic
  points the wrong way, so A* closes most of the grid: a worst case), (c) no path (the
  goal walled in: the search exhausts the start's region). Beside it the reference
  Dijkstra (scipy.sparse.csgraph, C) including building its graph;
* random grids: A* against Dijkstra on --random grids (1 to 31 cells a side, random
  obstacle density); the count whose costs agree to 1e-9 and whose paths stay on
  passable cells without cutting corners.

Median and p90 over --repeats runs, single process. Timings are of a machine shared with
other jobs (2 cores): read them as an order of magnitude; the seed's column is its report's
figure on its own hardware and its own cloud, not a run here.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.report import print_table  # noqa: E402
from maps.planning import astar, dijkstra, frontier, plan  # noqa: E402
from maps.traversability import GridConfig, analyse  # noqa: E402
from tests.test_traversability import turntable_room  # noqa: E402

ROBOT = (1.2, 1.0)


def timed(fn, repeats: int):
    """(median ms, p90 ms, last result)."""
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    ms = np.array(times) * 1e3
    return float(np.median(ms)), float(np.percentile(ms, 90)), out


def astar_grid(kind: str, n: int = 200, seed: int = 0) -> np.ndarray:
    """Passable (n, n): random boxes, plus serpentine walls, or with the goal walled in."""
    rng = np.random.default_rng(seed)
    passable = np.ones((n, n), bool)
    for _ in range(40):
        r, c = rng.integers(5, n - 5, 2)
        h, w = rng.integers(3, 16, 2)
        passable[r:r + h, c:c + w] = False
    if kind == "serpentine":
        q = n // 4
        passable[q, :n - 30] = passable[2 * q, 30:] = passable[3 * q, :n - 30] = False
    passable[:5, :5] = passable[-5:, -5:] = True
    if kind == "no path":
        passable[-8, -8:] = passable[-8:, -8] = False
    return passable


def path_ok(passable: np.ndarray, cells: np.ndarray) -> bool:
    if not passable[cells[:, 0], cells[:, 1]].all():
        return False
    step = np.diff(cells, axis=0)
    if len(step) and np.abs(step).max() > 1:
        return False
    diag = (np.abs(step) == 1).all(1)
    a, s = cells[:-1][diag], step[diag]
    return bool(passable[a[:, 0] + s[:, 0], a[:, 1]].all() and passable[a[:, 0], a[:, 1] + s[:, 1]].all())


def random_check(count: int, seed: int = 0) -> tuple[int, int, int]:
    """(agreeing, of which with a path, grids)."""
    rng = np.random.default_rng(seed)
    agree = paths = 0
    for _ in range(count):
        h, w = rng.integers(1, 32, 2)
        passable = rng.random((h, w)) > rng.uniform(0, 0.6)
        start, goal = tuple(rng.integers(0, (h, w))), tuple(rng.integers(0, (h, w)))
        passable[start] = passable[goal] = True
        a, d = astar(passable, start, goal), dijkstra(passable, start, goal)
        if a is None or d is None:
            agree += a is None and d is None
            continue
        paths += 1
        agree += abs(a.cost - d.cost) <= 1e-9 and path_ok(passable, a.cells)
    return agree, paths, count


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--random", type=int, default=1000, help="random grids for the A* vs Dijkstra check")
    ap.add_argument("--resolution", type=float, default=0.05)
    ap.add_argument("--png", type=Path, help="write the room's grid with route and target")
    ap.add_argument("--markdown", action="store_true", help="print the summary as a markdown table")
    args = ap.parse_args()

    config = GridConfig(resolution=args.resolution)
    points = turntable_room()
    rows = []
    med, p90, grid = timed(lambda: analyse(points, ROBOT, config), args.repeats)
    rows.append(["analyse", f"{len(points):,} points, {grid.shape[0]} x {grid.shape[1]} cells",
                 f"{med:.1f}", f"{p90:.1f}", "<= 50", "2100"])
    med, p90, front = timed(lambda: frontier(grid), args.repeats)
    rows.append(["frontier", f"{front.clumps} clumps, largest {front.area:.2f} m^2", f"{med:.2f}", f"{p90:.2f}",
                 "<= 20", "2900"])
    med, p90, route = timed(lambda: plan(grid, front.target, ROBOT), args.repeats)
    rows.append(["plan (room)", f"{len(route.xy)} cells, {route.length:.2f} m", f"{med:.2f}", f"{p90:.2f}", "", ""])
    n = 200
    for kind in ("boxes", "serpentine", "no path"):
        passable = astar_grid(kind, n)
        med, p90, path = timed(lambda: astar(passable, (0, 0), (n - 1, n - 1)), args.repeats)
        dmed, dp90, ref = timed(lambda: dijkstra(passable, (0, 0), (n - 1, n - 1)), args.repeats)
        if (path is None) != (ref is None) or (path is not None and abs(path.cost - ref.cost) > 1e-9):
            raise SystemExit(f"A* and Dijkstra disagree on {kind}")
        what = (f"cost {path.cost:.1f}, {path.expanded:,} closed of {passable.sum():,}" if path is not None
                else f"no path, {passable.sum():,} passable")
        rows.append([f"A* {n}x{n} {kind}", what, f"{med:.1f}", f"{p90:.1f}", "<= 20", ""])
        rows.append([f"Dijkstra (csgraph) {kind}", "reference", f"{dmed:.1f}", f"{dp90:.1f}", "", ""])
    agree, paths, count = random_check(args.random)
    rows.append(["A* = Dijkstra, random grids", f"{agree}/{count} agree ({paths} with a path)", "", "", "all", ""])

    print_table(["case", "what", "median ms", "p90 ms", "target ms", "seed ms"], rows, args.markdown)
    if args.png:
        grid.to_png(args.png, route=route.xy, target=front.target, scale=6)
        print(f"\nwrote {args.png}")


if __name__ == "__main__":
    main()
