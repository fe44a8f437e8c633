"""Plane-based global localization on the simulated flat: success, wrong answers, time.

    nice -n 5 .venv/bin/python benchmarks/bench_plane_localize.py [--queries 40] [--seed 0]
        [--map faces|sweeps] [--scene-seed 0] [--prior SIGMA_XY]

The map is flat()'s ground-truth faces (--map faces) or the planes segmented from
static sweeps at known poses along tour() every ~0.6 m, placed at those poses and
merged (--map sweeps). Each query is one sweep from a robot standing still at a
random free pose (>= 0.4 m from any obstacle, any heading), deskewing a no-op,
segmented by segment_planes and localized with no prior (or, with --prior, with a
Gaussian prior of that position sigma and 10 deg around a pose drawn from it).

A success is wrong when it is > 0.3 m or > 5 deg off. Seconds are the localization's
alone (segmentation is reported apart), on a shared 2-core machine.

Figures (shared 2-core machine, one core):

    flat(0), faces map, no prior, 100 queries:  success 61 %, wrong 0; median 0.06 s, max 0.09 s
    flat(0), sweeps map, no prior, 100 queries: success 61 %, wrong 0; median 0.05 s, max 0.07 s
    flat(1) / (2) / (3) / (4), faces, 40 each:  success 88 / 65 / 62 / 70 %, wrong 0
    flat(0), faces map, prior 0.5 m, 100:       success 98 %, wrong 0; median 0.06 s
    flat(0), sweeps map, prior 1.0 m, 40:       success 98 %, wrong 0
    error of the correct ones: median 0.1 cm / 0.01 deg, max 0.4 cm / 0.09 deg

Every failure but two is "ambiguous": segment_planes finds 4-10 planes per sweep, mostly
the rooms' shells, and the two rooms of flat() are alike under a half turn; a prior tells
them apart.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from frontends.plane_localize import PlaneLocalizer, PlaneMap  # noqa: E402
from frontends.planes import RegionGrowConfig, segment_planes  # noqa: E402
from proto.se2 import tangent_to_world, wrap  # noqa: E402
from frontends.spin_geometry import from_message  # noqa: E402
from frontends.voxel_features import voxel_features  # noqa: E402
from tests.sim3d import FLAT_ROOMS, SpinLaser, flat, footprint_clearance, simulate_sweep, tour, trajectory  # noqa: E402

# normals towards the laser, not base_link; growing over non-planar voxels on the plane (single
# scanlines far away) finds the furniture that tells the flat's look-alike rooms apart:
# 61 % of 100 no-prior queries found without it, 81 % with it, none wrong either way
SEGMENT = RegionGrowConfig(viewpoint=SpinLaser().mount_xyz, grow_nonplanar=True)


def segment(scene, pose, seed: int):
    sp = from_message(simulate_sweep(scene, pose, seed=seed))
    t = time.perf_counter()
    planes = segment_planes(voxel_features(sp.points, 0.3), SEGMENT, np.random.default_rng(seed)).planes
    return planes, time.perf_counter() - t


def free_pose(scene, rng) -> np.ndarray:
    while True:
        room = FLAT_ROOMS[rng.integers(len(FLAT_ROOMS))]
        xy = rng.uniform(room[:2], room[2:])
        if footprint_clearance(scene, xy[None]) >= 0.4:
            return np.array([*xy, rng.uniform(-np.pi, np.pi)])


def sweep_map(scene, spacing: float = 0.6) -> PlaneMap:
    """Planes segmented from static sweeps along the tour, placed at their (true) poses."""
    path = trajectory(tour(scene, passes=1))
    keep, last = [], None
    for p in path:
        if last is None or np.hypot(*(p[:2] - last[:2])) >= spacing or abs(wrap(p[2] - last[2])) > 0.8:
            keep.append(p)
            last = p
    sweeps = [(p, segment(scene, p, 10_000 + i)[0]) for i, p in enumerate(keep)]
    return PlaneMap.from_sweeps(sweeps)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--queries", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scene-seed", type=int, default=0)
    ap.add_argument("--map", choices=("faces", "sweeps"), default="faces")
    ap.add_argument("--prior", type=float, default=None, help="position sigma of a prior (m)")
    ap.add_argument("--verbose", action="store_true")
    a = ap.parse_args()
    scene = flat(a.scene_seed)
    t = time.perf_counter()
    if a.map == "faces":
        pmap = PlaneMap.from_faces(scene.planes())
    else:
        pmap = sweep_map(scene)
    print(f"map ({a.map}): {len(pmap.planes)} planes, {len(pmap.walls)} walls, {len(pmap.flats)} flats "
          f"in {time.perf_counter() - t:.1f} s", flush=True)
    loc = PlaneLocalizer(pmap)
    rng = np.random.default_rng(a.seed)
    rows, nees = [], []
    for q in range(a.queries):
        truth = free_pose(scene, rng)
        planes, seg_s = segment(scene, truth, a.seed * 100_000 + q)
        prior = None
        if a.prior is not None:
            cov = np.diag([a.prior ** 2, a.prior ** 2, np.radians(10.0) ** 2])
            prior = (truth + rng.multivariate_normal(np.zeros(3), cov), cov)
        r = loc.localize(planes, prior)
        dxy = float(np.hypot(*(r.pose[:2] - truth[:2]))) if np.isfinite(r.pose).all() else np.inf
        dth = float(np.degrees(abs(wrap(r.pose[2] - truth[2])))) if np.isfinite(r.pose).all() else np.inf
        wrong = r.success and (dxy > 0.3 or dth > 5.0)
        if r.success and not wrong:
            B = tangent_to_world(float(r.pose[2]))
            e = np.array([*(r.pose[:2] - truth[:2]), wrap(r.pose[2] - truth[2])])
            nees.append(float(e @ np.linalg.solve(B @ r.covariance @ B.T, e)))
        rows.append((r.success, wrong, r.seconds, seg_s, dxy, dth, len(planes), r.reason))
        if a.verbose or wrong:
            verdict = "WRONG" if wrong else ("ok" if r.success else "fail")
            print(f"{q:3d} {np.round(truth, 2)} planes {len(planes):2d} {verdict} {r.seconds:.2f} s err {dxy:.3f} m {dth:.2f} deg margin {r.margin:.2f} "
                  f"explained {r.explained:.2f} coverage {r.coverage:.2f}: {r.reason}", flush=True)
    ok = np.array([x[0] for x in rows])
    wrong = np.array([x[1] for x in rows])
    secs = np.array([x[2] for x in rows])
    seg_s = np.array([x[3] for x in rows])
    good = ok & ~wrong
    err = np.array([x[4] for x in rows])[good]
    eth = np.array([x[5] for x in rows])[good]
    reasons: dict[str, int] = {}
    for x in rows:
        if not x[0]:
            key = x[7].split(":")[0].split("(")[0].strip()
            reasons[key] = reasons.get(key, 0) + 1
    print(f"\n{a.queries} queries on flat({a.scene_seed}), map {a.map}, prior {a.prior}: "
          f"success {ok.mean():.0%} ({ok.sum()}), wrong {wrong.sum()} ({wrong.mean():.0%})")
    if good.any():
        print(f"error of the correct ones: median {np.median(err) * 100:.1f} cm / {np.median(eth):.2f} deg, "
              f"max {err.max() * 100:.1f} cm / {eth.max():.2f} deg; mean NEES {np.mean(nees):.2f} (3 if consistent)")
    print(f"localization seconds: median {np.median(secs):.3f}, max {secs.max():.3f}; "
          f"segmentation median {np.median(seg_s):.3f} s (shared 2-core machine)")
    print("failures:", ", ".join(f"{k} {v}" for k, v in sorted(reasons.items(), key=lambda kv: -kv[1])) or "none")


if __name__ == "__main__":
    main()
