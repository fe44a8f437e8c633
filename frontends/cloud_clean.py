"""Cleaning one turntable scan before registration (the seed's sec. 5.2.5).

The control loop (sec. 5.1) cleans every scan: statistical outliers (speckle from
reflections, external light, capture failures) go first, then the cloud is thinned.
Floor snapping is optional: it makes the floor exactly planar for the voxel-grid
traversal, at the price of erasing whatever lies inside the band.
"""

from __future__ import annotations

import numpy as np

__all__ = ["remove_outliers", "floor_snap", "voxel_down"]


def _cloud(points: np.ndarray):
    import open3d as o3d  # only here: importing frontends stays light

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float).reshape(-1, 3)))


def remove_outliers(points: np.ndarray, nb_neighbors: int = 20,
                    std_ratio: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Drop points whose mean distance to their nb_neighbors is more than std_ratio standard
    deviations above the cloud's average (open3d's statistical outlier removal, PCL's
    StatisticalOutlierRemoval that the seed tunes as mean_k). Returns (kept points, kept mask)."""
    points = np.asarray(points, float).reshape(-1, 3)
    mask = np.zeros(len(points), bool)
    if len(points) > nb_neighbors:
        _, kept = _cloud(points).remove_statistical_outlier(nb_neighbors=nb_neighbors, std_ratio=std_ratio)
        mask[np.asarray(kept, np.int64)] = True
    else:
        mask[:] = True     # too few points for neighbour statistics: nothing is an outlier
    return points[mask], mask


def floor_snap(points: np.ndarray, band: tuple[float, float] = (-0.01, 0.01)) -> np.ndarray:
    """Every point with z in [lo, hi] moved to z = (lo + hi) / 2, as the seed does.

    Removes floor noise for traversability, but also anything lower than hi: cables, coins,
    door sills become floor. Use a band no wider than the scanner's floor noise.
    """
    lo, hi = band
    if hi < lo:
        raise ValueError(f"band must be (lo, hi) with lo <= hi, got {band}")
    out = np.array(points, float).reshape(-1, 3)
    z = out[:, 2]
    z[(z >= lo) & (z <= hi)] = 0.5 * (lo + hi)
    return out


def voxel_down(points: np.ndarray, size: float) -> np.ndarray:
    """One point per occupied voxel of the given edge (m): the centroid of its points."""
    points = np.asarray(points, float).reshape(-1, 3)
    if size <= 0 or not len(points):
        return points.copy()
    return np.asarray(_cloud(points).voxel_down_sample(size).points)
