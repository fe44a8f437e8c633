"""The seed's exploration loop (its figure 8) in simulation, driven through the service only.

    .venv/bin/python benchmarks/bench_explore.py [--seeds 0 1 2] [--steps 180] [--max-scans 60]
        [--png docs/explore_grid.png] [--markdown]

A simulated Project 88 robot (tests/explore_sim.py) in the rendered flat of
tests/render_tri.py (two rooms, a desk with books, cables, a bridge, a mirror, a black
shiny mat, a stairwell) scans with its turntable (stripes rendered at its true pose),
asks zenloc/<robot>/explore where to go, follows the path it returns on dead reckoning
with slipping wheels for at most --max-leg metres (the seed's robot hopped 30 cm), and
repeats until the service says no frontier is left. Reported
per run: scans, whether it finished, the share of the truly free floor (reachable from
the start for a 0.15 m robot) the final grid calls reachable, grid cells called
reachable where a robot would touch something (unsafe), the closest the true robot came
to an obstacle, the service's pose error at the scans, and the wall time.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from report import print_table  # noqa: E402

from service.server import ZenlocService  # noqa: E402
from client.session import loopback_pair, open_session  # noqa: E402
from tests.explore_sim import coverage, explore  # noqa: E402
from tests.render_tri import flat_scene  # noqa: E402

START = (1.2, 1.0, 0.0)


def run_one(seed: int, steps: int, max_scans: int, max_leg: float = 1.5):
    scene = flat_scene(seed)
    service_settings, robot_settings = loopback_pair()
    with ZenlocService(service_settings) as service, open_session(robot_settings) as session:
        run = explore(session, f"explorer{seed}", scene, START, max_scans=max_scans, steps=steps, seed=seed,
                      max_leg=max_leg)
        status = service.robot_status(f"explorer{seed}")
    return scene, run, coverage(scene, run.grid, START), status


def save_png(path: Path, scene, run) -> None:
    """The final grid (tests' colours: graph/traversability PALETTE), unsafe cells in yellow,
    truly free but unknown floor in dark blue, scan positions in white."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from maps.traversability import PALETTE

    g = run.grid
    cells = np.asarray(g.cells)
    h, w = cells.shape
    yy, xx = np.mgrid[0:h, 0:w]
    xy = np.column_stack([g.origin_x + (xx.ravel() + 0.5) * g.resolution, g.origin_y + (yy.ravel() + 0.5) * g.resolution])
    rgb = PALETTE[cells].copy()
    rgb[(cells == 8) & ~scene.free(xy, 0.075).reshape(h, w)] = (255, 255, 0)
    rgb[(cells == 0) & scene.free(xy, 0.15).reshape(h, w)] = (0, 0, 120)
    for p in run.true_poses:
        c = ((np.asarray(p[:2]) - [g.origin_x, g.origin_y]) / g.resolution).astype(int)
        rgb[c[1], c[0]] = (255, 255, 255)
    path.parent.mkdir(parents=True, exist_ok=True)
    plt.figure(figsize=(12, 5))
    plt.imshow(rgb, origin="lower", extent=(g.origin_x, g.origin_x + w * g.resolution, g.origin_y,
                                            g.origin_y + h * g.resolution))
    plt.title(f"{run.scans} scans, finished: {run.done}")
    plt.xlabel("x (m)")
    plt.ylabel("y (m)")
    plt.savefig(path, dpi=90, bbox_inches="tight")
    plt.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--steps", type=int, default=180, help="turntable steps per scan")
    ap.add_argument("--max-scans", type=int, default=80)
    ap.add_argument("--max-leg", type=float, default=1.5, help="m driven on dead reckoning before the next scan")
    ap.add_argument("--png", type=Path, default=None, help="draw the first run's final grid")
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    rows = []
    for i, seed in enumerate(args.seeds):
        scene, run, cov, status = run_one(seed, args.steps, args.max_scans, args.max_leg)
        err = run.pose_errors()
        rows.append((f"flat_scene({seed})", f"{run.scans}", "yes" if run.done else "no",
                     f"{cov['coverage'] * 100:.0f} % of {cov['free_m2']:.1f} m^2", f"{cov['unsafe_cells']}",
                     f"{run.min_clearance * 100:.1f} cm", f"{np.median(err) * 100:.1f} / {err.max() * 100:.1f} cm",
                     f"{run.driven:.1f} m", f"{run.seconds:.0f} s"))
        if args.png is not None and i == 0:
            save_png(args.png, scene, run)
    print_table(["scene", "scans", "finished", "floor covered", "unsafe cells", "closest approach",
                 "pose error median / max", "driven", "wall"], rows, args.markdown)


if __name__ == "__main__":
    main()
