"""Plane segmentation of spinning-laser sweeps (Achim, section 2): voxel features plus
probabilistic region growing against the RANSAC baseline, on simulated sweeps of flat().

    .venv/bin/python benchmarks/bench_planes.py [--sweeps 24] [--mode static|drive] [--markdown]

Sweeps: ``static`` casts each sweep from a robot standing still at poses spread along one
lap of tour(flat()) (no motion distortion); ``drive`` drives the lap slowly (default
0.05 m/s, 0.03 rad/s: up to 7 cm and 2.4 deg of motion within a sweep, not undone) and
takes evenly spaced sweeps of it, the truth pose at mid-sweep. Points are
in base_link (origin on the floor); normals are oriented towards the laser's mount.

Per sweep and method: wall time (region growing: voxel_features + segment_planes, and
each alone; RANSAC: ransac_planes on the raw points) and, against scene.planes() put in
the sweep's frame by its truth pose (touching coplanar faces joined: plane_quality):

* planes: planes returned;
* coverage: share of the points on the true surfaces seen (>= --min-truth-points points)
  that lie in the one segmented plane covering most of them (point-weighted);
* found: share of those surfaces with coverage >= 0.5; fragments: planes per found surface;
* purity: share of the segmented planes' points on their matched surface (point-weighted);
* angle / offset: normal and offset error of each plane against its matched surface.

Timings are of a machine shared with other jobs (2 cores), single process; open3d's RANSAC
uses every core it can get (its CPU time is reported beside the wall time).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from frontends.planes import RegionGrowConfig, plane_quality, ransac_planes, segment_planes  # noqa: E402
from frontends.spin_geometry import from_message  # noqa: E402
from frontends.voxel_features import voxel_features  # noqa: E402
from tests.sim3d import flat, simulate_drive, simulate_sweep, tour, trajectory  # noqa: E402


def pose_matrix(pose) -> np.ndarray:
    """base_link -> world of a planar pose (x, y, theta)."""
    x, y, th = pose
    T = np.eye(4)
    T[:2, :2] = [[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]
    T[:2, 3] = x, y
    return T


def sweeps(scene, n: int, mode: str, seed: int, speed: float = 0.05, turn_rate: float = 0.03):
    """(message, truth pose (x, y, theta)) of n sweeps."""
    wp = tour(scene, passes=1)
    if mode == "static":
        traj = trajectory(wp)
        idx = np.linspace(0, len(traj) - 1, n).round().astype(int)
        return [(simulate_sweep(scene, tuple(traj[i]), seed=seed + k, seq=k), traj[i]) for k, i in enumerate(idx)]
    drive = simulate_drive(scene, wp, speed=speed, turn_rate=turn_rate, seed=seed)
    idx = np.linspace(0, len(drive.sweeps) - 1, n).round().astype(int)
    return [(drive.sweeps[i], drive.truth_at(float(np.mean(drive.sweeps[i].line_stamps)))) for i in idx]


def summarize(rows: list[dict]) -> dict:
    t = np.array([r["seconds"] for r in rows])
    cpu = np.array([r["cpu"] for r in rows])
    seen = np.concatenate([r["q"].truth_points[r["q"].seen] for r in rows])
    cov = np.concatenate([r["q"].coverage[r["q"].seen] for r in rows])
    frag = np.concatenate([r["q"].fragments[r["q"].seen][r["q"].coverage[r["q"].seen] >= 0.5] for r in rows])
    pts = np.concatenate([r["plane_points"] for r in rows]).astype(float)
    pur = np.concatenate([np.nan_to_num(r["q"].purity) for r in rows])
    ang = np.concatenate([r["q"].angle_deg[r["q"].match >= 0] for r in rows])
    off = np.concatenate([r["q"].offset_err[r["q"].match >= 0] for r in rows])
    out = dict(median=float(np.median(t)), p90=float(np.percentile(t, 90)), cpu=float(np.median(cpu)),
               planes=float(np.median([r["planes"] for r in rows])),
               coverage=float((cov * seen).sum() / seen.sum()), found=float(np.mean(cov >= 0.5)),
               fragments=float(frag.mean()) if frag.size else float("nan"),
               purity=float((pur * pts).sum() / pts.sum()) if pts.size else float("nan"),
               unmatched=int(sum((r["q"].match < 0).sum() for r in rows)),
               angle_median=float(np.median(ang)), angle_p90=float(np.percentile(ang, 90)),
               angle_max=float(ang.max()), offset_median=float(np.median(off)),
               offset_p90=float(np.percentile(off, 90)), surfaces=int(seen.size))
    for key in ("features", "segment"):
        if key in rows[0]:
            v = np.array([r[key] for r in rows])
            out[key] = (float(np.median(v)), float(np.percentile(v, 90)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sweeps", type=int, default=24)
    ap.add_argument("--mode", choices=("static", "drive"), default="static")
    ap.add_argument("--speed", type=float, default=0.05, help="drive mode: m/s")
    ap.add_argument("--turn-rate", type=float, default=0.03, help="drive mode: rad/s")
    ap.add_argument("--seed", type=int, default=0, help="scene (furniture) and sweep noise seed")
    ap.add_argument("--voxel", type=float, default=0.3)
    ap.add_argument("--ransac-distance", type=float, default=0.03)
    ap.add_argument("--ransac-iterations", type=int, default=1000)
    ap.add_argument("--ransac-max-planes", type=int, default=15)
    ap.add_argument("--ransac-min-points", type=int, default=300)
    ap.add_argument("--no-ransac", action="store_true")
    ap.add_argument("--min-truth-points", type=int, default=300,
                    help="true surfaces with fewer points in a sweep are not counted as seen")
    ap.add_argument("--min-extent", type=float, default=0.5,
                    help="true surfaces narrower than this (m; table edges, shelf boards) are not counted as seen")
    ap.add_argument("--nonplanar", action="store_true",
                    help="also run region growing with grow_nonplanar (non-planar voxels on the plane join)")
    ap.add_argument("--markdown", action="store_true", help="print the summary as a markdown table")
    args = ap.parse_args()

    scene = flat(args.seed)
    truth = scene.planes()
    t0 = time.perf_counter()
    data = sweeps(scene, args.sweeps, args.mode, args.seed, args.speed, args.turn_rate)
    print(f"simulated {len(data)} {args.mode} sweeps of flat({args.seed}) in {time.perf_counter() - t0:.1f} s",
          file=sys.stderr)
    variants = {"region growing": {}}
    if args.nonplanar:
        variants["region growing + non-planar voxels"] = dict(grow_nonplanar=True)
    methods: dict[str, list[dict]] = {name: [] for name in variants}
    if not args.no_ransac:
        methods["RANSAC (open3d)"] = []
    n_points = []
    segment_planes(voxel_features(from_message(data[0][0]).points, args.voxel))   # warm-up (imports, caches)
    for k, (msg, pose) in enumerate(data):
        pts = from_message(msg).points
        n_points.append(len(pts))
        view = msg.mount.matrix()[:3, 3]
        T = pose_matrix(pose)
        line = f"sweep {k:2d}: {len(pts)} points"
        for name, extra in variants.items():
            cfg = RegionGrowConfig(viewpoint=tuple(view), seed=k, **extra)
            c0, w0 = time.process_time(), time.perf_counter()
            f = voxel_features(pts, args.voxel)
            w1 = time.perf_counter()
            seg = segment_planes(f, cfg)
            w2, c2 = time.perf_counter(), time.process_time()
            q = plane_quality(pts, seg.point_labels(f.point_voxel), seg.planes, truth, pose=T,
                              min_truth_points=args.min_truth_points, min_extent=args.min_extent)
            methods[name].append(dict(seconds=w2 - w0, cpu=c2 - c0, features=w1 - w0, segment=w2 - w1,
                                      planes=len(seg.planes), q=q,
                                      plane_points=np.array([p.n_points for p in seg.planes])))
            line += f", {name} {1e3 * (w2 - w0):.1f} ms ({len(seg.planes)} planes)"
        if not args.no_ransac:
            c0 = time.process_time()
            rs = ransac_planes(pts, distance=args.ransac_distance, iterations=args.ransac_iterations,
                               max_planes=args.ransac_max_planes, min_points=args.ransac_min_points,
                               voxel_size=args.voxel, seed=k, viewpoint=view)
            cpu = time.process_time() - c0
            q = plane_quality(pts, rs.labels, rs.planes, truth, pose=T, min_truth_points=args.min_truth_points,
                              min_extent=args.min_extent)
            methods["RANSAC (open3d)"].append(dict(seconds=rs.seconds, cpu=cpu, planes=len(rs.planes), q=q,
                                                   plane_points=np.array([p.n_points for p in rs.planes])))
            line += f", RANSAC {1e3 * rs.seconds:.0f} ms ({len(rs.planes)} planes)"
        print(line, file=sys.stderr)

    summary = {name: summarize(rows) for name, rows in methods.items()}
    how = "" if args.mode == "static" else f" ({args.speed} m/s, {args.turn_rate} rad/s)"
    print(f"\n{len(data)} {args.mode}{how} sweeps of flat({args.seed}), median {int(np.median(n_points))} points per sweep, "
          f"voxel {args.voxel} m; shared machine (2 cores)\n")
    for name in variants:
        rg = summary[name]
        print(f"{name}: voxel_features median {1e3 * rg['features'][0]:.1f} ms (p90 "
              f"{1e3 * rg['features'][1]:.1f}), segment_planes median {1e3 * rg['segment'][0]:.1f} ms "
              f"(p90 {1e3 * rg['segment'][1]:.1f})")
    print(f"target <= 50 ms per sweep for both (the seed: < 100 ms; its RANSAC 1.2 s); true surfaces seen: "
          f">= {args.min_truth_points} points and >= {args.min_extent} m wide\n")
    head = ["method", "s / sweep median", "p90", "CPU s median", "planes", "coverage", "surfaces found",
            "fragments", "purity", "unmatched planes", "angle err deg median / p90 / max",
            "offset err cm median / p90"]
    if args.markdown:
        print("| " + " | ".join(head) + " |")
        print("|" + "---|" * len(head))
    for name, s in summary.items():
        cells = [name, f"{s['median']:.3f}", f"{s['p90']:.3f}", f"{s['cpu']:.3f}", f"{s['planes']:.0f}",
                 f"{100 * s['coverage']:.0f} %", f"{100 * s['found']:.0f} % of {s['surfaces']}",
                 f"{s['fragments']:.2f}", f"{100 * s['purity']:.1f} %", f"{s['unmatched']}",
                 f"{s['angle_median']:.2f} / {s['angle_p90']:.2f} / {s['angle_max']:.2f}",
                 f"{100 * s['offset_median']:.2f} / {100 * s['offset_p90']:.2f}"]
        if args.markdown:
            print("| " + " | ".join(cells) + " |")
        else:
            print("  ".join(f"{h}: {c}" for h, c in zip(head, cells)))


if __name__ == "__main__":
    main()
