"""Z-locked registration of turntable scans (issue 6) and 6-DoF GICP on the Stanford bunny.

    .venv/bin/python benchmarks/bench_registration.py [--markdown] [--pairs 30] [--rendered 20]
    .venv/bin/python benchmarks/bench_registration.py --only register [--turns 2] [--crops 1] [--markdown]

Sections (one table each):
  rooms     synthetic rooms of tests/test_registration_zlock.py (slab ray casting, 1 cm range
            noise, speckle, cleaned): second scan 0.3-0.6 m and 10-30 deg away, odometry with
            the seed's drift (0.5 %, 0.7 %) and a 5 cm / 3 deg slip. Methods: odometry alone,
            register_zlock (se2 Gauss-Newton, default), register_zlock method="project"
            (6-DoF open3d GICP runs projected to SE(2)), free 6-DoF GICP projected once.
            NEES: mean over the accepted pairs (3 is consistent), for the default 'gicp'
            covariance and the 'open3d' one (both with covariance_scale 2.5).
  tilted    the same pairs with a table top tilted 10 deg in the second scan only; the
            6-DoF column is the tilt (roll / pitch / z) free GICP put into its result.
  rendered  tests/render_tri.py's flat_scene (two rooms, mirror, shiny mat, cables): points
            from the renderer's truth (exact) and from triangulated stripes
            (frontends/triangulation.py, 0.2 px sub-pixel jitter), every 8th row (the seed's
            squash factor), 320 turntable steps, within 3 m, cleaned.
  bunny     bun045 / bun090 onto bun000 / bun045 against bun.conf, from identity, from the
            turntable angle of the file names (centroids matched), and from FPFH + RANSAC.
  register  what ``zenloc register A B`` does (frontends/cloud_registration.register_clouds, no guess): every
            ordered pair of bun000 / bun045 / bun090 from the identity, each also with the
            source turned and moved at random (--turns per pair), against bun.conf: error,
            success or the reason, the quality numbers, wall and CPU time. Then cases that
            must come out FAILED or right: 50 mm crops of one scan against another (--crops
            per pair, turned at random; a crop covers a small part of the target), a sphere,
            a far-shifted half, a plane. "wrong + ok" counts wrong answers reported as good.
            Last, the gates' margin: point-to-plane ICP (register_global's two stages) from
            --minima random starts per pair (random rotation, centroids matched within 2 cm),
            the wrong minima's best sharpness and overlap against the right ones' worst.
Times are wall clock (and process CPU) on a shared 2-core machine.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from report import print_table  # noqa: E402

from frontends.cloud_clean import remove_outliers  # noqa: E402
from frontends.registration3d import (ZLockConfig, project_se2, register_gicp, register_zlock, se2_matrix)  # noqa: E402
from proto.se2 import between, tangent_error  # noqa: E402
from tests.test_registration_zlock import (BUNNY_PAIRS, errors, odometry_guess, pose_difference,  # noqa: E402
                                           read_bunny, read_conf, room_pair, turntable_guess)

DATA = ROOT.parent / "shared" / "data" / "registration"
GICP6_DISTANCES = (0.5, 0.25, 0.1)


def _stats(errs: list[tuple[float, float]], secs: list[float]) -> list[str]:
    e = np.array(errs).reshape(-1, 2)
    if not len(e):
        return ["-", "-", "-"]
    return [f"{np.median(e[:, 0]) * 1000:.2f} / {np.percentile(e[:, 0], 90) * 1000:.2f} mm",
            f"{np.median(e[:, 1]):.3f} / {np.percentile(e[:, 1], 90):.3f} deg",
            f"{np.median(secs):.2f} s" if secs else "-"]


def _nees(r, truth) -> float:
    e = tangent_error(r.delta, truth)
    return float(e @ np.linalg.solve(r.covariance, e))


def _zlock_rows(name: str, pairs, extra_6dof=None) -> list[list[str]]:
    """One row per method over the pairs (source, target, truth, guess)."""
    rows = []
    odo = [errors(g, t) for _, _, t, g in pairs]
    rows.append([name, "odometry", str(len(pairs)), *_stats(odo, []), "-", "-"])
    for method in ("se2", "project"):
        errs, secs, fall, nees, nees_o3d = [], [], 0, [], []
        for s, tg, t, g in pairs:
            r = register_zlock(s, tg, g, ZLockConfig(method=method))
            errs.append(errors(r.delta, t))
            secs.append(r.seconds)
            fall += r.used_odometry
            if not r.used_odometry:
                nees.append(_nees(r, t))
                if method == "se2":
                    nees_o3d.append(_nees(register_zlock(s, tg, g, ZLockConfig(covariance="open3d")), t))
        n = f"{np.mean(nees):.2f}" + (f" (open3d {np.mean(nees_o3d):.1f})" if nees_o3d else "")
        rows.append([name, f"zlock {method}", str(len(pairs)), *_stats(errs, secs), str(fall), n])
    errs, secs, tilt = [], [], []
    for s, tg, t, g in pairs:
        t0 = time.perf_counter()
        T, _, _ = register_gicp(s, tg, se2_matrix(g), distances=GICP6_DISTANCES, voxel=0.05)
        secs.append(time.perf_counter() - t0)
        errs.append(errors(project_se2(T), t))
        tilt.append((np.degrees(np.arccos(np.clip(T[2, 2], -1, 1))), abs(T[2, 3])))
    tilt = np.array(tilt)
    rows.append([name, "6-DoF GICP, projected", str(len(pairs)), *_stats(errs, secs), "-",
                 f"tilt {np.median(tilt[:, 0]):.3f} / {tilt[:, 0].max():.3f} deg, "
                 f"z {np.median(tilt[:, 1]) * 1000:.2f} mm"])
    return rows


def _rendered_pairs(n: int, seed: int = 0):
    """(source, target, truth, guess) pairs in render_tri's flat, points from truth and from stripes."""
    from frontends.triangulation import ScannerConfig, to_scanner_frame, triangulate
    from tests.render_tri import flat_scene, scan

    cfg = ScannerConfig()
    rng = np.random.default_rng(seed)
    truth_pairs, tri_pairs = [], []
    while len(truth_pairs) < n:
        scene = flat_scene(len(truth_pairs))
        a = np.array([*rng.uniform([0.4, 0.4], [7.7, 2.6]), rng.uniform(-np.pi, np.pi)])
        h = rng.uniform(-np.pi, np.pi)
        b = a + [*(rng.uniform(0.3, 0.6) * np.array([np.cos(h), np.sin(h)])),
                 np.radians(rng.uniform(10, 30)) * rng.choice([-1, 1])]
        path = a[:2] + np.linspace(0, 1, 9)[:, None] * (b[:2] - a[:2])     # driven, not through a wall
        if not scene.free(path).all():
            continue
        clouds = []
        for k, pose in enumerate((b, a)):
            exact, tri = [], []
            for theta, st, tr in scan(scene, pose, steps=320, images=False, jitter=0.2,
                                      seed=10 * len(truth_pairs) + k):
                rows = np.arange(0, len(st.iv), 8)
                p = tr.scanner[rows]
                exact.append(p[np.isfinite(p).all(1)])
                iu = st.iu[rows]
                ok = np.isfinite(iu)
                tri.append(to_scanner_frame(triangulate(iu[ok], st.iv[rows][ok], cfg), theta, cfg))
            clouds.append([remove_outliers(c[np.hypot(c[:, 0], c[:, 1]) < 3.0])[0]
                           for c in (np.vstack(exact), np.vstack(tri))])
        truth = between(a, b)
        guess = odometry_guess(truth, rng)
        truth_pairs.append((clouds[0][0], clouds[1][0], truth, guess))
        tri_pairs.append((clouds[0][1], clouds[1][1], truth, guess))
    return truth_pairs, tri_pairs


