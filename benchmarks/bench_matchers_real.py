"""Every 2D matcher on real scan pairs of the Intel (180 beams) and FR079 (360 beams) logs.

    .venv/bin/python benchmarks/bench_matchers_real.py [intel fr079] [--matchers icp cox ...] [--seconds N]

The pairs are the ground-truth relations less than 20 s apart, each matched from
its odometry guess (service/pair_eval.py). Reported per matcher: how many matches
it stood by, their error against the relation, the NEES of its covariance (3 for
an honest one) and the time per match (the current scan's own preprocessing
included, the reference's excluded: a reference is built once per keyframe).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from frontends.laser2d import MATCHERS, Laser2DConfig, make_matcher  # noqa: E402
from formats.carmen import read_carmen  # noqa: E402
from evaluation.relations import load_relations  # noqa: E402
from evaluation.pairs import evaluate_matcher, relation_pairs  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "carmen"
SPEED_TARGET_MS = {"cox": 1.0, "ccf": 2.0, "idc": 2.0}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("logs", nargs="*", default=["intel", "fr079"])
    ap.add_argument("--matchers", nargs="*", default=list(MATCHERS))
    ap.add_argument("--seconds", type=float, default=None, help="only the first N s of each log")
    args = ap.parse_args()
    print("| log | matcher | used / pairs | trans err (m) | rot err (deg) | NEES mean / median (3 = honest) "
          "| ms per match p50 / p99 |")
    print("|---|---|---|---|---|---|---|")
    for log_name in args.logs:
        log = read_carmen(DATA / f"{log_name}.clf.bz2", max_seconds=args.seconds)
        pairs = relation_pairs(log, load_relations(DATA / f"{log_name}.relations"))
        for name in args.matchers:
            r = evaluate_matcher(make_matcher(name, Laser2DConfig(matcher=name)), pairs)
            t = np.hypot(r.errors[:, 0], r.errors[:, 1])
            a = np.degrees(np.abs(r.errors[:, 2]))
            p50, p99 = np.percentile(r.ms, [50, 99])
            print(f"| {log_name} | {name} | {r.accepted} / {r.total} | {t.mean():.4f} ± {t.std():.4f} "
                  f"| {a.mean():.3f} ± {a.std():.3f} | {r.nees.mean():.2f} / {np.median(r.nees):.2f} "
                  f"| {p50:.2f} / {p99:.2f} |", flush=True)


if __name__ == "__main__":
    main()
