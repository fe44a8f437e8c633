"""A robot's map in the formats other tools read: its pose graph (g2o), its trajectory,
its occupancy grid (PNG), and 3D clouds (PLY).

Everything here works on a ``StoredMap`` (a saved ``.zlmap`` file, or ``durable.snapshot``
of a live pipeline), so ``zenloc map export`` and the service's ``map?format=png`` answer
from the same code.
"""

from __future__ import annotations

from typing import Callable, Optional

import numpy as np

from frontends.se2 import compose
from graph.g2o import PoseGraphData, rot2
from graph.occupancy import OccupancyConfig, OccupancyGrid, occupancy_grid

from .store import StoredMap


def map_posegraph(m: StoredMap) -> PoseGraphData:
    """The map's keyframes (their stored, final estimates) and the factors in its graph
    (those taken out again left out; queued ones are not in the graph yet) as a 2D pose
    graph: information = inverse covariance, in (x, y, theta) as g2o's EDGE_SE2 has it."""
    if not m.keyframes:
        raise ValueError(f"map of {m.robot!r} has no keyframes")
    keys = np.array([k.key for k in m.keyframes], np.int64)
    order = np.argsort(keys)
    keys, poses = keys[order], m.poses()[order]
    factors = [f for n, f in enumerate(m.factors) if n not in m.removed]
    ends = np.array([(f.from_key, f.to_key) for f in factors], np.int64).reshape(-1, 2)
    delta = np.array([f.delta for f in factors], float).reshape(-1, 3)
    cov = np.array([f.covariance for f in factors], float).reshape(-1, 3, 3)
    info = np.linalg.inv(cov) if len(cov) else cov
    info = 0.5 * (info + np.swapaxes(info, 1, 2))            # exactly symmetric for the upper triangle
    return PoseGraphData(dim=2, ids=keys, rotations=rot2(poses[:, 2]), translations=poses[:, :2].copy(),
                         has_initial=True, i=np.searchsorted(keys, ends[:, 0]), j=np.searchsorted(keys, ends[:, 1]),
                         rel_rotations=rot2(delta[:, 2]), rel_translations=delta[:, :2].copy(), information=info,
                         name=m.robot)


def map_trajectory(m: StoredMap) -> tuple[np.ndarray, np.ndarray]:
    """(stamps, poses (N, 3)): every scan, its keyframe's estimate composed with its offset
    (as the service's zenloc/<robot>/trajectory answers)."""
    if not m.scans:
        return np.zeros(0), np.zeros((0, 3))
    row = {k.key: n for n, k in enumerate(m.keyframes)}
    poses = m.poses()
    anchors = np.fromiter((row[s.anchor] for s in m.scans), np.int64, len(m.scans))
    relative = np.array([s.relative for s in m.scans], float)
    return np.array([s.stamp for s in m.scans], float), compose(poses[anchors], relative)


def map_occupancy(m: StoredMap, config: OccupancyConfig | None = None, sensor=(0.0, 0.0),
                  progress: Optional[Callable[[int, int], None]] = None) -> OccupancyGrid:
    """The occupancy grid of the map's keyframe scans at their poses. The map keeps the
    points in base_link, not the laser's mount: ``sensor`` is where the beams start (the
    base_link origin by default; the Intel and FR079 logs have their laser there)."""
    if not m.keyframes:
        raise ValueError(f"map of {m.robot!r} has no keyframes")
    return occupancy_grid(m.poses(), [k.points for k in m.keyframes], config, sensor, progress)


def ply_bytes(points: np.ndarray) -> bytes:
    """A binary little-endian PLY of (N, 3) points (float32 x y z), written in one array copy."""
    pts = np.ascontiguousarray(np.asarray(points, float).reshape(-1, 3), dtype="<f4")
    header = (f"ply\nformat binary_little_endian 1.0\ncomment zenloc map\nelement vertex {len(pts)}\n"
              "property float x\nproperty float y\nproperty float z\nend_header\n")
    return header.encode("ascii") + pts.tobytes()
