"""The three real nodding-laser scans (../shared/data/nodding3d, 3DTK sample data) registered
from their odometry poses, beside 3DTK's own registration (slam6d ICP, the .frames files).

    .venv/bin/python benchmarks/bench_nodding3d.py [--markdown]

Each scan is registered to the previous one (6 DoF: these are stop-and-go scans, not a
ground-locked drive). Reported per pair and method: the difference to 3DTK's relative
pose (translation, rotation), the point-to-plane residual RMS against the previous scan
and the overlap it is measured over, and the time. 3DTK's result is a reference, not
ground truth: where the two differ, the residual says which explains the points better.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from report import print_table  # noqa: E402

from frontends.registration3d import RigidConfig, point_to_plane_rms, register_rigid  # noqa: E402
from formats.uos import read_uos_frames, read_uos_points, read_uos_pose  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "nodding3d"


def difference(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    d = np.linalg.inv(A) @ B
    return float(np.linalg.norm(d[:3, 3])), float(np.degrees(np.linalg.norm(Rotation.from_matrix(d[:3, :3]).as_rotvec())))


def load(data: Path = DATA):
    n = len(sorted(data.glob("scan*.3d")))
    points = [read_uos_points(data / f"scan{i:03d}.3d") for i in range(n)]
    odom = [read_uos_pose(data / f"scan{i:03d}.pose") for i in range(n)]
    ref = [read_uos_frames(data / f"scan{i:03d}.frames")[-1] for i in range(n)]
    return points, odom, ref


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args()
    points, odom, ref = load()
    rows = []
    for i in range(1, len(points)):
        a, b = points[i - 1], points[i]
        guess = np.linalg.inv(odom[i - 1]) @ odom[i]
        reference = np.linalg.inv(ref[i - 1]) @ ref[i]
        surf = register_rigid(a, b, guess, RigidConfig(refine=False))
        full = register_rigid(a, b, guess)
        for name, T, secs in (("odometry", guess, 0.0), ("3DTK slam6d", reference, float("nan")),
                              ("zenloc surfels", surf.transform, surf.seconds),
                              ("zenloc surfels + GICP", full.transform, full.seconds)):
            dt, dr = difference(reference, T)
            rms, overlap = point_to_plane_rms(a, b, T)
            rows.append((f"scan{i - 1:03d} <- scan{i:03d}", name, f"{dt * 100:.1f} cm, {dr:.2f} deg",
                         f"{rms * 1000:.1f} mm ({overlap * 100:.0f} %)", "-" if not np.isfinite(secs) else f"{secs:.2f} s"))
    print_table(["pair", "method", "vs 3DTK", "point-to-plane RMS (overlap)", "time"], rows, args.markdown)


if __name__ == "__main__":
    main()
