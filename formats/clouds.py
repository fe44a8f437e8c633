"""Point clouds from files: PLY and PCD through open3d, a bag's PointCloud2; and the
registration of two of them (``zenloc register``) with frontends/registration3d.py.

    points = read_cloud("scan.ply")                 # (N, 3) float64
    write_cloud("scan.pcd", points)
    points = load_cloud("run.db3:/points")          # first PointCloud2 of a bag's topic
    reg = register_clouds(source, target, max_distance=0.01)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from proto.errors import BadInput, DataError

__all__ = ["CLOUD_SUFFIXES", "read_cloud", "write_cloud", "load_cloud", "Registration", "register_clouds"]

CLOUD_SUFFIXES = (".ply", ".pcd")


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise DataError(f"{path}: not a point cloud file (.ply or .pcd)")
    return suffix


def read_cloud(path: str | Path) -> np.ndarray:
    """(N, 3) float64 points of a PLY or PCD file; non-finite points dropped."""
    import open3d as o3d  # noqa: PLC0415

    path = Path(path)
    _suffix(path)
    if not path.is_file():
        raise DataError(f"point cloud not found: {path}")
    # open3d does not raise on a bad file: it warns and returns an empty cloud
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pts = np.asarray(o3d.io.read_point_cloud(str(path)).points, dtype=np.float64)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if not len(pts):
        raise DataError(f"cannot read point cloud {path} (unreadable, or no points)")
    return pts


def write_cloud(path: str | Path, points: np.ndarray) -> Path:
    """Write (N, 3) points as PLY or PCD (by the suffix), binary."""
    import open3d as o3d  # noqa: PLC0415

    path = Path(path)
    _suffix(path)
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise BadInput(f"points must have shape (N, 3), got {pts.shape}")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        ok = o3d.io.write_point_cloud(str(path), pcd, write_ascii=False)
    if not ok:
        raise DataError(f"cannot write point cloud {path}")
    return path


def load_cloud(spec: str | Path) -> np.ndarray:
    """A PLY or PCD file, or a bag's first PointCloud2: ``BAG`` (its only PointCloud2 topic)
    or ``BAG:TOPIC``."""
    from formats.rosbag import is_bag, read_bag_clouds  # noqa: PLC0415

    text = str(spec)
    bag, _, topic = text.partition(":")
    if not topic or not is_bag(bag):
        bag, topic = text, ""
    if not is_bag(bag):
        return read_cloud(text)
    for _, _, points in read_bag_clouds(bag, topic or None):
        if not len(points):
            raise DataError(f"{text}: the first PointCloud2 has no finite points")
        return points
    raise DataError(f"{text}: no PointCloud2 message")


# --------------------------------------------------------------------------- registration


@dataclass
class Registration:
    transform: np.ndarray    # 4x4: maps source points into the target's frame
    covariance: np.ndarray   # 6x6 (rx, ry, rz, x, y, z) or 3x3 (x, y, theta) with --zlock
    axes: tuple[str, ...]
    method: str
    fitness: float           # share of points with a correspondence
    rmse: float              # m
    seconds: float
    covariance_model: str    # where the covariance comes from, in a few words
    rejected: str = ""       # z-lock: why its gates refused the fit (the guess is returned)


def _six_dof_covariance(source, target, transform, distance: float, rmse: float) -> np.ndarray:
    """open3d's point-to-point information at the result (left tangent about the target's
    origin, rotation first), inverted, times rmse^2 / 3 (the residual variance per
    coordinate): the same model as registration3d's 'open3d' z-lock covariance, optimistic
    because neighbouring residuals are not independent."""
    import open3d as o3d  # noqa: PLC0415

    pcd = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)) for p in (source, target)]
    info = o3d.pipelines.registration.get_information_matrix_from_point_clouds(pcd[0], pcd[1], distance, transform)
    return np.linalg.pinv(info) * (rmse ** 2 / 3.0 if math.isfinite(rmse) else 1.0)


def register_clouds(source: np.ndarray, target: np.ndarray, *, zlock: bool = False,
                    max_distance: Optional[float] = None, guess=(0.0, 0.0, 0.0)) -> Registration:
    """Pose of ``source`` in ``target``'s frame from ``guess`` (x, y, theta on the floor).

    Default: 6-DoF (register_rigid: voxel surfels, then GICP with correspondences within
    ``max_distance``, default RigidConfig's). ``zlock``: robot scans on a flat floor, z up
    (register_zlock: x, y, yaw only; stages at 5, 2.5 and 1 times ``max_distance``)."""
    from frontends.registration3d import RigidConfig, ZLockConfig, register_rigid, register_zlock, se2_matrix  # noqa: PLC0415,E501

    if max_distance is not None and not max_distance > 0:
        raise BadInput("--max-distance must be > 0")
    guess = np.asarray(guess, float)
    if zlock:
        cfg = ZLockConfig() if max_distance is None else ZLockConfig(
            max_correspondence_distance=(5 * max_distance, 2.5 * max_distance, max_distance))
        r = register_zlock(source, target, guess, cfg)
        return Registration(r.transform, r.covariance, ("x", "y", "theta"), "z-lock (x, y, yaw)", r.fitness,
                            r.rmse, r.seconds, "GICP cost Hessian, calibrated scale", r.reason)
    cfg = RigidConfig() if max_distance is None else RigidConfig(gicp_distance=max_distance)
    r = register_rigid(target, source, se2_matrix(guess), cfg)
    cov = _six_dof_covariance(source, target, r.transform, cfg.gicp_distance, r.gicp_rmse)
    return Registration(r.transform, cov, ("rx", "ry", "rz", "x", "y", "z"), "6-DoF (surfels + GICP)",
                        r.gicp_fitness, r.gicp_rmse, r.seconds,
                        "open3d point-to-point, residuals taken as independent: optimistic")


def ply_bytes(points: np.ndarray) -> bytes:
    """A binary little-endian PLY of (N, 3) points (float32 x y z), written in one array copy."""
    pts = np.ascontiguousarray(np.asarray(points, float).reshape(-1, 3), dtype="<f4")
    header = (f"ply\nformat binary_little_endian 1.0\ncomment zenloc map\nelement vertex {len(pts)}\n"
              "property float x\nproperty float y\nproperty float z\nend_header\n")
    return header.encode("ascii") + pts.tobytes()
