"""The pipeline without transport, on a CARMEN log: accuracy and time per scan.

    .venv/bin/python benchmarks/offline_pipeline.py intel [--seconds N] [--config JSON] [--batch-check]
Useful to tune matching; the end-to-end benchmark (zenoh path) is bench_carmen.py.
"""
import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from evaluation.drift import run_log  # noqa: E402
from evaluation.relations import load_relations, relations_within  # noqa: E402
from formats.carmen import read_carmen  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "carmen"

ap = argparse.ArgumentParser()
ap.add_argument("log", default="intel", nargs="?")
ap.add_argument("--seconds", type=float, default=None)
ap.add_argument("--config", default="{}", help="PipelineConfig overrides as JSON")
ap.add_argument("--reference", default=None,
                help="npz of keyframe keys and poses (another run's, --save-reference): judge every loop factor against it")
ap.add_argument("--save-reference", default=None, help="write this run's final keyframe keys and poses (npz)")
ap.add_argument("--batch-check", action="store_true",
                help="also optimize the final graph in one batch and print the largest difference to iSAM2's")
args = ap.parse_args()
log = read_carmen(DATA / f"{args.log}.clf.bz2", max_seconds=args.seconds)
# fr-clinic_robotlaser has no ground truth: its loops and their consistency are what it says
rel = load_relations(DATA / f"{args.log}.relations") if (DATA / f"{args.log}.relations").exists() else None
run = run_log(log, rel, json.loads(args.config), name="bench")
pipe, st, poses, e, dt, cpu = run.pipe, run.stamps_written, run.poses, run.error, run.wall_s, run.cpu_s
if rel is not None:
    rel = relations_within(rel, st)      # the relations run_log scored (e's rows)
print(f"{args.log}: {len(st)} scans, {len(pipe.graph)} keyframes, loops {pipe.loops_accepted} accepted "
      f"{pipe.loops_rejected} rejected, fallbacks {pipe.frontend.fallbacks}")
print(f"  wall {dt:.1f} s for {log.duration:.0f} s of data ({log.duration / dt:.1f}x real time), "
      f"{1e3 * dt / len(st):.2f} ms/scan, cpu {cpu:.1f} s ({1e3 * cpu / len(st):.2f} ms/scan), peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
print(f"  relations: {e.row() if e is not None else 'none (no ground truth)'}")
rep = pipe.loop_report()
book = pipe.loops.book
print(f"  loops: accepted {rep['accepted']}, in graph {rep['in_graph']}, precision "
      f"{rep['precision'] if rep['precision'] is None else round(100 * rep['precision'], 2)} % "
      f"(violated {rep['violated']}), removed by TLS {rep['removed']}, verified {rep['verified']}, "
      f"global searches {rep['global_searches']} ({rep['global_accepted']} accepted)")
print(f"  place recognition: {rep.get('places', 0)} hypotheses, {rep.get('place_agreed', 0)} the graph agreed with, "
      f"{rep.get('place_excluded', 0)} excluded by the marginal, {rep.get('place_verified', 0)} verified "
      f"({rep.get('place_beyond', 0)} beyond the gate; {rep.get('place_unconfirmed', 0)} beyond it left unconfirmed), "
      f"{rep.get('place_accepted', 0)} matched")
print("  verification time by kind (s): " + ", ".join(f"{k} {v / 1e3:.1f}" for k, v in getattr(book, "verify_ms", {}).items()))
for name, per in (("neighbour", "keyframe"), ("place", "keyframe"), ("loop", "search"), ("backend", "keyframe")):
    ms = np.asarray(getattr(book, f"{name}_ms", []) or [0.0])
    print(f"  {name} ms per {per}: n {len(getattr(book, f'{name}_ms', []))}, median {np.median(ms):.2f}, p99 {np.percentile(ms, 99):.2f}, "
          f"total {ms.sum() / 1e3:.1f} s")
if args.reference:
    from evaluation.drift import loop_truth  # noqa: E402
    ref = np.load(args.reference)
    truth = loop_truth(pipe, {int(k): p for k, p in zip(ref["keys"], ref["poses"])})
    print(f"  loops against {args.reference}: {truth}")
if args.save_reference:
    np.savez(args.save_reference, keys=np.asarray(pipe.graph.keys), poses=pipe.graph.poses())
if e is not None:
    # The worst relations say where to look.
    worst = np.argsort(e.trans)[::-1][:8]
    t0 = log.records[0].stamp
    for w in worst:
        print(f"    worst: t1={rel[w, 0] - t0:8.1f}s t2={rel[w, 1] - t0:8.1f}s  trans {e.trans[w]:.3f} m rot {e.rot_deg[w]:.2f} deg")
    short = np.flatnonzero(np.abs(rel[:, 1] - rel[:, 0]) < 5.0)
    for w in short[np.argsort(e.trans[short])[::-1][:5]]:
        print(f"    worst short: t1={rel[w, 0] - t0:8.1f}s t2={rel[w, 1] - t0:8.1f}s  trans {e.trans[w]:.3f} m rot {e.rot_deg[w]:.2f} deg")
if args.batch_check:
    t = time.perf_counter()
    d = pipe.graph.poses(fresh=True) - pipe.graph.batch_poses()
    d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
    print(f"  iSAM2 vs batch LM over {len(d)} keyframes (batch {time.perf_counter() - t:.1f} s): largest difference "
          f"{np.hypot(d[:, 0], d[:, 1]).max() * 1e3:.3f} mm, {np.degrees(np.abs(d[:, 2])).max():.4f} deg")
