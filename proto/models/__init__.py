"""Message models. Units are SI throughout: metres, radians, seconds.

Every model is frozen and forbids unknown fields, so a typo on the sender side
fails loudly instead of being silently dropped. Every float must be finite:
one NaN in a factor graph poisons the whole solution, so it is stopped here.

Array fields are numpy arrays validated with vectorised checks (no per-element
Python). Stored arrays are read-only; inputs that could still be mutated by
the caller are copied, immutable ones (e.g. views on a received bytes payload)
are kept zero-copy.
"""

from __future__ import annotations

from proto.errors import KNOWN_ERROR_CODES  # noqa: F401
from proto.models.common import (  # noqa: F401
    MAX_ANGLE_INCREMENT,
    MAX_BEAMS,
    MAX_GRID_SIDE,
    MAX_IMAGE_SIDE,
    MAX_INT,
    MAX_PATH,
    MAX_RANGE,
    MAX_STAMP,
    MAX_STRIPE_ROWS,
    MAX_SWEEP_LINES,
    MAX_SWEEP_POINTS,
    MAX_SWEEP_SECONDS,
    MAX_TRAJECTORY,
    WIRE_CONTEXT,
    Pose2D,
    Pose3D,
)
from proto.models.estimates import PoseEstimate2D, Trajectory2D, Transform2D  # noqa: F401
from proto.models.maps import (GRID_CODES, ExploreTarget, LoopClosures2D, MapRevision, Path2D,  # noqa: F401
                               TraversabilityMap)
from proto.models.queries import (  # noqa: F401
    MapQuery,
    PlanQuery,
    PoseQuery,
    RelocalizeQuery,
    RelocalizeResult2D,
    parse_map_query,
    parse_plan_query,
    parse_pose_query,
    parse_relocalize_query,
)
from proto.models.sensors import LaserScan2D, LineLaserScanner, Odometry2D, SpinningSweep, TurntableFrame  # noqa: F401
from proto.models.status import ErrorReply, RobotStatus, ScanAck, ServiceStatus  # noqa: F401

__all__ = ['MAX_BEAMS', 'MAX_TRAJECTORY', 'MAX_STAMP', 'KNOWN_ERROR_CODES', 'MAX_SWEEP_LINES', 'MAX_SWEEP_POINTS', 'MAX_SWEEP_SECONDS', 'Pose2D', 'Pose3D', 'LaserScan2D', 'SpinningSweep', 'Odometry2D', 'PoseEstimate2D', 'Transform2D', 'Trajectory2D', 'ScanAck', 'ErrorReply', 'RobotStatus', 'ServiceStatus', 'PoseQuery', 'parse_pose_query', 'RelocalizeQuery', 'RelocalizeResult2D', 'parse_relocalize_query', 'LineLaserScanner', 'TurntableFrame', 'TraversabilityMap', 'GRID_CODES', 'PlanQuery', 'Path2D', 'ExploreTarget', 'MapQuery', 'parse_plan_query', 'parse_map_query', 'MapRevision', 'LoopClosures2D']
