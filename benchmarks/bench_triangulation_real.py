"""Real camera + line-laser turntable images -> one point cloud (issue 6, shared/data/triangulation).

    .venv/bin/python benchmarks/bench_triangulation_real.py [--every 1] [--png docs/triangulation_object.png]
                                                             [--laser-plane fitted|shipped]
    .venv/bin/python benchmarks/bench_triangulation_real.py --speed   # frames/s of the seed's 972x1296 frame

640x480 webcam JPEGs of a green line laser on an object on a turntable, 1.125 deg per
step, every 4th of 320 steps (calibration set 4). Pipeline:

1. turntable: the 4 ArUco markers (DICT_4X4_50, 30 mm) of each step_num_tableK.jpg,
   one pose each (IPPE); the surface plane is the SVD plane of all marker centres, the
   axis the common centre of the circles they run on (one linear fit), the turning
   sense and rate the slope of their angle against the step number;
2. laser plane: the shipped LaserPlane4.npy does not fit these images: as shipped,
   only ~5% of the image's rays meet it in front of the camera (none near the stripe),
   and its best sign-flipped variant still lies ~22 mm (mean) off the laser line on the
   bare turntable (figures printed). It is replaced by the vertical sheet (parallel to
   the axis: the wall stripe is a vertical line) through that line, the 3D line where
   the stripe rays of the table images meet the marker plane;
3. each scan image: stripe (colour-gated brightness: the overexposed core is white),
   undistorted rays meet the laser plane -> camera frame -> turntable frame, rotated
   back by the step angle (the table turns under a fixed laser).

Evidence, judged by geometry as no model of the object exists: the bare turntable
surface of the cloud (r < 90 mm, within 5 mm of the marker plane) as a plane: RMS
residual of an SVD plane, its tilt and offset against the marker plane. The offset is
near zero by construction (the sheet was fitted on that plane); the RMS is not: a wrong
axis sweeps the laser line into a cone, stripe noise thickens it. Timings: a machine
shared with other jobs (2 cores), single process.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from frontends.triangulation import CalibratedScanner, StripeSettings, extract_stripe  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "triangulation"
STEP_DEG = 1.125
MARKER = 0.030
STEPS = tuple(range(1, 320, 4))
# Overexposed green stripe: white core in a green halo, so brightness gated by colour.
STRIPE = StripeSettings(laser_colour="green", row_step=1, threshold=100, gate=6, gate_level=15)
# The table images: bright exposure, the laser a faint thin green line.
TABLE_STRIPE = StripeSettings(laser_colour="green", row_step=1, threshold=8)


def _cv2():
    import cv2
    return cv2


def load_calibration(data: Path = DATA, set_no: int = 4):
    """(K, dist, laser plane [a b c d]) of calibration set `set_no` (numpy files from Python 2)."""
    cal = data / "calibration"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "created on Python 2" header warning
        K = np.load(cal / f"cameraCalibMatrix{set_no}.npy")
        dist = np.load(cal / f"cameraCalibDistCoeff{set_no}.npy").ravel()
        plane = np.load(cal / f"LaserPlane{set_no}.npy").ravel()
    return K, dist, plane


def read_rgb(path: Path) -> np.ndarray:
    img = _cv2().imread(str(path))
    if img is None:
        raise FileNotFoundError(path)
    return img[..., ::-1]


@dataclass(frozen=True)
class Turntable:
    origin: np.ndarray      # (3,) axis point on the surface, camera frame (OpenCV, m)
    R: np.ndarray           # (3, 3) rows: table x, y, z (up = surface normal) in the camera frame
    deg_per_step: float     # measured turning rate (signed: + = counter-clockwise about up)
    centre_rms: float       # marker centres' RMS distance from their plane (m)
    markers: int            # marker poses used

    def to_table(self, p_cam: np.ndarray, step: int, step_deg: float) -> np.ndarray:
        """Camera-frame points of scan step `step` in the frame of the table at step 1."""
        q = (p_cam - self.origin) @ self.R.T
        a = -np.sign(self.deg_per_step) * np.radians(step_deg * (step - 1))
        c, s = np.cos(a), np.sin(a)
        return np.c_[c * q[:, 0] - s * q[:, 1], s * q[:, 0] + c * q[:, 1], q[:, 2]]


def marker_centres(steps, K, dist, data: Path = DATA) -> list[tuple[int, int, np.ndarray]]:
    """(step, marker id, centre in the camera frame) of every marker seen in the table images."""
    cv2 = _cv2()
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50),
                                  cv2.aruco.DetectorParameters())
    h = MARKER / 2
    obj = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]])
    out = []
    for k in steps:
        corners, ids, _ = det.detectMarkers(cv2.imread(str(data / "scan_subset" / f"step_num_table{k}.jpg")))
        for c, i in zip(corners, [] if ids is None else ids.ravel()):
            ok, _, t = cv2.solvePnP(obj, c.reshape(4, 2), K, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
            if ok:
                out.append((k, int(i), t.ravel()))
    return out


def fit_turntable(obs) -> Turntable:
    """Plane of the marker centres, the common centre of their circles, the turning rate."""
    c = np.array([t for _, _, t in obs])
    m = c.mean(axis=0)
    n = np.linalg.svd(c - m)[2][2]
    n = -n if n[1] > 0 else n                       # up: towards the camera's -y (image up)
    e1 = np.cross(n, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    ids = sorted({i for _, i, _ in obs})
    col = {i: j for j, i in enumerate(ids)}
    x, y = (c - m) @ e1, (c - m) @ e2
    # x^2 + y^2 = 2 cx x + 2 cy y + b_i  (one centre, a radius per marker)
    A = np.zeros((len(obs), 2 + len(ids)))
    A[:, 0], A[:, 1] = 2 * x, 2 * y
    A[np.arange(len(obs)), 2 + np.array([col[i] for _, i, _ in obs])] = 1.0
    sol = np.linalg.lstsq(A, x * x + y * y, rcond=None)[0]
    origin = m + sol[0] * e1 + sol[1] * e2
    rates = []
    for i in ids:
        sel = [j for j, (_, mi, _) in enumerate(obs) if mi == i]
        if len(sel) >= 3:
            ks = np.array([obs[j][0] for j in sel], float)
            ang = np.unwrap(np.arctan2(y[sel] - sol[1], x[sel] - sol[0]))
            rates.append(np.polyfit(ks, ang, 1)[0])
    rms = float(np.sqrt(np.mean(((c - m) @ n) ** 2)))
    return Turntable(origin=origin, R=np.stack([e1, e2, n]), deg_per_step=float(np.degrees(np.median(rates))),
                     centre_rms=rms, markers=len(obs))


def table_line(steps, K, dist, table: Turntable, data: Path = DATA, r_max: float = 0.09) -> np.ndarray:
    """Laser points on the bare turntable of the table images: rays meet the marker plane."""
    sc = CalibratedScanner(K, dist, np.r_[table.R[2], -table.R[2] @ table.origin], TABLE_STRIPE)
    pts = []
    for k in steps:
        st = extract_stripe(read_rgb(data / "scan_subset" / f"step_num_table{k}.jpg"), sc.stripe)
        ok = st.valid
        p = sc.triangulate(st.iu[ok], st.rows[ok].astype(float))
        q = (p - table.origin) @ table.R.T
        pts.append(p[np.hypot(q[:, 0], q[:, 1]) < r_max])
    return np.concatenate(pts)


def vertical_sheet(line_pts: np.ndarray, up: np.ndarray, trim: float = 0.003) -> tuple[np.ndarray, float]:
    """Plane [a b c d] containing the 3D line of the points and the direction `up`; line RMS (m)."""
    keep = np.ones(len(line_pts), bool)
    for _ in range(2):                               # refit without points off the line
        c = line_pts[keep].mean(axis=0)
        d = np.linalg.svd(line_pts[keep] - c)[2][0]
        off = line_pts - c - np.outer((line_pts - c) @ d, d)
        dist = np.linalg.norm(off, axis=1)
        keep = dist < trim
    nrm = np.cross(d, up)
    nrm /= np.linalg.norm(nrm)
    return np.r_[nrm, -nrm @ c], float(np.sqrt(np.mean(dist[keep] ** 2)))


def shipped_plane_check(plane: np.ndarray, line_pts: np.ndarray, K, dist) -> dict:
    """How far the shipped laser plane is from the measured turntable line, in each sign convention."""
    n = plane[:3] / np.linalg.norm(plane[:3])
    d = plane[3] / np.linalg.norm(plane[:3])
    signs = [(sx, sy, sz) for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)]
    best = min(abs(np.mean(line_pts @ (n * s) + d)) for s in signs)
    sc = CalibratedScanner(K, dist, plane)
    u, v = np.meshgrid(np.arange(0, 640, 16.0), np.arange(0, 480, 16.0))
    front = np.isfinite(sc.triangulate(u.ravel(), v.ravel(), keep_nan=True)[:, 0]).mean()
    return {"best_offset_m": float(best), "rays_in_front": float(front)}


def reconstruct(steps, scanner: CalibratedScanner, table: Turntable, step_deg: float = STEP_DEG,
                data: Path = DATA) -> tuple[np.ndarray, float, float]:
    """(N, 4) [x y z step] in the turntable frame; seconds reading images; seconds computing."""
    out, t_read, t_comp = [], 0.0, 0.0
    for k in steps:
        t0 = time.perf_counter()
        img = read_rgb(data / "scan_subset" / f"step_num{k}.jpg")
        t1 = time.perf_counter()
        q = table.to_table(scanner.points(img), k, step_deg)
        out.append(np.c_[q, np.full(len(q), k)])
        t_read += t1 - t0
        t_comp += time.perf_counter() - t1
    return np.concatenate(out), t_read, t_comp


def surface_plane(cloud: np.ndarray, r_max: float = 0.09, band: float = 0.005, clear: float = 0.003) -> dict:
    """The bare turntable in the cloud as an SVD plane: r < r_max, |z| < band, and farther than
    `clear` (in x-y) from every point above the band (the object's walls reach down to z = 0)."""
    from scipy.spatial import cKDTree

    q = cloud[:, :3]
    disc = np.hypot(q[:, 0], q[:, 1]) < r_max
    on = disc & (np.abs(q[:, 2]) < band)
    above = q[disc & (q[:, 2] >= band), :2]
    if len(above):
        on[on] = cKDTree(above).query(q[on, :2], distance_upper_bound=clear)[0] > clear
    s = q[on]
    c = s.mean(axis=0)
    n = np.linalg.svd(s - c)[2][2]
    res = (s - c) @ n
    near = disc & (np.abs(q[:, 2]) >= band) & (np.abs(q[:, 2]) < 4 * band)
    return {"points": int(on.sum()), "near": int(near.sum()), "rms_m": float(np.sqrt(np.mean(res ** 2))),
            "p95_m": float(np.percentile(np.abs(res), 95)),
            "tilt_deg": float(np.degrees(np.arccos(abs(n[2])))), "offset_m": float(c[2])}


def setup(steps, data: Path = DATA, laser_plane: str = "fitted"):
    """Calibration, turntable, laser plane and scanner for the given steps."""
    K, dist, shipped = load_calibration(data)
    table = fit_turntable(marker_centres(steps, K, dist, data))
    line = table_line(steps, K, dist, table, data)
    plane, line_rms = vertical_sheet(line, table.R[2])
    if laser_plane == "shipped":
        plane = shipped
    info = {"line_points": len(line), "line_rms_m": line_rms, "plane": plane,
            "shipped": shipped_plane_check(shipped, line, K, dist),
            "axis_to_sheet_m": float((plane[:3] @ table.origin + plane[3]) / np.linalg.norm(plane[:3]))}
    return CalibratedScanner(K, dist, plane, STRIPE), table, info


def save_png(cloud: np.ndarray, path: Path, r_max: float = 0.11) -> int:
    """Top and side orthographic views and a 3D view of the turntable's points; returns the count drawn."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    q = cloud[:, :3] * 1000.0
    keep = (np.hypot(q[:, 0], q[:, 1]) < r_max * 1000) & (q[:, 2] > -10) & (q[:, 2] < 200)
    q = q[keep]
    fig = plt.figure(figsize=(15, 5))
    ax3 = fig.add_subplot(1, 3, 1, projection="3d")
    ax3.scatter(q[::3, 0], q[::3, 1], q[::3, 2], s=0.3, c=q[::3, 2], cmap="viridis")
    ax3.set_box_aspect((np.ptp(q[:, 0]), np.ptp(q[:, 1]), np.ptp(q[:, 2])))
    ax3.set_title("turntable frame (mm)")
    for i, (a, b, name) in enumerate([(0, 1, "top: x-y"), (0, 2, "side: x-z")]):
        ax = fig.add_subplot(1, 3, i + 2)
        ax.scatter(q[:, a], q[:, b], s=0.2, c=q[:, 2], cmap="viridis")
        ax.set_aspect("equal")
        ax.set_title(f"{name} (mm), {len(q)} points")
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return len(q)


def speed(seconds: float = 1.0) -> list[tuple[str, int, float]]:
    """Frames/s of stripe_image (stripe + triangulation) on a synthetic 972 x 1296 RGB frame, seed config."""
    from frontends.triangulation import ScannerConfig, stripe_image

    rng = np.random.default_rng(0)
    cfg = ScannerConfig()
    img = rng.integers(0, 40, (cfg.pv, cfg.pu, 3), dtype=np.uint8)
    centre = 300 + 150 * np.sin(np.arange(cfg.pv) / 200.0)
    stripe = 200 * np.exp(-0.5 * ((np.arange(cfg.pu)[None, :] - centre[:, None]) / 1.5) ** 2)
    img[..., 0] = np.clip(img[..., 0] + stripe, 0, 255).astype(np.uint8)
    out = []
    for name, extra in (("colour", {}), ("gated", {"gate": 6, "threshold": 100})):
        for row_step in (1, 8):
            c = cfg.model_copy(update={"row_step": row_step, **extra})
            stripe_image(img, c)
            n, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < seconds:
                stripe_image(img, c)
                n += 1
            out.append((name, row_step, n / (time.perf_counter() - t0)))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--every", type=int, default=1, help="use every n-th of the 80 steps")
    ap.add_argument("--png", default=str(Path(__file__).resolve().parents[1] / "docs" / "triangulation_object.png"),
                    help="figure of the cloud ('' for none)")
    ap.add_argument("--laser-plane", choices=("fitted", "shipped"), default="fitted")
    ap.add_argument("--speed", action="store_true", help="only the frames/s of a 972 x 1296 RGB frame")
    ap.add_argument("--falloff", default=None, help="also draw the seed scanner's accuracy falloff to this PNG")
    args = ap.parse_args(argv)
    if args.falloff:
        from frontends.scanner_design import falloff_png
        from frontends.triangulation import ScannerConfig

        falloff_png(args.falloff, ScannerConfig())
        print(f"wrote {args.falloff}")
    if args.speed:
        for name, row_step, fps in speed():
            print(f"stripe_image 972x1296 RGB, {name} response, row_step {row_step}: {fps:.0f} frames/s (shared machine)")
        return 0
    if not DATA.is_dir():
        print(f"no data at {DATA}")
        return 1
    steps = STEPS[::args.every]
    t0 = time.perf_counter()
    scanner, table, info = setup(steps, laser_plane=args.laser_plane)
    t_setup = time.perf_counter() - t0
    cloud, t_read, t_comp = reconstruct(steps, scanner, table)
    sp = surface_plane(cloud) if len(cloud) else {}
    r = np.hypot(cloud[:, 0], cloud[:, 1])
    print(f"steps {len(steps)}; markers {table.markers}, centre-plane RMS {table.centre_rms * 1e3:.2f} mm, "
          f"turning {table.deg_per_step:+.4f} deg/step (nominal {STEP_DEG})")
    print(f"shipped LaserPlane4: best mean offset from the turntable line {info['shipped']['best_offset_m'] * 1e3:.0f} mm "
          f"(any sign convention); rays meeting it in front of the camera {info['shipped']['rays_in_front']:.0%}")
    print(f"laser plane ({args.laser_plane}): {np.array2string(info['plane'], precision=4)}; turntable line "
          f"{info['line_points']} points, RMS off the line {info['line_rms_m'] * 1e3:.2f} mm; axis to sheet "
          f"{info['axis_to_sheet_m'] * 1e3:+.1f} mm")
    print(f"points {len(cloud)} (on the turntable, r < 110 mm: {(r < 0.11).sum()}; object, z > 3 mm: "
          f"{((r < 0.11) & (cloud[:, 2] > 0.003)).sum()})")
    if sp:
        print(f"turntable surface: {sp['points']} points, plane RMS {sp['rms_m'] * 1e3:.3f} mm, tilt "
              f"{sp['tilt_deg']:.3f} deg, offset {sp['offset_m'] * 1e3:+.2f} mm from the marker plane, "
              f"|residual| P95 {sp['p95_m'] * 1e3:.2f} mm; {sp['near']} points of the disc 5-20 mm below "
              f"or above it (object walls, outliers)")
    print(f"time: setup (ArUco, line) {t_setup:.2f} s; images read {t_read:.2f} s; stripe + triangulation + "
          f"transform {t_comp:.2f} s ({t_comp / len(steps) * 1e3:.1f} ms/frame) (shared machine)")
    if args.png:
        n = save_png(cloud, Path(args.png))
        print(f"wrote {args.png} ({n} points drawn)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
