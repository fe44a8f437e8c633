"""zenloc wire contract: what robots, the service and clients exchange.

* ``proto.keys``   - every zenoh key expression (built and parsed in one place)
* ``proto.models`` - frozen pydantic models; SI units; finite floats only
* ``proto.wire``   - ``encode(model) -> bytes`` / ``decode(bytes) -> model``:
  a versioned binary frame with a JSON header and raw numpy array payloads
* ``proto.errors`` - ``ProtoError`` and subclasses, each with a stable ``code``

Depends only on the standard library, numpy and pydantic, so any client can
use it without pulling in zenoh, gtsam or scipy.
"""

from proto import keys
from proto.errors import (
    DecodeError,
    EncodeError,
    InvalidKey,
    InvalidName,
    MessageTooLarge,
    ProtoError,
    ValidationFailed,
)
from proto.keys import ParsedKey
from proto.models import (
    KNOWN_ERROR_CODES,
    MAX_BEAMS,
    MAX_SWEEP_LINES,
    MAX_SWEEP_POINTS,
    MAX_SWEEP_SECONDS,
    MAX_TRAJECTORY,
    GRID_CODES,
    ErrorReply,
    ExploreTarget,
    LaserScan2D,
    LineLaserScanner,
    MapQuery,
    Path2D,
    PlanQuery,
    TraversabilityMap,
    TurntableFrame,
    Odometry2D,
    Pose2D,
    Pose3D,
    PoseEstimate2D,
    Transform2D,
    PoseQuery,
    RelocalizeQuery,
    RelocalizeResult2D,
    RobotStatus,
    ScanAck,
    ServiceStatus,
    SpinningSweep,
    Trajectory2D,
    parse_map_query,
    parse_plan_query,
    parse_pose_query,
    parse_relocalize_query,
)
from proto.names import validate_name
from proto.wire import MAX_MESSAGE_BYTES, TYPE_IDS, WIRE_VERSION, decode, encode

__all__ = [
    "keys",
    "ParsedKey",
    "validate_name",
    "ProtoError",
    "DecodeError",
    "MessageTooLarge",
    "EncodeError",
    "ValidationFailed",
    "InvalidName",
    "InvalidKey",
    "MAX_BEAMS",
    "MAX_TRAJECTORY",
    "MAX_SWEEP_LINES",
    "MAX_SWEEP_POINTS",
    "MAX_SWEEP_SECONDS",
    "MAX_MESSAGE_BYTES",
    "KNOWN_ERROR_CODES",
    "WIRE_VERSION",
    "TYPE_IDS",
    "Pose2D",
    "Pose3D",
    "LaserScan2D",
    "SpinningSweep",
    "Odometry2D",
    "PoseEstimate2D",
    "Transform2D",
    "Trajectory2D",
    "ScanAck",
    "ErrorReply",
    "RobotStatus",
    "ServiceStatus",
    "PoseQuery",
    "parse_pose_query",
    "RelocalizeQuery",
    "RelocalizeResult2D",
    "parse_relocalize_query",
    "LineLaserScanner",
    "TurntableFrame",
    "TraversabilityMap",
    "GRID_CODES",
    "PlanQuery",
    "parse_plan_query",
    "Path2D",
    "ExploreTarget",
    "MapQuery",
    "parse_map_query",
    "encode",
    "decode",
]
