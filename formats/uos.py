"""Reading 3DTK (slam6d) "uos" scans: the nodding-laser recordings in ../shared/data/nodding3d.

scanNNN.3d holds "x y z" per line in centimetres in 3DTK's frame (x right, y up, z forward);
scanNNN.pose the odometry guess (position in cm, then Euler angles in degrees);
scanNNN.frames slam6d's own registration, one column-major 4x4 (cm) per line plus a flag.
Everything here is returned in metres, in 3DTK's frame (rotations stay proper rotations).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["read_uos_points", "read_uos_pose", "read_uos_frames", "euler_matrix_3dtk"]


def read_uos_points(path: str | Path) -> np.ndarray:
    """(N, 3) points in metres."""
    pts = np.loadtxt(path, dtype=np.float64, usecols=(0, 1, 2), ndmin=2)
    if pts.shape[1] != 3 or not np.isfinite(pts).all():
        raise ValueError(f"{path}: expected finite 'x y z' rows")
    return pts / 100.0


def euler_matrix_3dtk(position_cm, angles_rad) -> np.ndarray:
    """4x4 as 3DTK's EulerToMatrix4: R = Rx(a) Ry(b) Rz(c), translation in metres."""
    a, b, c = angles_rad
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    Rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    Ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    Rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = Rx @ Ry @ Rz
    T[:3, 3] = np.asarray(position_cm, float) / 100.0
    return T


def read_uos_pose(path: str | Path) -> np.ndarray:
    """The odometry guess as a 4x4 (metres)."""
    vals = np.array(Path(path).read_text().split(), dtype=np.float64)
    if vals.size != 6:
        raise ValueError(f"{path}: expected 6 numbers (x y z in cm, 3 Euler angles in degrees)")
    return euler_matrix_3dtk(vals[:3], np.radians(vals[3:]))


def read_uos_frames(path: str | Path) -> np.ndarray:
    """(F, 4, 4) every frame of slam6d's registration (metres); the last is its result."""
    rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if rows.shape[1] < 16:
        raise ValueError(f"{path}: expected 16 matrix entries per line")
    T = rows[:, :16].reshape(-1, 4, 4).transpose(0, 2, 1).copy()   # column-major
    T[:, :3, 3] /= 100.0
    return T