def _fpfh_ransac(source: np.ndarray, target: np.ndarray, voxel: float = 0.004) -> np.ndarray:
    import open3d as o3d

    reg = o3d.pipelines.registration
    feats = []
    for p in (source, target):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).voxel_down_sample(voxel)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        feats.append((pc, reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel,
                                                                                              max_nn=100))))
    (ps, fs), (pt, ft) = feats
    r = reg.registration_ransac_based_on_feature_matching(
        ps, pt, fs, ft, True, 1.5 * voxel, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    return np.asarray(r.transformation)


def _bunny_rows() -> list[list[str]]:
    import open3d as o3d

    o3d.utility.random.seed(1)
    conf = read_conf(DATA / "bun.conf")
    clouds = {name: read_bunny(DATA / name) for name in conf}
    rows = []
    for src, tgt, deg in BUNNY_PAIRS:
        truth = np.linalg.inv(conf[tgt]) @ conf[src]
        for start in ("identity", "turntable angle", "FPFH + RANSAC"):
            t0 = time.perf_counter()
            guess = (np.eye(4) if start == "identity" else turntable_guess(clouds[src], clouds[tgt], deg)
                     if start == "turntable angle" else _fpfh_ransac(clouds[src], clouds[tgt]))
            T, fit, _ = register_gicp(clouds[src], clouds[tgt], guess)
            secs = time.perf_counter() - t0
            (gt, gr), (dt, dr) = pose_difference(truth, guess), pose_difference(truth, T)
            rows.append([f"{src[:6]} -> {tgt[:6]}", start, f"{gt * 1000:.1f} mm, {gr:.1f} deg",
                         f"{dt * 1000:.2f} mm, {dr:.3f} deg", f"{fit:.2f}", f"{secs:.2f} s"])
    return rows


REGISTER_OK = (0.002, 0.5)      # m, deg: the target (tests/test_registration_zlock.py's bunny tolerances)


def _register_row(label: str, start: str, source, target, truth) -> tuple[list[str], bool, bool, float, float]:
    """One register_clouds run from the identity: (row, right, success, NEES or nan, wall s)."""
    from frontends.cloud_registration import register_clouds

    t0, c0 = time.perf_counter(), time.process_time()
    reg = register_clouds(source, target)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    q = reg.quality
    nees, value = "-", float("nan")
    if truth is None:
        err, right = "(no true pose)", False
    else:
        dt, dr = pose_difference(truth, reg.transform)
        err, right = f"{dt * 1000:.2f} mm, {dr:.2f} deg", dt <= REGISTER_OK[0] and dr <= REGISTER_OK[1]
        if reg.success:
            value = _nees6(reg.transform, truth, reg.covariance)
            nees = f"{value:.1f}"
    verdict = ("right" if right else "wrong") + (" + ok" if reg.success else " + FAILED")
    row = [label, start, err, verdict, reg.reason or "-",
           f"{100 * q['overlap_source']:.0f} / {100 * q['overlap_target']:.0f} %", f"{100 * q['sharpness']:.0f} %",
           f"{q['rmse'] / q['spacing']:.2f}", f"{q['agreement']}/{q['hypotheses']}", f"{100 * q['runner_up']:.0f} %",
           f"{q['sigma'] * 1000:.3f} mm", nees, f"{wall:.1f} s ({cpu:.1f} s CPU)"]
    return row, right, reg.success, value, wall


def _nees6(estimate: np.ndarray, truth: np.ndarray, cov: np.ndarray) -> float:
    """The error exp(xi) = estimate truth^-1 (left tangent about the target's origin, rotation
    first: the covariance's frame) squared in the covariance; 6 is consistent."""
    from scipy.spatial.transform import Rotation

    d = estimate @ np.linalg.inv(truth)
    xi = np.concatenate([Rotation.from_matrix(d[:3, :3]).as_rotvec(), d[:3, 3]])
    return float(xi @ np.linalg.solve(cov, xi))


def _random_turn(rng) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-0.2, 0.2, 3)
    return T


