"""The drift benchmark: can the loop closer alone rebuild a map whose local links are biased?

    .venv/bin/python benchmarks/bench_drift.py [intel fr079 building] [--seconds N] [--yaw-deg-per-m 1.0]
        [--scale 1.02] [--config JSON] [--json out.json]

Each log runs twice through the transport-free pipeline (evaluation/drift.py): clean, then with
every chain and Lu-Milios factor's delta corrupted (a yaw bias per metre and a scale error,
the covariances left as the frontend made them). Reported per log: the relation error of both
runs and their ratio (target: corrupted within 2x of clean), the loops accepted, their
precision as the README counts it (held by the final solution within 20 cm and 1 deg) and
against the clean run's final keyframe poses (the same keyframes: the frontend is untouched),
and the time per keyframe of place recognition and of the loop search.

``building``: the simulated ring building of tests/sim2d.py (one ~160 m loop through plain
corridors back into a furnished hall), its links corrupted by 0.62x the yaw bias (0.62 deg/m
by default: ~35 m and ~90 deg of drift on the return) and the scale, its odometry 5 % long:
how far off the graph held the return, how far after the loops, and the loops against the
simulation's truth.
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from evaluation.drift import Drift, keyframe_poses, loop_truth, run_log  # noqa: E402
from evaluation.relations import load_relations, relation_error, relations_within  # noqa: E402
from formats.carmen import read_carmen  # noqa: E402
from pipelines.mapping2d import PipelineConfig  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "carmen"


def _ms(book, name):
    ms = np.asarray(getattr(book, f"{name}_ms", None) or [0.0])
    return {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)), "total_s": float(ms.sum() / 1e3)}


def summary(run, reference=None) -> dict:
    pipe = run.pipe
    rep = pipe.loop_report()
    out = {
        "scans": len(run.stamps_written), "keyframes": len(pipe.graph),
        "trans_mean": run.error.trans_mean, "trans_std": run.error.trans_std,
        "rot_mean_deg": run.error.rot_mean_deg, "rot_std_deg": run.error.rot_std_deg,
        "relations": run.error.count, "over_0.2m": float((run.error.trans > 0.2).mean()),
        "loops_accepted": rep["accepted"], "loops_in_graph": rep["in_graph"], "precision": rep["precision"],
        "removed": rep["removed"], "wall_s": run.wall_s, "cpu_s": run.cpu_s,
        "place_ms": _ms(pipe.loops.book, "place"), "loop_ms": _ms(pipe.loops.book, "loop"),
        "report": {k: v for k, v in rep.items() if isinstance(v, (int, float)) or v is None},
    }
    if reference is not None:
        out["truth"] = loop_truth(pipe, reference)
    return out


def building(yaw_deg_per_m: float, scale: float, config: PipelineConfig) -> dict:
    """The simulated ring building (tests/sim2d.py): plain corridors, one furnished hall, one
    loop of ~160 m back into the hall; odometry 5 % long, the graph's links corrupted."""
    import time

    from evaluation.drift import corrupt
    from pipelines.mapping2d import LaserMapping
    from proto.se2 import between
    from tests.sim2d import drive_scans, ring_building, ring_drive

    walls, truth = ring_building(), ring_drive()
    pipe = LaserMapping("building", config)
    corrupt(pipe, Drift(float(np.radians(yaw_deg_per_m)), scale))
    online, kf_truth = [], {}
    t, c = time.perf_counter(), time.process_time()
    for i, (stamp, points, odom) in enumerate(drive_scans(walls, truth, odom_scale=1.05)):
        out = pipe.add_scan(stamp, points, odom)
        online.append(out.pose)
        if out.keyframe is not None:
            kf_truth[out.keyframe] = truth[i]
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    online = np.array(online)
    half = len(truth) // 2
    back = half + int(np.argmax((truth[half:, 0] > 2.0) & (truth[half:, 1] < 2.0)))   # into the last corridor
    drift = between(between(online[0], online[back]), between(truth[0], truth[back]))
    _, est = pipe.trajectory()
    end = len(truth) - 1 - int(8.0 / 0.2)   # the start's place, passed again
    err = between(between(est[0], est[end]), between(truth[0], truth[end]))
    rep = pipe.loop_report()
    return {"scans": len(truth), "keyframes": len(pipe.graph), "drift_at_return_m": float(np.hypot(*drift[:2])),
            "drift_at_return_deg": float(np.degrees(drift[2])), "final_error_m": float(np.hypot(*err[:2])),
            "final_error_deg": float(np.degrees(err[2])), "loops_in_graph": rep["in_graph"],
            "truth": loop_truth(pipe, kf_truth, theta=np.radians(1.5)), "wall_s": wall, "cpu_s": cpu,
            "report": {k: v for k, v in rep.items() if isinstance(v, (int, float)) or v is None}}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("logs", nargs="*", default=["intel", "fr079"])
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument("--yaw-deg-per-m", type=float, default=1.0)
    ap.add_argument("--scale", type=float, default=1.02)
    ap.add_argument("--config", default="{}", help="PipelineConfig overrides as JSON (both runs)")
    ap.add_argument("--no-clean", action="store_true", help="only the corrupted run (no ratio, no truth)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    config = PipelineConfig(**json.loads(args.config))
    drift = Drift(float(np.radians(args.yaw_deg_per_m)), args.scale)
    results = {}
    if "building" in args.logs:
        b = results["building"] = building(args.yaw_deg_per_m * 0.62, args.scale, config)
        t = b["truth"]
        print(f"building ({b['scans']} scans, {b['keyframes']} keyframes; drift {0.62 * args.yaw_deg_per_m:.2f} deg/m, "
              f"scale {args.scale}, odometry 5 % long): the graph held the return {b['drift_at_return_m']:.1f} m, "
              f"{b['drift_at_return_deg']:.1f} deg off; after the loops {b['final_error_m']:.3f} m, "
              f"{b['final_error_deg']:.2f} deg; loops in graph {b['loops_in_graph']}, true {t['true']} of {t['loops']} "
              f"(20 cm, 1.5 deg); wall {b['wall_s']:.0f} s, cpu {b['cpu_s']:.0f} s")
    for name in [n for n in args.logs if n != "building"]:
        log = read_carmen(DATA / f"{name}.clf.bz2", max_seconds=args.seconds)
        rel = load_relations(DATA / f"{name}.relations")
        res = {}
        clean = None
        if not args.no_clean:
            clean = run_log(log, rel, config, None, name)
            res["clean"] = summary(clean)
        bad = run_log(log, rel, config, drift, name)
        res["corrupted"] = summary(bad, keyframe_poses(clean.pipe) if clean else None)
        st = bad.stamps_written
        odo = relation_error(st, np.array([s.odom for s in log.scans]), relations_within(rel, st))
        res["odometry"] = {"trans_mean": odo.trans_mean, "rot_mean_deg": odo.rot_mean_deg}
        results[name] = res
        print(f"{name} ({res['corrupted']['scans']} scans, {res['corrupted']['keyframes']} keyframes, "
              f"{res['corrupted']['relations']} relations; drift {args.yaw_deg_per_m} deg/m, scale {args.scale}; "
              f"odometry alone {odo.trans_mean:.3f} m, {odo.rot_mean_deg:.2f} deg)")
        for kind in ("clean", "corrupted"):
            if kind not in res:
                continue
            r = res[kind]
            truth = r.get("truth")
            tp = "" if not truth or truth["precision"] is None else \
                f", true {100 * truth['precision']:.1f} % ({truth['loops'] - truth['true']} false, worst {truth['worst_m']:.2f} m)"
            prec = "-" if r["precision"] is None else f"{100 * r['precision']:.1f} %"
            print(f"  {kind:9s} {r['trans_mean']:.4f} ± {r['trans_std']:.4f} m, {r['rot_mean_deg']:.3f} ± "
                  f"{r['rot_std_deg']:.3f} deg, >0.2 m {100 * r['over_0.2m']:.1f} %; loops {r['loops_accepted']} "
                  f"(in graph {r['loops_in_graph']}, removed {r['removed']}), held {prec}{tp}; "
                  f"wall {r['wall_s']:.0f} s, cpu {r['cpu_s']:.0f} s; place {r['place_ms']['median']:.2f} ms, "
                  f"loop search {r['loop_ms']['median']:.1f} ms median / {r['loop_ms']['p99']:.0f} p99 per search")
        if "clean" in res:
            c, b = res["clean"], res["corrupted"]
            print(f"  ratio corrupted / clean: trans {b['trans_mean'] / c['trans_mean']:.2f}x, "
                  f"rot {b['rot_mean_deg'] / c['rot_mean_deg']:.2f}x (target <= 2x)")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
