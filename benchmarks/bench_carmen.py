"""End-to-end benchmark: the full Intel and FR079 logs through `zenloc run` (zenoh on loopback).

    .venv/bin/python benchmarks/bench_carmen.py [intel fr079] [--matchers icp cox ...] [--markdown]

Each log runs in its own `zenloc run` process (so peak RSS is that run's), with the
pose-query prober on. Prints relation error, wall clock vs data duration, peak RSS
and pose-query latency beside Cartographer's published figures.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from report import print_table  # noqa: E402  (benchmarks/report.py, beside this script)

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "carmen"
ZENLOC = ROOT / ".venv" / "bin" / "zenloc"

# Hess et al., ICRA 2016, tables II and V (see ../shared/data/README.md).
CARTOGRAPHER = {
    "intel": ("0.0229 ± 0.0239", "0.453 ± 1.335", "179 s / 2,691 s"),
    "fr079": ("0.0452 ± 0.0354", "0.538 ± 0.718", "62 s / 1,061 s"),
}
TARGETS = {"intel": (0.030, 0.8), "fr079": (0.050, 0.7)}


def run(log: str, *extra: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "result.json"
        cmd = [str(ZENLOC), "run", str(DATA / f"{log}.clf.bz2"), "--relations", str(DATA / f"{log}.relations"),
               "--probe-latency", "--json", str(out), "--no-progress", *extra]
        print("$", " ".join(cmd), file=sys.stderr, flush=True)
        subprocess.run(cmd, check=True, stdout=sys.stderr)  # its own report goes beside the log
        return json.loads(out.read_text())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("logs", nargs="*", default=["intel", "fr079"])
    ap.add_argument("--markdown", action="store_true", help="print the README table")
    ap.add_argument("--matchers", nargs="*", default=[None],
                    help="run each log once per 2D matcher (default: the service's default matcher)")
    ap.add_argument("--realtime-seconds", type=float, default=120.0,
                    help="also measure pose-query latency during a real-time replay of the first N s (0: skip)")
    args = ap.parse_args()
    rows, stages = [], []
    for log, matcher in [(lg, m) for m in args.matchers for lg in args.logs]:
        r = run(log, *(["--matcher", matcher] if matcher else []))
        z = r["zenloc"]
        stages.append((log, r))
        ok_t, ok_r = TARGETS[log]
        met = z["trans_mean"] <= ok_t and z["rot_mean_deg"] <= ok_r
        rows.append((
            log, r.get("matcher", "?"),
            f"{z['trans_mean']:.4f} ± {z['trans_std']:.4f}",
            f"{z['rot_mean_deg']:.3f} ± {z['rot_std_deg']:.3f}",
            f"{r['wall_s']:.0f} s / {r['duration_s']:,.0f} s ({r['duration_s'] / r['wall_s']:.1f}x)",
            f"{r['peak_rss_mb']:.0f} MB ({r.get('peak_rss_main_mb', 0):.0f} + {r.get('peak_rss_pipeline_mb', 0):.0f})",
            (f"{r['pose_latency_ms']['p50']:.2f} / {r['pose_latency_ms']['p99']:.2f} ms "
             f"({r['pose_latency_ms']['count']} queries)"
             if (r.get("pose_latency_ms") or {}).get("p50") is not None else "n/a"),
            f"{r['scans_acked']}/{r['scans_total']}",
            *CARTOGRAPHER[log],
            f"{r['odometry']['trans_mean']:.2f} m, {r['odometry']['rot_mean_deg']:.1f} deg",
            "yes" if met else "NO",
        ))
    head = ("log", "matcher", "zenloc trans (m)", "zenloc rot (deg)", "wall / data", "peak RSS (service+replay, pipeline)", "pose query p50/p99",
            "scans acked", "Cartographer trans (m)", "Cartographer rot (deg)", "Cartographer wall / data",
            "odometry alone", "accuracy target met")
    print_table(head, rows, args.markdown)
    for log, r in stages:
        # Where the wall time goes through the service (the pipeline's stages in detail:
        # benchmarks/offline_pipeline.py, which prints them per keyframe and per search).
        if r.get("pipeline_s") is not None:
            print(f"{log}: pipeline {r['pipeline_s']:.0f} s of {r['wall_s']:.0f} s wall "
                  f"({100 * r['pipeline_s'] / r['wall_s']:.0f} %), per scan {r['processing_ms']['mean']:.1f} ms mean, "
                  f"{r['processing_ms']['p99']:.1f} ms p99; transport, validation, store and waiting: "
                  f"{r['wall_s'] - r['pipeline_s']:.0f} s")
    if args.realtime_seconds > 0 and args.matchers == [None]:
        # The full runs replay as fast as the service keeps up (the stress case); a robot
        # really publishes at the log's pace, which this measures.
        for log in args.logs:
            r = run(log, "--realtime", "--seconds", str(args.realtime_seconds))
            lat = r.get("pose_latency_ms") or {}
            if lat.get("p50") is not None:
                print(f"\n{log}, real-time replay of the first {args.realtime_seconds:.0f} s: pose query "
                      f"p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms ({lat['count']} queries)")


if __name__ == "__main__":
    main()