def _register_rows(turns: int, crops: int, seed: int = 0) -> tuple[list[list[str]], list[list[str]], str]:
    conf = read_conf(DATA / "bun.conf")
    clouds = {name: read_bunny(DATA / name) for name in conf}
    rng = np.random.default_rng(seed)
    names = sorted(clouds)
    pairs, hard = [], []
    counts = {"right + ok": 0, "right + FAILED": 0, "wrong + ok": 0, "wrong + FAILED": 0}
    nees, walls = [], []
    for src in names:
        for tgt in names:
            if src == tgt:
                continue
            truth = np.linalg.inv(conf[tgt]) @ conf[src]
            label = f"{src[:6]} -> {tgt[:6]}"
            runs = [("identity", clouds[src], truth)]
            for k in range(turns):
                T = _random_turn(rng)
                runs.append((f"turned {k + 1}", clouds[src] @ T[:3, :3].T + T[:3, 3], truth @ np.linalg.inv(T)))
            for start, source, tr in runs:
                row, right, ok, n, wall = _register_row(label, start, source, clouds[tgt], tr)
                pairs.append(row)
                nees.append(n)
                walls.append(wall)
                counts[("right" if right else "wrong") + (" + ok" if ok else " + FAILED")] += 1
            for k in range(crops):
                p = clouds[src]
                crop = p[np.linalg.norm(p - p[rng.integers(len(p))], axis=1) < 0.05]
                T = _random_turn(rng)
                row, right, ok, _, _ = _register_row(label, f"50 mm crop {k + 1} ({len(crop)} pts), turned",
                                               crop @ T[:3, :3].T + T[:3, 3], clouds[tgt], truth @ np.linalg.inv(T))
                hard.append(row)
                counts[("right" if right else "wrong") + (" + ok" if ok else " + FAILED")] += 1
    bun = clouds["bun000.ply"]
    v = rng.normal(size=(30_000, 3))
    sphere = bun.mean(axis=0) + 0.06 * v / np.linalg.norm(v, axis=1, keepdims=True)
    left = bun[:, 0] < np.median(bun[:, 0])
    plane = np.c_[rng.uniform(-0.05, 0.05, (20_000, 2)), np.zeros(20_000)]
    for label, source, target in (("sphere -> bun000", sphere, bun), ("bun000 -> sphere", bun, sphere),
                                  ("bun000 left half -> right half + 0.5 m", bun[left], bun[~left] + [0.5, 0, 0]),
                                  ("plane -> bun000", plane, bun)):
        row, right, ok, _, _ = _register_row(label, "identity", source, target, None)
        hard.append(row)
        counts["wrong + ok" if ok else "wrong + FAILED"] += 1
    summary = (", ".join(f"{k}: {v}" for k, v in counts.items()) + f"; whole-scan pairs: mean NEES "
               f"{np.nanmean(nees):.1f} (6 is consistent), wall time median {np.median(walls):.1f} s, max "
               f"{np.max(walls):.1f} s")
    return pairs, hard, summary


