"""A 2D laser scan as points with normals, in the robot's base_link frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from proto.se2 import transform_points


@dataclass(frozen=True)
class ScanPoints:
    """Valid returns of one scan: points (N, 2) in base_link; normals (N, 2); weights (N,)."""

    points: np.ndarray
    normals: np.ndarray
    weights: np.ndarray  # line-fit quality in [0, 1]: low at corners and on clutter

    def __len__(self) -> int:
        return len(self.points)


def ranges_to_points(ranges: np.ndarray, angle_min: float, angle_increment: float,
                     range_min: float, range_max: float, mount=(0.0, 0.0, 0.0),
                     max_usable_range: float | None = None) -> np.ndarray:
    """Valid beams as points in base_link; returns beyond range_max mean 'no return'."""
    r = np.asarray(ranges, dtype=np.float64)
    ang = angle_min + angle_increment * np.arange(len(r))
    top = range_max if max_usable_range is None else min(range_max, max_usable_range)
    ok = np.isfinite(r) & (r > max(range_min, 1e-3)) & (r < top)
    pts = np.column_stack([r[ok] * np.cos(ang[ok]), r[ok] * np.sin(ang[ok])])
    return transform_points(np.asarray(mount, float), pts)


def estimate_normals(points: np.ndarray, k: int = 7, radius: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Normals from a PCA of each point's k nearest neighbours within radius.

    Returns (normals, weights); weight = 1 - l_min / l_max of the neighbourhood
    scatter, so points on straight walls count fully and corners barely.
    """
    n = len(points)
    if n < 3:
        return np.zeros((n, 2)), np.zeros(n)
    k = min(k, n)
    dist, idx = cKDTree(points).query(points, k=k, distance_upper_bound=radius)
    valid = np.isfinite(dist)
    idx = np.where(valid, idx, np.arange(n)[:, None])
    nb = points[idx]                                  # (n, k, 2)
    cnt = valid.sum(axis=1)
    w = valid[..., None].astype(float)
    mean = (nb * w).sum(axis=1) / cnt[:, None]
    d = (nb - mean[:, None, :]) * w
    sxx = (d[..., 0] ** 2).sum(1)
    syy = (d[..., 1] ** 2).sum(1)
    sxy = (d[..., 0] * d[..., 1]).sum(1)
    # Closed-form 2x2 eigen decomposition: the normal is the minor axis.
    tr, det = sxx + syy, sxx * syy - sxy * sxy
    disc = np.sqrt(np.maximum(tr * tr / 4 - det, 0.0))
    lmax, lmin = tr / 2 + disc, tr / 2 - disc
    angle = 0.5 * np.arctan2(2 * sxy, sxx - syy)  # major axis direction
    normals = np.column_stack([-np.sin(angle), np.cos(angle)])
    weights = np.where((cnt >= 3) & (lmax > 1e-12), 1.0 - np.clip(lmin / np.maximum(lmax, 1e-12), 0, 1), 0.0)
    return normals, weights


def make_scan_points(points: np.ndarray, k: int = 7, radius: float = 0.5) -> ScanPoints:
    normals, weights = estimate_normals(points, k, radius)
    return ScanPoints(points, normals, weights)


def scan_message_points(msg, max_usable_range: float | None = None):
    """A LaserScan2D's returns as points in base_link (through its mount), and the odometry
    pose it carries (None if it carries none)."""
    m = msg.mount
    points = ranges_to_points(msg.ranges, msg.angle_min, msg.angle_increment, msg.range_min, msg.range_max,
                              mount=(m.x, m.y, m.theta), max_usable_range=max_usable_range)
    odom = None if msg.odom is None else np.array([msg.odom.x, msg.odom.y, msg.odom.theta])
    return points, odom
