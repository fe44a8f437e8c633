"""The message registry: every wire message type, once.

The wire's type ids (``proto.wire``), ``proto.__all__`` and the service's input dispatch
(which messages a robot may send on ``zenloc/<robot>/odom`` and ``.../scan/<sensor>``, and
which pipeline a scan type needs) are all read from ``MESSAGES``. A type id is forever:
never renumber, only append.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

from proto.models import (ErrorReply, ExploreTarget, LaserScan2D, LineLaserScanner, LoopClosures2D, MapQuery,
                          MapRevision, Odometry2D, Path2D,
                          PlanQuery, Pose2D, Pose3D, PoseEstimate2D, PoseQuery, RelocalizeQuery, RelocalizeResult2D,
                          RobotStatus, ScanAck, ServiceStatus, SpinningSweep, Trajectory2D, Transform2D,
                          TraversabilityMap, TurntableFrame)

__all__ = ["Message", "MESSAGES", "TYPE_IDS", "BY_ID", "ODOMETRY_TYPES", "SCAN_TYPES", "sensor_kind", "plural"]


@dataclass(frozen=True)
class Message:
    type_id: int
    model: type
    #: what a robot sends it as: on zenloc/<robot>/odom, or zenloc/<robot>/scan/<sensor>
    input: Optional[Literal["odom", "scan"]] = None
    #: for a scan type: the sensor kind, which names the pipeline a robot sending it needs
    sensor: Optional[str] = None
    #: how a batch of them is called in messages ("sweeps are refused")
    plural: str = ""


MESSAGES: tuple[Message, ...] = (
    Message(1, Pose2D),
    Message(2, LaserScan2D, "scan", "laser2d", "2D laser scans"),
    Message(3, Odometry2D, "odom", plural="odometry messages"),
    Message(4, PoseEstimate2D),
    Message(5, Trajectory2D),
    Message(6, ScanAck),
    Message(7, ErrorReply),
    Message(8, RobotStatus),
    Message(9, ServiceStatus),
    Message(10, PoseQuery),
    Message(11, RelocalizeQuery),
    Message(12, RelocalizeResult2D),
    Message(13, Pose3D),
    Message(14, SpinningSweep, "scan", "sweep", "sweeps"),
    Message(15, LineLaserScanner),
    Message(16, TurntableFrame, "scan", "turntable", "turntable frames"),
    Message(17, TraversabilityMap),
    Message(18, PlanQuery),
    Message(19, Path2D),
    Message(20, ExploreTarget),
    Message(21, MapQuery),
    Message(22, Transform2D),
    Message(23, MapRevision),
    Message(24, LoopClosures2D),
)

TYPE_IDS: dict[type, int] = {m.model: m.type_id for m in MESSAGES}
BY_ID: dict[int, type] = {m.type_id: m.model for m in MESSAGES}
ODOMETRY_TYPES: tuple[type, ...] = tuple(m.model for m in MESSAGES if m.input == "odom")
SCAN_TYPES: tuple[type, ...] = tuple(m.model for m in MESSAGES if m.input == "scan")
_BY_MODEL = {m.model: m for m in MESSAGES}

assert len(TYPE_IDS) == len(BY_ID) == len(MESSAGES), "type ids and models must be unique"


def sensor_kind(model: type) -> str:
    """The sensor kind of a scan message type ("laser2d", "sweep", "turntable")."""
    return _BY_MODEL[model].sensor


def plural(model: type) -> str:
    return _BY_MODEL[model].plural or f"{model.__name__} messages"
