"""Point clouds from files: PLY and PCD through open3d, a bag's PointCloud2; and the
registration of two of them (``zenloc register``) with frontends/registration3d.py.

    points = read_cloud("scan.ply")                 # (N, 3) float64
    write_cloud("scan.pcd", points)
    points = load_cloud("run.db3:/points")          # first PointCloud2 of a bag's topic
    reg = register_clouds(source, target)          # reg.success, reg.reason, reg.quality
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from proto.errors import BadInput, DataError

__all__ = ["CLOUD_SUFFIXES", "read_cloud", "write_cloud", "load_cloud", "ply_bytes"]

CLOUD_SUFFIXES = (".ply", ".pcd", ".xyz", ".pts", ".3d")
_WRITABLE = (".ply", ".pcd")


def _suffix(path: Path, kinds=CLOUD_SUFFIXES) -> str:
    suffix = path.suffix.lower()
    if suffix not in kinds:
        raise DataError(f"{path}: not a point cloud file ({', '.join(kinds)})")
    return suffix


def read_cloud(path: str | Path) -> np.ndarray:
    """(N, 3) float64 points of a PLY, PCD, XYZ or PTS file (open3d), or a 3DTK scan (.3d: x y z
    in centimetres, formats/uos.py), in metres; non-finite points dropped."""
    import open3d as o3d  # noqa: PLC0415

    path = Path(path)
    suffix = _suffix(path)
    if not path.is_file():
        raise DataError(f"point cloud not found: {path}")
    if suffix == ".3d":
        from formats.uos import read_uos_points  # noqa: PLC0415

        try:
            pts = read_uos_points(path)
        except ValueError as exc:
            raise DataError(f"cannot read 3DTK scan {path}: {exc}") from None
        return pts[np.isfinite(pts).all(axis=1)]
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
    _suffix(path, _WRITABLE)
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


def ply_bytes(points: np.ndarray) -> bytes:
    """A binary little-endian PLY of (N, 3) points (float32 x y z), written in one array copy."""
    pts = np.ascontiguousarray(np.asarray(points, float).reshape(-1, 3), dtype="<f4")
    header = (f"ply\nformat binary_little_endian 1.0\ncomment zenloc map\nelement vertex {len(pts)}\n"
              "property float x\nproperty float y\nproperty float z\nend_header\n")
    return header.encode("ascii") + pts.tobytes()
