"""Rigid 3D registration of two clouds: voxel surfels, then GICP on the points.

The surfel match (frontends/ct_match.py with one trajectory sample per cloud) is fast and
has a wide basin (coarse-to-fine voxels) but is only as precise as 0.3 m voxel
statistics allow where the scene is not made of planes (trees, clutter: the nodding-laser
scans). Open3D's generalized ICP on the points then finishes from it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .ct_match import CTMatchConfig, CTMatchResult, TimedCloud, match_sweeps

__all__ = ["RigidConfig", "RigidResult", "register_rigid", "point_to_plane_rms"]


class RigidConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    surfels: CTMatchConfig = CTMatchConfig(
        ground=False, samples_per_sweep=1, max_points=100_000,
        schedule=((1.0, 1.5), (0.6, 0.9), (0.3, 0.45), (0.3, 0.3), (0.3, 0.2)))
    refine: bool = True
    gicp_distance: float = Field(0.1, gt=0, description="m: GICP correspondence distance")
    gicp_iterations: int = Field(30, ge=1)
    voxel_down: float = Field(0.0, ge=0, description="m: downsample before GICP (0 = all points)")


@dataclass
class RigidResult:
    transform: np.ndarray        # 4x4: cloud b's frame in cloud a's frame
    surfel: CTMatchResult        # the surfel stage (covariance, degeneracy, pairs)
    gicp_fitness: float          # share of b's points with a correspondence (nan without refine)
    gicp_rmse: float             # m
    seconds: float


def register_rigid(a: np.ndarray, b: np.ndarray, guess: np.ndarray, config: RigidConfig | None = None) -> RigidResult:
    """Pose of cloud b (N, 3) in cloud a's frame, from the initial guess (4x4)."""
    cfg = config or RigidConfig()
    t0 = time.perf_counter()
    ca = TimedCloud(np.asarray(a, float), np.zeros(len(a), np.int64), np.array([0.0]))
    cb = TimedCloud(np.asarray(b, float), np.zeros(len(b), np.int64), np.array([1.0]))
    m = match_sweeps(ca, np.eye(4)[None], cb, np.asarray(guess, float)[None], cfg.surfels)
    T = m.relative if m.pairs else np.asarray(guess, float)
    fitness = rmse = float("nan")
    if cfg.refine:
        import open3d as o3d   # only here: the surfel stage needs no open3d

        reg = o3d.pipelines.registration
        pa, pb = (o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(p, float))) for p in (a, b))
        if cfg.voxel_down > 0:
            pa, pb = pa.voxel_down_sample(cfg.voxel_down), pb.voxel_down_sample(cfg.voxel_down)
        r = reg.registration_generalized_icp(pb, pa, cfg.gicp_distance, T,
                                             reg.TransformationEstimationForGeneralizedICP(),
                                             reg.ICPConvergenceCriteria(max_iteration=cfg.gicp_iterations))
        T, fitness, rmse = np.asarray(r.transformation), float(r.fitness), float(r.inlier_rmse)
    return RigidResult(T, m, fitness, rmse, time.perf_counter() - t0)


def point_to_plane_rms(reference: np.ndarray, cloud: np.ndarray, transform: np.ndarray, *, k: int = 10,
                       max_distance: float = 0.1) -> tuple[float, float]:
    """RMS distance of ``cloud`` (moved by transform) to the local planes of ``reference``
    (PCA of k neighbours, planar ones only), over points with a neighbour within
    max_distance; and the share of points that had one (the overlap the RMS is over)."""
    from scipy.spatial import cKDTree

    moved = np.asarray(cloud, float) @ transform[:3, :3].T + transform[:3, 3]
    d, j = cKDTree(reference).query(moved, k=k)
    near = d[:, 0] < max_distance
    nb = reference[j[near]]
    mu = nb.mean(axis=1)
    centred = nb - mu[:, None]
    w, v = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred))
    planar = w[:, 1] > 4.0 * w[:, 0]
    r = np.einsum("ni,ni->n", moved[near] - mu, v[:, :, 0])[planar]
    return float(np.sqrt(np.mean(r ** 2))) if r.size else float("nan"), float(near.mean())
