"""Trajectory files: TUM and KITTI, the two formats evo (and most SLAM tooling) reads.

    TUM    stamp x y z qx qy qz qw           one row per pose, with its time stamp
    KITTI  r11 r12 r13 tx r21 ... r33 tz     the 3x4 [R|t] row-major, no stamps

Planar poses (x, y, yaw) are lifted to SE(3) with z = 0 and a rotation about z; reading
either format back gives (x, y, yaw) with yaw from the rotation's first column.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

FORMATS = ("tum", "kitti")
_BY_SUFFIX = {".tum": "tum", ".txt": "tum", ".kitti": "kitti"}


def format_of(path: str | Path, fmt: Optional[str] = None) -> str:
    """The trajectory format to use: ``fmt`` when given, else from the extension (.tum/.txt:
    TUM, .kitti: KITTI); any other extension is TUM (what --trajectory-out always wrote)."""
    if fmt is not None:
        fmt = fmt.lower()
        if fmt not in FORMATS:
            raise ValueError(f"unknown trajectory format {fmt!r} (use {' or '.join(FORMATS)})")
        return fmt
    return _BY_SUFFIX.get(Path(path).suffix.lower(), "tum")


def write_trajectory(path: str | Path, stamps: np.ndarray, poses: np.ndarray, fmt: Optional[str] = None) -> str:
    """Write planar poses (N, 3) in the format ``format_of(path, fmt)``; returns that format."""
    fmt = format_of(path, fmt)
    if fmt == "kitti":
        write_kitti(path, poses)
    else:
        write_tum(path, stamps, poses)
    return fmt


def read_trajectory(path: str | Path, fmt: Optional[str] = None) -> tuple[np.ndarray, np.ndarray]:
    """(stamps, poses (N, 3)); a KITTI file has no stamps: its rows are numbered 0, 1, ..."""
    if format_of(path, fmt) == "kitti":
        poses = read_kitti(path)
        return np.arange(len(poses), dtype=float), poses
    return read_tum(path)


def write_tum(path: str | Path, stamps: np.ndarray, poses: np.ndarray) -> None:
    """TUM format: t x y z qx qy qz qw, one row per pose (planar: z = 0)."""
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    half = poses[:, 2] / 2.0
    n = len(poses)
    table = np.column_stack([np.asarray(stamps, dtype=float), poses[:, 0], poses[:, 1], np.zeros(n),
                             np.zeros(n), np.zeros(n), np.sin(half), np.cos(half)])
    np.savetxt(path, table, fmt=["%.6f"] + ["%.9f"] * 7,
               header="timestamp x y z qx qy qz qw", comments="# ")


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Stamps and planar poses (x, y, yaw) from a TUM file."""
    data = np.loadtxt(path, comments="#", ndmin=2)
    if data.shape[1] != 8:
        raise ValueError(f"{path}: TUM rows need 8 columns, got {data.shape[1]}")
    qx, qy, qz, qw = data[:, 4], data[:, 5], data[:, 6], data[:, 7]
    yaw = np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    return data[:, 0], np.column_stack([data[:, 1], data[:, 2], yaw])


def kitti_rows(poses: np.ndarray) -> np.ndarray:
    """(N, 12): each planar pose as the row-major 3x4 [R|t] of its SE(3) lift (z = 0)."""
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    n = len(poses)
    c, s, z, o = np.cos(poses[:, 2]), np.sin(poses[:, 2]), np.zeros(n), np.ones(n)
    return np.column_stack([c, -s, z, poses[:, 0], s, c, z, poses[:, 1], z, z, o, z])


def write_kitti(path: str | Path, poses: np.ndarray) -> None:
    """KITTI odometry format: 12 numbers per line, no header (evo and the devkit read no comments)."""
    np.savetxt(path, kitti_rows(poses), fmt="%.9e")


def read_kitti(path: str | Path) -> np.ndarray:
    """Planar poses (x, y, yaw) from a KITTI poses file (the rotation's yaw; z and tilt dropped)."""
    data = np.loadtxt(path, ndmin=2)
    if data.shape[1] != 12:
        raise ValueError(f"{path}: KITTI rows need 12 columns, got {data.shape[1]}")
    return np.column_stack([data[:, 3], data[:, 7], np.arctan2(data[:, 4], data[:, 0])])
