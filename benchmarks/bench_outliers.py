"""Outlier benchmark: random false loop closures in real pose graphs, solved in robust mode.

    nice -n 10 .venv/bin/python benchmarks/bench_outliers.py [--graphs intel M3500 city10000]
        [--rates 0.1 0.3 0.5] [--seed 0] [--markdown]

For each graph and rate, evaluation.posegraphs.inject_false_loops appends random loops (seeded) until
that fraction of all loop closures is false; graph.batch.solve(robust=True) runs GNC-TLS with
the odometry chain as known inliers, after the pre-filter (graph.batch.prefilter: loops with a
pairwise-consistent neighbour build a reference estimate; loops grossly off it never reach GNC;
GNC decides all the others). The reference is the outlier-free graph solved by the same solver
without robust mode; ATE = RMS position error after rigid alignment (target <= 5 cm).
A control column solves the clean graph without the true loops that robust mode dropped.
--no-prefilter runs GNC on every loop (the previous path; slow on city10000).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from graph.batch import BatchConfig, aligned_errors, ate_rmse, solve  # noqa: E402
from evaluation.posegraphs import inject_false_loops  # noqa: E402
from formats.g2o import read_g2o
from report import print_table  # noqa: E402  (benchmarks/report.py, beside this script)

DATA = ROOT.parent / "shared" / "data" / "posegraphs"
TARGET_ATE = 0.05


def _prefilter_cells(r, false, true_loops) -> tuple[str, str, str]:
    p = r.prefilter
    if p is None:
        return "—", "—", "—"
    return (f"{(p.supported & true_loops).sum()} / {(p.supported & false).sum()}",
            f"{(p.passed & false).sum()} / {false.sum()}",
            f"{(~p.passed & true_loops).sum()} ({p.readmitted})")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--graphs", nargs="*", default=["intel", "M3500", "city10000"])
    ap.add_argument("--rates", nargs="*", type=float, default=[0.1, 0.3, 0.5])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--markdown", action="store_true")
    ap.add_argument("--no-prefilter", action="store_true")
    args = ap.parse_args()
    config = BatchConfig(robust=True, prefilter=not args.no_prefilter)
    head = ("graph", "false-loop rate", "true / false loops", "false kept", "true kept", "ATE vs outlier-free (m)",
            "max error (m)",
            "ATE, clean graph minus the dropped true loops (m)", "pre-filter supported true / false",
            "false loops past the pre-filter (to GNC)", "true loops stopped by it (readmitted)", "GNC noise scale",
            "robust solve s (pre-filter + GNC + final LM)", "ATE <= 5 cm")
    rows = []
    for name in args.graphs:
        g = read_g2o(DATA / f"{name}.g2o")
        ref = solve(g)
        for rate in args.rates:
            bad, false = inject_false_loops(g, rate, np.random.default_rng(args.seed))
            print(f"... {name} {rate:.0%}: {false.sum()} false loops", file=sys.stderr, flush=True)
            t = time.perf_counter()
            r = solve(bad, config)
            dt = time.perf_counter() - t
            true_loops = ~bad.odometry & ~false
            ate = ate_rmse(ref.translations, r.translations)
            err = aligned_errors(ref.translations, r.translations)
            # The clean graph minus the true loops robust mode dropped: how much of the ATE
            # those drops explain, apart from any false loop kept.
            same = solve(g.subset(r.kept[: g.num_edges]))
            ate_same = ate_rmse(ref.translations, same.translations)
            row = (name, f"{rate:.0%}", f"{true_loops.sum():,} / {false.sum():,}",
                   f"{(r.kept & false).sum()} / {false.sum()}", f"{(r.kept & true_loops).sum()} / {true_loops.sum()}",
                   f"{ate:.4f}", f"{err.max():.4f}", f"{ate_same:.4f}", *_prefilter_cells(r, false, true_loops),
                   f"{r.noise_scale:.3g}",
                   f"{dt:.1f} ({r.seconds.get('prefilter', 0):.1f} + {r.seconds['gnc']:.1f} + {r.seconds['optimize']:.1f})",
                   "yes" if ate <= TARGET_ATE else "NO")
            rows.append(row)
            print("    " + " | ".join(row), file=sys.stderr, flush=True)
    if args.markdown:
        print(f"seed {args.seed}")
        print()
    print_table(head, rows, args.markdown)


if __name__ == "__main__":
    main()
