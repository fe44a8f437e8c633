"""Relocalization (the kidnapped robot) on a real map: success, wrong answers, time.

    nice -n 5 .venv/bin/python benchmarks/bench_relocalize.py [intel|fr079] [--queries 100] [--seed 0]
        [--half] [--rebuild]

The map is the offline pipeline's own (keyframe poses + keyframe scans) on the
whole log, cached under /tmp so reruns take seconds. Queries are scans that were
NOT keyframes (so a query is never in the map verbatim), relocalized with no
prior; truth is the pipeline's trajectory pose for that scan. --half also
relocalizes scans of the log's second half in a map of its first half only
(truth carried into that map's frame through the nearest shared keyframe).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from proto.se2 import between, compose, wrap  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "carmen"
CACHE = Path("/tmp")


def build_map(log_name: str, seconds: float | None = None, rebuild: bool = False) -> dict:
    """Run the offline pipeline on a log (or its first `seconds`) and keep what a map needs.

    Returns keyframe poses (N, 3), keyframe scans (list of (n_i, 2)), keyframe keys,
    the trajectory (one pose per scan), every scan's points and which scans became keyframes.
    """
    tag = "all" if seconds is None else f"{seconds:.0f}s"
    path = CACHE / f"zenloc_reloc_{log_name}_{tag}.npz"
    if path.exists() and not rebuild:
        z = np.load(path)
        return _unpack(z)
    from evaluation.offline import feed
    from formats.carmen import read_carmen
    from pipelines.mapping2d import LaserMapping
    log = read_carmen(DATA / f"{log_name}.clf.bz2", max_seconds=seconds)
    pipe = LaserMapping("reloc")
    scan_pts, is_kf = [], []
    t = time.perf_counter()
    for _, pts, out in feed(pipe, log.records):
        scan_pts.append(pts.astype(np.float32))
        is_kf.append(out.keyframe is not None)
    stamps, traj = pipe.trajectory()
    poses = np.asarray(pipe.graph.poses(), float)
    kf_scans = [k.scan.points.astype(np.float32) for k in pipe.keyframes]
    print(f"built {log_name} map ({tag}): {len(poses)} keyframes from {len(scan_pts)} scans "
          f"in {time.perf_counter() - t:.0f} s", flush=True)
    d = dict(poses=poses, kf_keys=np.array([k.key for k in pipe.keyframes]),
             kf_counts=np.array([len(s) for s in kf_scans]), kf_points=np.concatenate(kf_scans),
             stamps=np.asarray(stamps), trajectory=np.asarray(traj),
             scan_counts=np.array([len(s) for s in scan_pts]), scan_points=np.concatenate(scan_pts),
             is_keyframe=np.array(is_kf))
    np.savez(path, **d)
    return _unpack(d)


def _unpack(z) -> dict:
    d = {k: np.asarray(z[k]) for k in ("poses", "kf_keys", "stamps", "trajectory", "is_keyframe")}
    d["kf_scans"] = np.split(np.asarray(z["kf_points"], float), np.cumsum(z["kf_counts"])[:-1])
    d["scans"] = np.split(np.asarray(z["scan_points"], float), np.cumsum(z["scan_counts"])[:-1])
    return d


def evaluate(reloc, queries, truths, label: str, tol_xy: float = 0.3, tol_deg: float = 3.0,
             verbose: bool = False, in_map=None) -> dict:
    """Relocalize each query with no prior; correct = success within tol of the truth,
    wrong = success claimed outside it. in_map (bool per query): also report on those."""
    ok = wrong = 0
    good_rows = []
    times, reasons, errs = [], {}, []
    for n, (pts, truth) in enumerate(zip(queries, truths)):
        r = reloc.relocalize(pts)
        times.append(r.seconds)
        if r.success:
            dxy = float(np.hypot(*(r.pose[:2] - truth[:2])))
            dth = float(np.degrees(abs(wrap(r.pose[2] - truth[2]))))
            good = dxy <= tol_xy and dth <= tol_deg
            ok += good
            wrong += not good
            if good:
                good_rows.append(n)
            errs.append((dxy, dth))
            if not good:
                print(f"  WRONG #{n}: error {dxy:.2f} m {dth:.1f} deg, score {r.score:.2f} margin {r.margin:.2f}")
        else:
            key = r.reason.split(" ")[0] if not r.reason.startswith("ambiguous") else "ambiguous"
            reasons[key] = reasons.get(key, 0) + 1
        if verbose:
            print(f"  #{n}: {r.success} {r.reason} score {r.score:.2f} search {r.search_score:.2f} "
                  f"margin {r.margin:.2f} {r.seconds:.2f} s", flush=True)
    t = np.asarray(times)
    e = np.asarray(errs).reshape(-1, 2)
    n = len(times)
    print(f"{label}: {ok}/{n} correct ({100 * ok / n:.0f} %), {wrong} wrong, {n - ok - wrong} failed {reasons}")
    print(f"  time p50 {np.median(t):.2f} s, p95 {np.percentile(t, 95):.2f} s, max {t.max():.2f} s")
    if len(e):
        print(f"  error of the claimed poses: median {np.median(e[:, 0]) * 100:.1f} cm {np.median(e[:, 1]):.2f} deg, "
              f"max {e[:, 0].max() * 100:.1f} cm {e[:, 1].max():.2f} deg")
    if in_map is not None:
        in_map = np.asarray(in_map, bool)
        print(f"  {in_map.sum()} of the {n} true poses are within reach of a map keyframe: "
              f"{np.isin(np.flatnonzero(in_map), good_rows).sum()} of them correct")
    return dict(correct=ok, wrong=wrong, n=n, times=t)


def pick(m: dict, rng, n: int, after: float | None = None) -> np.ndarray:
    """n scans that were not keyframes (optionally stamped after `after`)."""
    rows = np.flatnonzero(~m["is_keyframe"])
    if after is not None:
        rows = rows[m["stamps"][rows] > after]
    return np.sort(rng.choice(rows, size=n, replace=False))


if __name__ == "__main__":
    from frontends.relocalize import Relocalizer, RelocalizerConfig

    ap = argparse.ArgumentParser()
    ap.add_argument("log", nargs="?", default="intel")
    ap.add_argument("--queries", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--half", action="store_true", help="also: second-half scans in a first-half map")
    ap.add_argument("--config", default="{}", help="RelocalizerConfig overrides as JSON")
    ap.add_argument("--build-only", action="store_true")
    ap.add_argument("--seconds", type=float, default=None, help="map of the log's first seconds only")
    ap.add_argument("--rebuild", action="store_true")
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args()
    import json
    config = RelocalizerConfig(**json.loads(args.config))
    m = build_map(args.log, args.seconds, args.rebuild)
    if args.build_only:
        sys.exit(0)
    t = time.perf_counter()
    reloc = Relocalizer(m["poses"], m["kf_scans"], config)
    extent = m["poses"][:, :2].max(0) - m["poses"][:, :2].min(0)
    print(f"{args.log}: map of {len(m['poses'])} keyframes ({extent[0]:.0f} m x {extent[1]:.0f} m of keyframe "
          f"positions), index built in {time.perf_counter() - t:.1f} s; {args.queries} non-keyframe queries, "
          f"seed {args.seed}")
    rng = np.random.default_rng(args.seed)
    rows = pick(m, rng, args.queries)
    evaluate(reloc, [m["scans"][i] for i in rows], m["trajectory"][rows], "whole map, no prior", verbose=args.verbose)
    if args.half:
        full = m
        t_half = full["stamps"][0] + 0.5 * (full["stamps"][-1] - full["stamps"][0])
        half = build_map(args.log, float(np.ceil(t_half - full["stamps"][0])), args.rebuild)
        nk = len(half["poses"])
        if not np.array_equal(full["is_keyframe"][:len(half["is_keyframe"])], half["is_keyframe"]):
            print("  note: the half run chose other keyframes than the full run")
        reloc_h = Relocalizer(half["poses"], half["kf_scans"], config)
        rows = pick(full, rng, args.queries, after=half["stamps"][-1])
        # Truth in the half map's frame: through the nearest keyframe both runs share.
        truths, near = [], []
        for i in rows:
            T = full["trajectory"][i]
            k = int(np.argmin(np.hypot(*(full["poses"][:nk, :2] - T[:2]).T)))
            truths.append(compose(half["poses"][k], between(full["poses"][k], T)))
            near.append(np.hypot(*(half["poses"][:, :2] - truths[-1][:2]).T).min() <= config.reach)
        evaluate(reloc_h, [full["scans"][i] for i in rows], truths,
                 f"second-half scans in a first-half map ({nk} keyframes)", verbose=args.verbose, in_map=near)
