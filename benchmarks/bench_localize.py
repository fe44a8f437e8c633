"""Localization on a saved map: map a log, then localize three more passes of it.

    .venv/bin/python benchmarks/bench_localize.py [--log intel] [--seconds N] [--passes 3] [--seed 0]

1. Mapping: the full pipeline (loops on) over the log; its map is saved as a zenloc map
   file (the same thing `zenloc map save` writes), cached under /tmp.
2. Localization: a LaserLocalization on that file (`zenloc serve --map FILE` runs the
   same) is fed the log ``--passes`` times in a row, each pass with its odometry moved by
   a random rigid transform of up to 1 m and 20 deg (the start pose is known only to
   within that) and its stamps shifted after the previous pass. At each pass start the
   robot gives the start prior (its odometry pose, sigma 1 m / 20 deg), as an operator
   setting an initial pose would.
Reported per pass: relation error (Kümmerle et al. 2009) next to the mapping run's, the
time per scan update (mean, p99), how many scans had a map fix, relocalizations, and the
covariance check: the published covariances of the two ends of each relation, summed,
against the relation's real error (NEES, and the share inside the 95 % ellipse).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from frontends.scan2d import ranges_to_points  # noqa: E402
from proto.se2 import between, compose, tangent_error  # noqa: E402
from formats.carmen import OdomRecord, read_carmen  # noqa: E402
from evaluation.offline import feed
from pipelines.localization2d import LocalizationConfig, LaserLocalization  # noqa: E402
from evaluation.relations import load_relations, relation_error  # noqa: E402
from pipelines.mapping2d import LaserMapping  # noqa: E402
from service.store import SQLiteStore, read_map  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "carmen"


def _points(r, max_range):
    return ranges_to_points(r.ranges, r.angle_min, r.angle_increment, 0.0, r.range_max, r.mount, max_range)


def build_map(log, path: Path) -> tuple[Path, np.ndarray, np.ndarray]:
    """Map ``log`` with the full pipeline, save it to ``path``; (path, written stamps, poses)."""
    pipe = LaserMapping(Path(path).stem)
    written = [r.stamp_written for r, _, _ in feed(pipe, log.records)]
    _, poses = pipe.trajectory()
    path = Path(path)
    if path.exists():
        path.unlink()
    with SQLiteStore(path, pipe.name) as store:
        store.write_map(pipe.snapshot())
    np.savez(path.with_suffix(".traj.npz"), written=np.asarray(written), poses=poses)
    return path, np.asarray(written), poses


def perturbation(rng, max_xy: float = 1.0, max_theta: float = np.radians(20.0)) -> np.ndarray:
    r = max_xy * np.sqrt(rng.uniform())
    a = rng.uniform(0, 2 * np.pi)
    return np.array([r * np.cos(a), r * np.sin(a), rng.uniform(-max_theta, max_theta)])


def localize_passes(map_path: Path, log, passes: int, seed: int, config: LocalizationConfig | None = None):
    """Feed the log ``passes`` times to one LaserLocalization; per-pass results."""
    rng = np.random.default_rng(seed)
    t_load = time.perf_counter()
    pipe = LaserLocalization("loc", read_map(map_path), config)
    load_s = time.perf_counter() - t_load
    span = log.records[-1].stamp - log.records[0].stamp + 10.0
    out = []
    sigma = np.array([1.0, 1.0, np.radians(20.0)])
    for p in range(passes):
        T = perturbation(rng)
        shift = p * span
        first = True
        written, ms, covs, fixed = [], [], [], []
        t_pass, c_pass = time.perf_counter(), time.process_time()
        for r in log.records:
            if isinstance(r, OdomRecord):
                pipe.add_odometry(r.stamp + shift, compose(T, np.array([r.x, r.y, r.theta])))
                continue
            odom = compose(T, np.asarray(r.odom, float))
            if first and p > 0:
                pipe.set_start(odom, np.diag(np.square(sigma)))
            first = False
            o = pipe.add_scan(r.stamp + shift, _points(r, pipe.config.laser.max_range), odom)
            written.append(r.stamp_written)
            ms.append(o.processing_ms)
            covs.append(o.covariance)
            fixed.append(pipe.localized)
        wall, cpu = time.perf_counter() - t_pass, time.process_time() - c_pass
        stamps, poses = pipe.trajectory()
        n = len(written)
        out.append({"pass": p + 1, "perturbation": T.tolist(), "written": np.asarray(written),
                    "poses": poses[-n:], "covs": np.asarray(covs), "ms": np.asarray(ms), "wall_s": wall,
                    "cpu_ms_per_scan": 1e3 * cpu / max(n, 1),
                    "fixed": float(np.mean(fixed)), "relocalizations": pipe.relocalizations,
                    "window": len(pipe.window), "map_matches": pipe.map_matches})
    return pipe, out, load_s


def _between_jacobian(a, b, h: float = 1e-6) -> np.ndarray:
    """d tangent(between(a, b)) / d (a, b) in world-additive coordinates, numerically."""
    base = between(a, b)
    J = np.zeros((3, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        J[:, k] = -tangent_error(base, between(a + d[:3], b + d[3:])) / h
    return J


def covariance_check(written, poses, covs, rel) -> dict:
    """NEES of each relation's error under the sum of its two ends' published covariances
    (world frame, carried into the relation's frame). Honest: mean near 3, ~95 % inside."""
    idx = {round(float(t), 6): i for i, t in enumerate(written)}
    nees = []
    for t1, t2, dx, dy, dth in rel:
        i, j = idx.get(round(t1, 6)), idx.get(round(t2, 6))
        if i is None or j is None:
            continue
        a, b = poses[i], poses[j]
        est = between(a, b)
        err = tangent_error(est, np.array([dx, dy, dth]))
        J = _between_jacobian(a, b)  # world-additive (a, b) -> est's tangent
        S = J @ np.block([[covs[i], np.zeros((3, 3))], [np.zeros((3, 3)), covs[j]]]) @ J.T
        nees.append(float(err @ np.linalg.solve(S, err)))
    nees = np.asarray(nees)
    return {"relations": int(len(nees)), "nees_mean": float(nees.mean()), "nees_median": float(np.median(nees)),
            "inside_95": float(np.mean(nees < 7.815))}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--log", default="intel")
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--map", type=Path, default=None, help="map file (default: /tmp/zenloc-<log>[-N s].zlmap, "
                                                           "built when missing)")
    ap.add_argument("--rebuild", action="store_true")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    log = read_carmen(DATA / f"{a.log}.clf.bz2", max_seconds=a.seconds)
    rel = load_relations(DATA / f"{a.log}.relations")
    path = a.map or Path(f"/tmp/zenloc-{a.log}{'' if a.seconds is None else f'-{a.seconds:g}s'}.zlmap")
    if a.rebuild or not path.exists() or not path.with_suffix(".traj.npz").exists():
        t = time.perf_counter()
        build_map(log, path)
        print(f"mapped {a.log} in {time.perf_counter() - t:.0f} s -> {path}")
    saved = np.load(path.with_suffix(".traj.npz"))
    written, poses = saved["written"], saved["poses"]
    s = np.round(written, 6)
    rel = rel[np.isin(np.round(rel[:, 0], 6), s) & np.isin(np.round(rel[:, 1], 6), s)]
    e_map = relation_error(written, poses, rel)
    print(f"mapping run: {e_map.row()}")
    pipe, passes, load_s = localize_passes(path, log, a.passes, a.seed)
    print(f"map loaded in {load_s:.1f} s ({len(pipe.map)} reference scans)")
    rows = []
    for r in passes:
        e = relation_error(r["written"], r["poses"], rel)
        cc = covariance_check(r["written"], r["poses"], r["covs"], rel)
        row = {"pass": r["pass"], "trans_m": float(e.trans.mean()), "trans_std": float(e.trans.std()),
               "rot_deg": float(e.rot_deg.mean()), "rot_std": float(e.rot_deg.std()),
               "ratio_to_mapping": float(e.trans.mean() / e_map.trans.mean()),
               "ms_mean": float(r["ms"].mean()), "ms_p99": float(np.percentile(r["ms"], 99)),
               "cpu_ms_per_scan": r["cpu_ms_per_scan"], "wall_s": r["wall_s"], "scans_fixed": r["fixed"], "relocalizations": r["relocalizations"],
               "window": r["window"], "perturbation": r["perturbation"], **cc}
        rows.append(row)
        print(json.dumps(row))
    flat = rows[-1]["ms_mean"] / rows[0]["ms_mean"]
    flat_cpu = rows[-1]["cpu_ms_per_scan"] / rows[0]["cpu_ms_per_scan"]
    print(f"time per update, last pass / first: {flat:.2f} (wall), {flat_cpu:.2f} (CPU, whole process)")
    res = {"mapping": {"trans_m": float(e_map.trans.mean()), "rot_deg": float(e_map.rot_deg.mean())},
           "passes": rows, "time_ratio": flat, "cpu_time_ratio": flat_cpu, "map_load_s": load_s}
    if a.json:
        a.json.write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
