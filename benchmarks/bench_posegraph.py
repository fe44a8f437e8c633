"""Pose-graph benchmark: zenloc's batch solver on g2o files vs SE-Sync's published optima and
vs a plain gtsam script run in the same process.

    nice -n 10 .venv/bin/python benchmarks/bench_posegraph.py [names...] [--repeat 5] [--markdown]

Objective: SE-Sync's (Rosen et al., IJRR 2019), re-evaluated on each solution by
evaluation.posegraphs.sesync_objective, with kappa and tau from the diagonal blocks of each information
matrix as SE-Sync's reader computes them (not from the marginal covariance: on intel, whose
matrices couple translation and rotation, that gave 49.02 instead of 52.35). zenloc solves
with weights="sesync" (isotropic weights equal to that objective to second order) from its
chordal initialization (the "zenloc init" column: which initialization won, and what else ran:
solve() also runs LM from the file's guess when the graph is small or the first result is in
doubt, see BatchConfig.compare_file); the "file/odometry init" column is the same solver
started from the file's vertices (or the odometry chain when the file has none).

Time: from the file path to the optimized poses, best of --repeat, zenloc and gtsam
alternating (which side goes first alternates too), as process CPU time: the ratio's basis,
since both sides are single-threaded (gtsam's wheel has no TBB; numpy's BLAS is held to one
thread here) and CPU time is what a shared machine inflates least. Wall clock is shown beside
it. The plain gtsam script: gtsam.readG2o (load2D for TORO .graph), a prior on the first
pose, LAGO (2D) / InitializePose3 (3D), then LM with the same parameters; it keeps the file's
information matrices (LAGO needs diagonal ones: for a file with full matrices the script
rebuilds the factors with their diagonal, as a gtsam user would, in Python: that is why
zenloc is faster on intel, manhattan, MIT, FR079, kitti_00). Both sides run the same C++
initialization and LM (same iteration counts); the difference is reading and building the
factor graph, C++ on gtsam's side, Python + numpy on zenloc's (formats.g2o.read_g2o,
to_factor_graph).
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")     # before numpy: CPU time = one thread's time
os.environ.setdefault("OMP_NUM_THREADS", "1")

import gtsam
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from graph.batch import BatchConfig, _lm_params, solve  # noqa: E402
from graph.g2o import from_values  # noqa: E402
from formats.g2o import read_g2o
from evaluation.posegraphs import sesync_objective
from report import print_table  # noqa: E402  (benchmarks/report.py, beside this script)

DATA = ROOT.parent / "shared" / "data" / "posegraphs"
GTSAM_DATA = Path(gtsam.__file__).parent / "Data"

# SE-Sync's published optimal values (../shared/data/README.md).
PUBLISHED = {"intel": 5.235e1, "manhattan": 6.432e3, "city10000": 6.386e2, "sphere2500": 1.687e3,
             "parking-garage": 1.263e0}
TARGET_GAP = 0.1e-2
TARGET_RATIO = 1.1
FILES = {
    "intel": DATA / "intel.g2o", "manhattan": DATA / "manhattan.g2o", "city10000": DATA / "city10000.g2o",
    "sphere2500": DATA / "sphere2500.g2o", "parking-garage": DATA / "parking-garage.g2o",
    "M3500": DATA / "M3500.g2o", "MIT": DATA / "MIT.g2o", "FR079": DATA / "FR079.g2o",
    "kitti_00": DATA / "kitti_00.g2o", "smallGrid3D": DATA / "smallGrid3D.g2o",
    "w10000": GTSAM_DATA / "w10000.graph",
}
CONFIG = BatchConfig(weights="sesync")


def _clock() -> tuple[float, float]:
    return time.process_time(), time.perf_counter()


def _since(t: tuple[float, float]) -> tuple[float, float]:
    """(CPU seconds, wall seconds) since t."""
    c, w = _clock()
    return c - t[0], w - t[1]


def zenloc(path: Path, config: BatchConfig = CONFIG):
    t = _clock()
    g = read_g2o(path)
    r = solve(g, config)
    return _since(t), g, r


def plain_gtsam(path: Path, dim: int) -> tuple[tuple[float, float], gtsam.Values, str]:
    """The same job written directly against gtsam; returns ((CPU s, wall s), values, init used)."""
    t = _clock()
    if path.suffix == ".graph":
        graph, initial = gtsam.load2D(str(path))
    else:
        graph, initial = gtsam.readG2o(str(path), dim == 3)
    k0 = min(graph.keys())
    if dim == 3:
        graph.add(gtsam.PriorFactorPose3(k0, gtsam.Pose3(), gtsam.noiseModel.Unit.Create(6)))
        initial, how = gtsam.InitializePose3.initialize(graph), "InitializePose3"
    else:
        graph.add(gtsam.PriorFactorPose2(k0, gtsam.Pose2(), gtsam.noiseModel.Unit.Create(3)))
        try:
            initial, how = gtsam.lago.initialize(graph), "lago"
        except (ValueError, RuntimeError):       # LAGO takes diagonal noise models only
            lg = gtsam.NonlinearFactorGraph()
            for n in range(graph.size() - 1):
                f = graph.at(n)
                cov = np.linalg.inv(f.noiseModel().information())
                lg.add(gtsam.BetweenFactorPose2(f.keys()[0], f.keys()[1], f.measured(),
                                                gtsam.noiseModel.Diagonal.Sigmas(np.sqrt(np.diag(cov)))))
            lg.add(graph.at(graph.size() - 1))
            initial, how = gtsam.lago.initialize(lg), "lago (diagonal)"
    values = gtsam.LevenbergMarquardtOptimizer(graph, initial, _lm_params(CONFIG)).optimize()
    return _since(t), values, how


def gap(f: float, name: str) -> str:
    p = PUBLISHED.get(name)
    return f"{f:.6g}" + (f" ({(f / p - 1) * 100:+.3f} %)" if p else "")


def run(name: str, repeat: int) -> tuple:
    path = FILES[name]
    z_times, g_times = [], []
    for k in range(repeat):
        for side in ((0, 1) if k % 2 == 0 else (1, 0)):     # alternate which side runs first
            gc.collect()
            if side == 0:
                tz, g, r = zenloc(path)
                z_times.append(tz)
            else:
                tg, gv, how = plain_gtsam(path, g.dim)       # zenloc ran first at k = 0
                g_times.append(tg)
    fz = sesync_objective(g, r.rotations, r.translations)
    fg = sesync_objective(g, *from_values(g, gv))
    alt = "file" if g.has_initial else "odometry"
    _, _, r2 = zenloc(path, CONFIG.model_copy(update={"init": alt}))
    f2 = sesync_objective(g, r2.rotations, r2.translations)
    tz, tg = min(c for c, _ in z_times), min(c for c, _ in g_times)
    wz, wg = min(w for _, w in z_times), min(w for _, w in g_times)
    p = PUBLISHED.get(name)
    obj_ok = None if p is None else abs(fz / p - 1) <= TARGET_GAP
    alt_ok = None if p is None else abs(f2 / p - 1) <= TARGET_GAP
    time_ok = tz <= TARGET_RATIO * tg
    met = "—" if p is None else ("yes" if obj_ok else "NO")
    return (name, f"{g.dim}D", f"{g.num_poses:,} / {g.num_edges:,}", f"{p:.4g}" if p else "—",
            gap(fz, name), r.init_summary(), f"{alt}: {gap(f2, name)}" + ("" if alt_ok is None or alt_ok else " NO"),
            f"{gap(fg, name)} [{how}]",
            f"{tz:.3f} ({r.iterations} LM it)",
            f"{tg:.3f}", f"{tz / tg:.2f}", f"{wz:.3f} / {wg:.3f} = {wz / wg:.2f}", met, "yes" if time_ok else "NO")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("names", nargs="*", default=list(FILES))
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args()
    head = ("graph", "dim", "poses / edges", "published f*", "zenloc f (gap)", "zenloc init",
            "zenloc from file/odometry init", "plain gtsam f (gap) [init]", "zenloc CPU s", "plain gtsam CPU s", "time ratio (CPU)",
            "wall s: zenloc / gtsam = ratio", "objective <= 0.1 %",
            "time <= 1.1x")
    rows = []
    for name in args.names:
        print(f"... {name}", file=sys.stderr, flush=True)
        rows.append(run(name, args.repeat))
    print_table(head, rows, args.markdown, 32)


if __name__ == "__main__":
    main()
