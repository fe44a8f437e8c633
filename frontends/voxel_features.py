"""Voxel shape features of a 3D point cloud (Achim, section 2), all voxels at once.

Each voxel (0.3 m by default) holds the scatter matrix of its points,

    S = 1/N sum p p^T - mu mu^T,   eigenvalues l1 <= l2 <= l3, eigenvectors v1, v2, v3,
    c = (l3 - l2) / (l1 + l2 + l3)       (line-likeness)
    p = 2 (l2 - l1) / (l1 + l2 + l3)     (plane-likeness)

and is planar when p > c and p >= 0.6, with normal v1. Sums come from np.bincount over
the voxel index of every point and the eigen-decomposition is one batched eigh, so
the cost is a sort of the point keys plus O(points) arithmetic, whatever the voxel count.

Optional ``groups`` split voxels further (voxel, group): the continuous-time matcher
uses the trajectory sample interval as the group, so each surfel has one time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["VoxelFeatures", "voxel_features", "voxel_keys", "pack_keys", "PLANARITY_MIN"]

PLANARITY_MIN = 0.6
_BIAS = 1 << 20          # voxel coordinates are packed into 21 bits each (+-1e6 voxels)


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Integer voxel coordinates (N, 3) of points (N, 3)."""
    return np.floor(np.asarray(points, float) / voxel_size).astype(np.int64)


def pack_keys(keys: np.ndarray) -> np.ndarray:
    """One int64 per voxel: 21 bits per coordinate."""
    k = keys + _BIAS
    if (k < 0).any() or (k >= 2 * _BIAS).any():
        raise ValueError("points too far from the origin for the voxel packing (> 1e6 voxels)")
    return (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]


@dataclass(frozen=True)
class VoxelFeatures:
    """Per-voxel statistics; row i of every array is one voxel (or one (voxel, group))."""

    voxel_size: float
    keys: np.ndarray          # (M, 3) int64 voxel coordinates
    groups: np.ndarray        # (M,) int64 group label (0 when no groups were given)
    count: np.ndarray         # (M,) points in the voxel
    mean: np.ndarray          # (M, 3) centroid mu
    scatter: np.ndarray       # (M, 3, 3) S
    eigvals: np.ndarray       # (M, 3) l1 <= l2 <= l3
    eigvecs: np.ndarray       # (M, 3, 3) columns v1, v2, v3
    c: np.ndarray             # (M,) line-likeness
    p: np.ndarray             # (M,) plane-likeness
    planar: np.ndarray        # (M,) bool: p > c and p >= planarity_min
    mean_time: np.ndarray | None   # (M,) mean point time, when times were given
    point_voxel: np.ndarray   # (N,) row of each input point, -1 if its voxel had too few points

    @property
    def normal(self) -> np.ndarray:
        """(M, 3) v1, the direction of least spread (meaningful where ``planar``)."""
        return self.eigvecs[:, :, 0]

    def __len__(self) -> int:
        return int(self.count.size)

    def select(self, mask: np.ndarray) -> "VoxelFeatures":
        """The voxels where ``mask`` holds (point_voxel is renumbered, -1 for dropped ones)."""
        mask = np.asarray(mask, bool)
        remap = np.full(mask.size + 1, -1, np.int64)
        remap[:-1][mask] = np.arange(int(mask.sum()))
        mt = None if self.mean_time is None else self.mean_time[mask]
        return VoxelFeatures(self.voxel_size, self.keys[mask], self.groups[mask], self.count[mask],
                             self.mean[mask], self.scatter[mask], self.eigvals[mask], self.eigvecs[mask],
                             self.c[mask], self.p[mask], self.planar[mask], mt, remap[self.point_voxel])


def voxel_features(points: np.ndarray, voxel_size: float = 0.3, *, min_points: int = 5,
                   times: np.ndarray | None = None, groups: np.ndarray | None = None,
                   planarity_min: float = PLANARITY_MIN) -> VoxelFeatures:
    """Shape features of every voxel holding at least ``min_points`` points.

    points (N, 3) in metres; times (N,) optional per-point time (gives ``mean_time``);
    groups (N,) optional non-negative int label splitting voxels (e.g. a time bin).
    """
    pts = np.asarray(points, float)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    if voxel_size <= 0:
        raise ValueError("voxel_size must be > 0")
    n = pts.shape[0]
    keys = voxel_keys(pts, voxel_size)
    packed = pack_keys(keys)
    if groups is not None:
        g = np.asarray(groups, np.int64)
        if g.shape != (n,) or (g < 0).any():
            raise ValueError("groups must be (N,) non-negative integers")
        # lexicographic (group, voxel): np.unique on a structured view would be slower
        order = np.lexsort((packed, g))
        sp, sg = packed[order], g[order]
        new = np.ones(n, bool)
        new[1:] = (sp[1:] != sp[:-1]) | (sg[1:] != sg[:-1])
        starts = np.flatnonzero(new)
        inv_sorted = np.cumsum(new) - 1
        inverse = np.empty(n, np.int64)
        inverse[order] = inv_sorted
        first = order[starts]
    else:
        _, first, inverse = np.unique(packed, return_index=True, return_inverse=True)
        inverse = inverse.reshape(-1)
    m_all = first.size
    count = np.bincount(inverse, minlength=m_all)
    keep = count >= min_points
    row = np.full(m_all, -1, np.int64)
    row[keep] = np.arange(int(keep.sum()))
    point_voxel = row[inverse] if n else np.zeros(0, np.int64)

    sel = point_voxel >= 0
    idx = point_voxel[sel]
    m = int(keep.sum())
    vkeys = keys[first[keep]]
    # centre each point on its voxel's corner: the scatter is then a difference of small
    # numbers, not of squared world coordinates (no cancellation far from the origin)
    local = pts[sel] - keys[sel] * voxel_size
    cnt = count[keep].astype(float)
    mean_local = np.stack([np.bincount(idx, local[:, k], m) for k in range(3)], axis=1) / cnt[:, None]
    second = np.empty((m, 3, 3))
    for a in range(3):          # 6 bincounts over the points, not a loop over voxels
        for b in range(a, 3):
            second[:, a, b] = second[:, b, a] = np.bincount(idx, local[:, a] * local[:, b], m) / cnt
    scatter = second - mean_local[:, :, None] * mean_local[:, None, :]
    scatter = 0.5 * (scatter + np.transpose(scatter, (0, 2, 1)))
    if m:
        w, v = np.linalg.eigh(scatter)
    else:
        w, v = np.zeros((0, 3)), np.zeros((0, 3, 3))
    w = np.maximum(w, 0.0)      # round-off can make l1 slightly negative on a perfect plane
    total = w.sum(axis=1)
    safe = np.where(total > 0, total, 1.0)
    c = np.where(total > 0, (w[:, 2] - w[:, 1]) / safe, 0.0)
    p = np.where(total > 0, 2.0 * (w[:, 1] - w[:, 0]) / safe, 0.0)
    planar = (p > c) & (p >= planarity_min)
    mean = mean_local + vkeys * voxel_size
    mean_time = None
    if times is not None:
        t = np.asarray(times, float)
        if t.shape != (n,):
            raise ValueError("times must be (N,)")
        mean_time = np.bincount(idx, t[sel], m) / cnt
    vgroups = (np.asarray(groups, np.int64)[first[keep]] if groups is not None else np.zeros(m, np.int64))
    return VoxelFeatures(float(voxel_size), vkeys, vgroups, count[keep], mean, scatter, w, v, c, p, planar,
                         mean_time, point_voxel)
