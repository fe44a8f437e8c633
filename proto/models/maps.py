"""Maps and plans: the traversability grid, paths, exploration targets."""

from __future__ import annotations

from typing import Optional

import numpy as np
from pydantic import (
    Field,
)

from proto.models.common import Cells, Count, Finite, FrameName, Points2, Pose2D, RobotName, Segments2, _Model
from proto.models.status import _MAX_MESSAGE

__all__ = ['ExploreTarget', 'GRID_CODES', 'LoopClosures2D', 'MapRevision', 'Path2D', 'TraversabilityMap']


GRID_CODES: dict[str, int] = {
    "unknown": 0, "scanned": 1, "explore": 2, "skewed": 3, "shadow": 4, "cliff": 5, "obstacle": 6,
    "safe": 7, "reachable": 8,
}


class TraversabilityMap(_Model):
    robot: RobotName
    stamp: Finite = Field(ge=0, description="stamp of the newest scan in it")
    frame_id: FrameName = "map"
    origin_x: Finite = Field(description="m, world x of cell (0, 0)'s corner")
    origin_y: Finite = Field(description="m, world y of cell (0, 0)'s corner")
    resolution: Finite = Field(gt=0, le=10.0, description="m per cell")
    cells: Cells = Field(description="uint8 (rows = y, columns = x) codes, see GRID_CODES")
    scans: Count = Field(0, description="scans in the world cloud")
    points: Count = Field(0, description="points in the world cloud")


class MapRevision(_Model):
    """The robot's map changed: published on ``zenloc/<robot>/revision`` after a scan that added
    a keyframe or a loop closure (or, for a 3D robot, any scan), so a viewer queries the map
    (and the loop closures) only when there is something new to see."""

    robot: RobotName
    stamp: Finite = Field(ge=0, description="stamp of the scan that changed it, seconds")
    revision: Count = Field(description="increases by one with each change of this robot's map")
    kind: str = Field("laser2d", max_length=32, description="the robot's sensor kind (laser2d, sweep, turntable)")
    keyframes: Count = 0
    loop_closures_accepted: Count = 0


class LoopClosures2D(_Model):
    """The accepted loop closures of a robot's graph (query ``zenloc/<robot>/loops``), each as
    the segment between its two keyframes at the current graph poses (map frame)."""

    robot: RobotName
    stamp: Finite = Field(ge=0, description="stamp of the newest scan in the graph")
    revision: Count = Field(0, description="the MapRevision these segments belong to")
    frame_id: FrameName = "map"
    segments: Segments2 = Field(default_factory=lambda: np.zeros((0, 4)),
                                description="(K, 4) rows of [x_from, y_from, x_to, y_to], m")


class Path2D(_Model):
    robot: RobotName
    stamp: Finite = Field(ge=0)
    frame_id: FrameName = "map"
    success: bool
    reason: str = Field(max_length=_MAX_MESSAGE, description='"ok" or why there is no path')
    start: Optional[Pose2D] = None
    goal: Optional[Pose2D] = None
    points: Points2 = Field(default_factory=lambda: np.zeros((0, 2)), description="(K, 2) waypoints, m")
    length: Finite = Field(0.0, ge=0, description="m")


class ExploreTarget(_Model):
    """The next place to scan from: the reachable cell nearest the largest frontier's centroid."""

    robot: RobotName
    stamp: Finite = Field(ge=0)
    done: bool = Field(description="no reachable frontier is left: exploration is complete")
    target: Optional[Pose2D] = None
    frontier_cells: Count = 0
    frontier_centroid: Optional[Pose2D] = None
    path: Optional[Path2D] = Field(None, description="from the robot's pose to the target")
