"""The backend on full CARMEN logs: Lu-Milios neighbour factors, loop closure at scale, and
what the graph costs per keyframe.

    nice -n 5 .venv/bin/python benchmarks/bench_backend.py [intel fr079] [--seconds N] [--config JSON]

Per log (the offline pipeline, no transport; default config unless --config):
  * relation error on the ground-truth relations (Kümmerle et al. 2009);
  * loop closures: accepted, rejected, pending, global searches, and precision: a loop
    factor is correct when the final solution violates it by no more than 20 cm and 1 deg;
    where a ground-truth relation joins the same two scans (each stamp within one scan
    period of a keyframe's), the loop is also checked against the relation (carried from
    the relation's scans to the keyframes along the estimated trajectory);
  * time per keyframe (wall clock; the backend also in thread CPU time, which a machine
    shared with other work does not inflate): backend (iSAM2 update + estimate + marginal,
    the graph part), loop search + verification, Lu-Milios neighbour matching;
  * iSAM2 vs a batch LM of the same final graph: largest pose difference.
Prints markdown rows (benchmarks/report.py).
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
from proto.se2 import between, compose, inverse  # noqa: E402
from report import print_table  # noqa: E402
from evaluation.offline import feed  # noqa: E402
from formats.carmen import read_carmen
from evaluation.relations import load_relations, relation_error  # noqa: E402
from pipelines.mapping2d import PipelineConfig, LaserMapping  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "carmen"
XY, THETA = 0.20, np.radians(1.0)


def run(name: str, seconds: float | None, config: dict):
    log = read_carmen(DATA / f"{name}.clf.bz2", max_seconds=seconds)
    pipe = LaserMapping(name, PipelineConfig(**config))
    written, stamps = [], []
    t = time.perf_counter()
    for r, _, _ in feed(pipe, log.records):
        written.append(r.stamp_written)
        stamps.append(r.stamp)
    wall = time.perf_counter() - t
    return log, pipe, np.asarray(written), np.asarray(stamps), wall


def ground_truth_check(pipe, written, stamps, rel):
    """Loop factors joining the scans of a relation: (checked, correct)."""
    _, traj = pipe.trajectory()
    by_stamp = {s: i for i, s in enumerate(stamps)}
    period = float(np.median(np.diff(written)))
    order = np.argsort(written)
    ws = written[order]

    def nearest(t):
        i = int(np.clip(np.searchsorted(ws, t), 1, len(ws) - 1))
        i = i - 1 if abs(ws[i - 1] - t) <= abs(ws[i] - t) else i
        return order[i] if abs(ws[i] - t) <= period else None

    checked = correct = 0
    _, _, loops = pipe.graph.violations("loop")
    kf_scan = {k: by_stamp[pipe.graph.stamps[k]] for k in pipe.graph.keys}
    for f in loops:
        sj, sk = kf_scan[f.from_key], kf_scan[f.to_key]
        tj, tk = written[sj], written[sk]
        hit = np.flatnonzero(((np.abs(rel[:, 0] - tj) <= period) & (np.abs(rel[:, 1] - tk) <= period))
                             | ((np.abs(rel[:, 0] - tk) <= period) & (np.abs(rel[:, 1] - tj) <= period)))
        for h in hit[:1]:
            a, b = nearest(rel[h, 0]), nearest(rel[h, 1])
            if a is None or b is None:
                continue
            g = rel[h, 2:5]
            if abs(rel[h, 0] - tj) > period:   # the relation runs k -> j
                a, b = b, a
                g = inverse(g)
            # keyframe j -> relation scan a -> (truth) -> scan b -> keyframe k
            truth = compose(compose(between(traj[sj], traj[a]), g), between(traj[b], traj[sk]))
            e = between(truth, f.delta)
            checked += 1
            correct += int(np.hypot(e[0], e[1]) <= XY and abs(e[2]) <= THETA)
    return checked, correct


def pct(x, q):
    return float(np.percentile(x, q)) if len(x) else float("nan")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("logs", nargs="*", default=["intel", "fr079"])
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument("--config", default="{}", help="PipelineConfig overrides as JSON")
    ap.add_argument("--show", type=int, default=0, help="print this many of the violated loop factors")
    args = ap.parse_args()
    config = json.loads(args.config)
    acc_rows, loop_rows, time_rows = [], [], []
    for name in args.logs:
        log, pipe, written, stamps, wall = run(name, args.seconds, config)
        rel = load_relations(DATA / f"{name}.relations")
        if args.seconds is not None:
            rel = rel[(rel[:, :2] >= written.min()).all(1) & (rel[:, :2] <= written.max()).all(1)]
        _, poses = pipe.trajectory()
        e = relation_error(written, poses, rel)
        rep = pipe.loop_report()
        checked, correct = ground_truth_check(pipe, written, stamps, rel)
        t = time.perf_counter()
        d = pipe.graph.poses(fresh=True) - pipe.graph.batch_poses()
        d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
        batch_s = time.perf_counter() - t
        book = pipe.loops.book
        b, bc, lp, nb = (np.asarray(x) for x in (book.backend_ms, book.backend_cpu_ms, book.loop_ms,
                                                  book.neighbour_ms))
        span = f"{name}" + (f" {args.seconds:.0f} s" if args.seconds else "")
        acc_rows.append([span, len(written), len(pipe.graph), f"{e.trans_mean:.4f} ± {e.trans_std:.4f}",
                         f"{e.rot_mean_deg:.3f} ± {e.rot_std_deg:.3f}", rep["neighbour_factors"],
                         f"{np.hypot(d[:, 0], d[:, 1]).max() * 1e3:.3f} mm / {np.degrees(np.abs(d[:, 2])).max():.4f} deg",
                         f"{wall:.0f} s"])
        prec = "n/a" if rep["precision"] is None else f"{100 * rep['precision']:.2f} %"
        gt = f"{correct}/{checked}" if checked else "none"
        loop_rows.append([span, rep["accepted"], rep["rejected"], rep["pending"], rep["verified"],
                          f"{rep['global_searches']} ({rep['global_accepted']} ok)", rep["gated"], prec, gt])
        time_rows.append([span, f"{np.median(b):.2f}", f"{pct(b, 99):.1f}", f"{b.max():.0f}",
                          f"{np.median(bc):.2f} / {pct(bc, 99):.1f}",
                          f"{np.median(lp):.2f}", f"{pct(lp, 99):.1f}", f"{np.median(nb):.2f}", f"{pct(nb, 99):.1f}",
                          f"{batch_s:.1f} s"])
        print(f"{span}: done in {wall:.0f} s; loop report {rep}", flush=True)
        err, loops = pipe.graph.residuals("loop")
        bad = np.flatnonzero((np.hypot(err[:, 0], err[:, 1]) > XY) | (np.abs(err[:, 2]) > THETA))
        for i in bad[np.argsort(-np.abs(err[bad, 2]))][:args.show]:
            f = loops[i]
            d2 = float(err[i] @ np.linalg.solve(f.covariance, err[i]))
            print(f"    violated: {f.from_key}->{f.to_key} ({f.source}) by {np.hypot(*err[i, :2]):.3f} m "
                  f"{np.degrees(abs(err[i, 2])):.2f} deg, chi2 {d2:.1f}")
    print()
    print_table(["log", "scans", "keyframes", "relation error (m)", "(deg)", "Lu-Milios factors",
                 "iSAM2 vs batch (largest)", "wall"], [[str(v) for v in r] for r in acc_rows], True)
    print()
    print_table(["log", "loops accepted", "rejected", "pending", "verifications", "global searches",
                 "gated extra", "precision (final solution)", "correct vs ground truth"],
                [[str(v) for v in r] for r in loop_rows], True)
    print()
    print_table(["log", "backend median (ms/kf)", "p99", "max", "backend CPU median / p99", "loop search median", "p99",
                 "Lu-Milios median", "p99", "batch LM"], [[str(v) for v in r] for r in time_rows], True)


if __name__ == "__main__":
    main()
