"""The zenloc key space: every key expression used anywhere is built here.

    zenloc/<robot>/odom            pub   Odometry2D      robot -> service
    zenloc/<robot>/scan/<sensor>   pub   LaserScan2D     robot -> service
    zenloc/<robot>/pose            pub   PoseEstimate2D  service -> *, at odometry rate
                                   query PoseEstimate2D  latest, or ``?stamp=<float>``
                                                         for the pose at a time
    zenloc/<robot>/tf              pub   Transform2D     service -> *, map -> odom (REP-105), after
                                                         each correction; query: the latest
    zenloc/<robot>/trajectory      query Trajectory2D
    zenloc/<robot>/errors          pub   ErrorReply      service -> *, per rejected input
    zenloc/<robot>/ack             pub   ScanAck         service -> *, once per processed
                                                         scan (replay flow control)
    zenloc/<robot>/status          query RobotStatus
    zenloc/<robot>/map             query a zenloc map file (SQLite bytes, see service/store.py):
                                         the robot's keyframes, scans and factors
    zenloc/<robot>/relocalize      query RelocalizeResult2D: search the saved map for the
                                         robot's latest scan; ``?x=&y=&theta=&sigma_xy=&sigma_theta=``
                                         restricts it to a region (an initial pose)
    zenloc/<robot>/revision        pub   MapRevision     service -> *, when the robot's map changed
                                                         (a keyframe, a loop closure): query its map then
    zenloc/<robot>/loops           query LoopClosures2D: the accepted loop closures as segments
    zenloc/status                  query ServiceStatus

``<robot>`` and ``<sensor>`` are names (see proto.names): they can never
contain wildcards or separators, so a built key is always a concrete key.
The service declares the *_ALL wildcards below; ``parse`` maps a concrete key
received on one of them back to (robot, kind, sensor).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

from proto.errors import InvalidKey, InvalidName
from proto.names import validate_name

__all__ = [
    "PREFIX",
    "KINDS",
    "ODOM_ALL",
    "SCAN_ALL",
    "POSE_QUERY_ALL",
    "TF_QUERY_ALL",
    "tf",
    "TRAJECTORY_QUERY_ALL",
    "ROBOT_STATUS_ALL",
    "EXPLORE_QUERY_ALL",
    "PLAN_QUERY_ALL",
    "explore",
    "plan",
    "ParsedKey",
    "odom",
    "scan",
    "pose",
    "trajectory",
    "errors",
    "ack",
    "status",
    "robot_status",
    "map",
    "relocalize",
    "MAP_QUERY_ALL",
    "RELOCALIZE_QUERY_ALL",
    "parse",
    "revision",
    "loops",
    "REVISION_ALL",
    "LOOPS_QUERY_ALL",
]

PREFIX = "zenloc"

Kind = Literal["odom", "scan", "pose", "tf", "trajectory", "errors", "ack", "status", "map", "relocalize",
               "explore", "plan", "revision", "loops"]
KINDS: tuple[str, ...] = ("odom", "scan", "pose", "tf", "trajectory", "errors", "ack", "status", "map",
                          "relocalize", "explore", "plan", "revision", "loops")
# kinds that are a single chunk after the robot (scan takes a sensor chunk)
_ROBOT_LEAF_KINDS = frozenset(KINDS) - {"scan"}

ODOM_ALL = f"{PREFIX}/*/odom"
SCAN_ALL = f"{PREFIX}/*/scan/*"
# Everything under any robot: the service subscribes once and sorts by key, so a robot's
# odometry and scans reach its pipeline in the order they were sent (two subscribers run
# on two threads and can interleave them).
INPUT_ALL = f"{PREFIX}/*/**"
POSE_QUERY_ALL = f"{PREFIX}/*/pose"
TF_QUERY_ALL = f"{PREFIX}/*/tf"
TRAJECTORY_QUERY_ALL = f"{PREFIX}/*/trajectory"
ROBOT_STATUS_ALL = f"{PREFIX}/*/status"
MAP_QUERY_ALL = f"{PREFIX}/*/map"
RELOCALIZE_QUERY_ALL = f"{PREFIX}/*/relocalize"
EXPLORE_QUERY_ALL = f"{PREFIX}/*/explore"
PLAN_QUERY_ALL = f"{PREFIX}/*/plan"
REVISION_ALL = f"{PREFIX}/*/revision"
LOOPS_QUERY_ALL = f"{PREFIX}/*/loops"


@dataclass(frozen=True, slots=True)
class ParsedKey:
    robot: Optional[str]  # None only for the service-wide "zenloc/status"
    kind: Kind
    sensor: Optional[str] = None  # set only for kind == "scan"


def _robot_key(robot: str, leaf: str) -> str:
    return f"{PREFIX}/{validate_name(robot, 'robot')}/{leaf}"


def odom(robot: str) -> str:
    return _robot_key(robot, "odom")


def scan(robot: str, sensor: str) -> str:
    return _robot_key(robot, f"scan/{validate_name(sensor, 'sensor')}")


def pose(robot: str) -> str:
    return _robot_key(robot, "pose")


def tf(robot: str) -> str:
    return _robot_key(robot, "tf")


def trajectory(robot: str) -> str:
    return _robot_key(robot, "trajectory")


def errors(robot: str) -> str:
    return _robot_key(robot, "errors")


def ack(robot: str) -> str:
    return _robot_key(robot, "ack")


def status() -> str:
    return f"{PREFIX}/status"


def robot_status(robot: str) -> str:
    return _robot_key(robot, "status")


def map(robot: str) -> str:  # noqa: A001 - the key's name
    return _robot_key(robot, "map")


def relocalize(robot: str) -> str:
    return _robot_key(robot, "relocalize")


def explore(robot: str) -> str:
    return _robot_key(robot, "explore")


def plan(robot: str) -> str:
    return _robot_key(robot, "plan")


def revision(robot: str) -> str:
    return _robot_key(robot, "revision")


def loops(robot: str) -> str:
    return _robot_key(robot, "loops")


def parse(key: str) -> ParsedKey:
    """Parse a concrete zenloc key; raise InvalidKey for anything else."""
    if not isinstance(key, str):
        raise InvalidKey(f"key must be a string, got {type(key).__name__}")
    parts = key.split("/")
    if parts[0] != PREFIX:
        raise InvalidKey(f"key {key[:200]!r} is not under {PREFIX!r}/")
    try:
        if len(parts) == 2 and parts[1] == "status":
            return ParsedKey(None, "status")
        if len(parts) == 3 and parts[2] in _ROBOT_LEAF_KINDS:
            return ParsedKey(validate_name(parts[1], "robot"), parts[2])
        if len(parts) == 4 and parts[2] == "scan":
            return ParsedKey(validate_name(parts[1], "robot"), "scan", validate_name(parts[3], "sensor"))
    except InvalidName as exc:
        # callers handle key problems as InvalidKey, whatever the chunk at fault
        raise InvalidKey(f"key {key[:200]!r}: {exc}") from exc
    raise InvalidKey(f"key {key[:200]!r} is not a zenloc key (unknown layout or kind)")
