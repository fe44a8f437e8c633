"""What the service answers with: pose estimates, transforms, trajectories."""

from __future__ import annotations

from typing import Literal

from pydantic import (
    Field,
    model_validator,
)

from proto.models.common import _STAMP, Covariance, Finite, FrameName, Poses, RobotName, Stamps, _Model, _PoseLike

__all__ = ['PoseEstimate2D', 'Trajectory2D', 'Transform2D']


class PoseEstimate2D(_PoseLike, _Model):
    stamp: Finite = Field(gt=0, description=_STAMP)
    x: Finite = Field(description="metres, in frame_id")
    y: Finite = Field(description="metres, in frame_id")
    theta: Finite = Field(description="radians, in frame_id")
    covariance: Covariance = Field(description="3x3 [x, y, theta] covariance (m^2, rad^2); symmetric PSD")
    frame_id: FrameName = "map"
    child_frame_id: FrameName = "base_link"
    source: Literal["fused", "graph", "odometry", "relocalize"] = Field(
        description="graph: optimised keyframe; fused: graph + odometry since; odometry: no graph yet; "
                    "relocalize: found by a search of the saved map"
    )


class Transform2D(_PoseLike, _Model):
    """A planar transform between two REP-105 frames: a point p in ``child_frame_id``
    coordinates is R(theta) p + (x, y) in ``frame_id`` coordinates.

    The service publishes map -> odom (the correction the graph makes to the robot's own
    odometry), as a ROS localization node does, so odometry-frame consumers can be lifted
    into the map: T_map_base = T_map_odom * T_odom_base."""

    stamp: Finite = Field(gt=0, description=_STAMP)
    x: Finite = Field(description="metres, in frame_id")
    y: Finite = Field(description="metres, in frame_id")
    theta: Finite = Field(description="radians")
    frame_id: FrameName = "map"
    child_frame_id: FrameName = "odom"


class Trajectory2D(_Model):
    robot: RobotName
    frame_id: FrameName = "map"
    stamps: Stamps = Field(description="seconds, float64, finite, non-decreasing")
    poses: Poses = Field(description="(N, 3) float64 rows of [x m, y m, theta rad]")

    @model_validator(mode="after")
    def _check_lengths(self) -> "Trajectory2D":
        if self.stamps.shape[0] != self.poses.shape[0]:
            raise ValueError(f"{self.stamps.shape[0]} stamps but {self.poses.shape[0]} poses")
        return self

    def __len__(self) -> int:
        return int(self.stamps.shape[0])