def _minima_rows(starts: int, seed: int = 5) -> list[list[str]]:
    from scipy.spatial.transform import Rotation

    import frontends.registration3d as r3

    cfg = r3.GlobalConfig()
    conf = read_conf(DATA / "bun.conf")
    prepared = {name: r3._prepare_cloud(read_bunny(DATA / name), cfg) for name in conf}
    rng = np.random.default_rng(seed)
    rows = []
    for src in sorted(prepared):
        for tgt in sorted(prepared):
            if src == tgt:
                continue
            a, b = prepared[src], prepared[tgt]
            sp, sc = max(a.work.spacing, b.work.spacing), max(a.coarse.spacing, b.coarse.spacing)
            truth = np.linalg.inv(conf[tgt]) @ conf[src]
            right, wrong = [], []
            for _ in range(starts):
                T = np.eye(4)
                T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
                T[:3, 3] = b.work.points.mean(0) - T[:3, :3] @ a.work.points.mean(0) + rng.normal(0, 0.02, 3)
                T, _, _ = r3._icp(a.coarse, b.coarse, T, [k * sc for k in cfg.coarse_distances], cfg.iterations,
                                  cfg.tolerance * sc)
                T, _, _ = r3._icp(a.work, b.work, T, [k * sp for k in cfg.refine_distances], cfg.refine_iterations,
                                  cfg.tolerance * sp)
                q = r3._quality(a.work, b.work, T, cfg.inlier_distance * sp, cfg.region)
                dt, dr = pose_difference(truth, T)
                ok = dt <= REGISTER_OK[0] and dr <= REGISTER_OK[1]
                (right if ok else wrong).append((q.sharpness, min(q.overlap_source, q.overlap_target)))
            w, r = np.array(wrong).reshape(-1, 2), np.array(right).reshape(-1, 2)
            rows.append([f"{src[:6]} -> {tgt[:6]}", str(starts), str(len(r)), str(len(w)),
                         f"{100 * w[:, 0].max():.0f} %" if len(w) else "-",
                         f"{100 * w[:, 1].max():.0f} %" if len(w) else "-",
                         f"{100 * r[:, 0].min():.0f} %" if len(r) else "-",
                         f"{100 * r[:, 1].min():.0f} %" if len(r) else "-"])
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--markdown", action="store_true")
    ap.add_argument("--pairs", type=int, default=30, help="synthetic room pairs (and tilted-table pairs)")
    ap.add_argument("--rendered", type=int, default=20, help="rendered flat pairs (0: skip)")
    ap.add_argument("--only", choices=["register"], help="just this section")
    ap.add_argument("--turns", type=int, default=2, help="register: randomly turned sources per pair")
    ap.add_argument("--crops", type=int, default=1, help="register: 50 mm crops per pair")
    ap.add_argument("--minima", type=int, default=30, help="register: random ICP starts per pair (0: skip)")
    args = ap.parse_args()
    if args.only == "register":
        head = ["pair", "start", "error vs bun.conf", "verdict", "reason", "overlap source / target",
                "sharpness", "RMSE / spacing", "agreement", "runner-up", "1-sigma", "NEES", "time"]
        pairs, hard, summary = _register_rows(args.turns, args.crops)
        print_table(head, pairs, args.markdown)
        print()
        print_table(head, hard, args.markdown)
        print()
        print(summary)
        if args.minima:
            print()
            print_table(["pair", "starts", "right", "wrong", "wrong: best sharpness", "wrong: best overlap (min of "
                         "both)", "right: worst sharpness", "right: worst overlap"], _minima_rows(args.minima),
                        args.markdown)
        return
    head = ["scans", "method", "pairs", "position median / p90", "heading median / p90", "time (median)",
            "fallbacks", "NEES mean"]
    seeds = range(200, 200 + args.pairs)
    rows = _zlock_rows("synthetic rooms", [room_pair(s) for s in seeds])
    rows += _zlock_rows("tilted table (2nd scan)", [room_pair(s, tilted_table_source=10.0) for s in seeds])
    if args.rendered:
        exact, tri = _rendered_pairs(args.rendered)
        rows += _zlock_rows("rendered flat, truth points", exact)
        rows += _zlock_rows("rendered flat, triangulated", tri)
    print_table(head, rows, args.markdown)
    print()
    print_table(["pair", "start", "start error", "GICP vs bun.conf", "fitness", "time"], _bunny_rows(), args.markdown)


if __name__ == "__main__":
    main()
