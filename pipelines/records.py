"""What a robot's map is made of, as a pipeline hands it to a store and reads it back:
keyframes (their scan points), factors and scan rows (``StoredMap``), and what one scan
added (``ScanBatch``, the unit of work a store commits before the scan is acknowledged).

The helpers below turn a ``StoredMap`` (a saved ``.zlmap`` file, or a live pipeline's
snapshot) into what other tools read: its pose graph, its trajectory, its occupancy grid,
so ``zenloc map export`` and the service's ``map?format=png`` answer from the same code.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from proto.posegraph import PoseGraphData, rot2
from maps.occupancy import OccupancyConfig, OccupancyGrid, occupancy_grid
from proto.factors import RelativePoseFactor
from proto.se2 import compose


@dataclass
class KeyframeRow:
    key: int
    stamp: float
    pose: np.ndarray
    local_pose: np.ndarray
    odom: np.ndarray
    points: np.ndarray


@dataclass
class ScanRow:
    stamp: float
    anchor: int
    relative: np.ndarray
    local_pose: np.ndarray
    odom: np.ndarray


@dataclass
class ScanBatch:
    """What one scan added: the unit of work written in one transaction."""

    scan: ScanRow
    keyframes: list[KeyframeRow] = field(default_factory=list)
    factors: list[RelativePoseFactor] = field(default_factory=list)
    first_factor: int = 0                 # position of factors[0] in the graph's factor list
    removed: list[int] = field(default_factory=list)   # positions of factors taken out
    meta: dict[str, object] = field(default_factory=dict)
    queued: Optional[list[RelativePoseFactor]] = None   # the whole queue, when it changed


@dataclass
class StoredMap:
    robot: str
    keyframes: list[KeyframeRow]
    factors: list[RelativePoseFactor]
    scans: list[ScanRow]
    meta: dict[str, object]
    removed: set[int] = field(default_factory=set)   # positions in factors taken out again
    queued: list[RelativePoseFactor] = field(default_factory=list)

    @property
    def last_scan_stamp(self) -> Optional[float]:
        return self.scans[-1].stamp if self.scans else None

    def poses(self) -> np.ndarray:
        return np.array([k.pose for k in self.keyframes]).reshape(-1, 3)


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
