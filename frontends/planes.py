"""Planes of a 3D sweep: the result type (segmentation algorithms follow)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Plane:
    """One segmented plane: points x on it satisfy normal . x + offset = 0 (frame of the input)."""

    normal: np.ndarray        # (3,) unit normal (sign: pointing towards the sensor origin)
    offset: float             # d in n . x + d = 0, metres
    centroid: np.ndarray      # (3,) mean of the plane's points
    n_points: int
    area: float               # m^2: number of voxels x voxel_size^2 (RANSAC: from its inliers' voxels)
    extent_min: np.ndarray    # (3,) axis-aligned bounds of its points
    extent_max: np.ndarray    # (3,)
    rms: float                # RMS point-to-plane residual of its points, metres
    voxels: np.ndarray        # (K,) rows of the VoxelFeatures it was grown from (empty for RANSAC)
