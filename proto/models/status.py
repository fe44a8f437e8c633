"""Acknowledgements, error replies, robot and service status."""

from __future__ import annotations

import time
from typing import Literal, Optional

from pydantic import (
    Field,
)

from proto.models.common import CodeName, Count, Finite, RobotName, _Model
from proto.models.estimates import PoseEstimate2D

__all__ = ['ErrorReply', 'RobotStatus', 'ScanAck', 'ServiceStatus']


class ScanAck(_Model):
    seq: Count = Field(description="LaserScan2D.seq being acknowledged")
    stamp: Finite = Field(gt=0, description="LaserScan2D.stamp being acknowledged, seconds")
    accepted: bool = Field(description="False if the scan was dropped or rejected")
    pose: Optional[PoseEstimate2D] = Field(None, description="estimate at the scan stamp, if any")
    processing_ms: Finite = Field(ge=0, description="service-side processing time, milliseconds")


_MAX_MESSAGE = 2000
_MAX_KEY = 1024


class ErrorReply(_Model):
    code: CodeName = Field(description="machine-readable cause; see KNOWN_ERROR_CODES")
    message: str = Field(max_length=_MAX_MESSAGE, description="human-readable detail")
    key: str = Field("", max_length=_MAX_KEY, description="key expression the bad input arrived on")
    stamp: Finite = Field(ge=0, description="wall-clock time the reply was generated, UNIX seconds")
    seq: Optional[Count] = Field(None, description="seq of the offending scan, if known")

    @classmethod
    def make(cls, code: str, message: str, key: str = "", seq: Optional[int] = None) -> "ErrorReply":
        """Build a reply now, truncating text that a peer may have made arbitrarily long."""
        if len(message) > _MAX_MESSAGE:
            message = message[: _MAX_MESSAGE - 3] + "..."
        if len(key) > _MAX_KEY:
            key = key[: _MAX_KEY - 3] + "..."
        return cls(code=code, message=message, key=key, stamp=time.time(), seq=seq)

    @classmethod
    def from_exception(cls, exc: BaseException, key: str = "", seq: Optional[int] = None) -> "ErrorReply":
        """ProtoErrors carry their own code; anything else is "internal"."""
        return cls.make(getattr(exc, "code", "internal"), str(exc) or type(exc).__name__, key, seq)


class RobotStatus(_Model):
    name: RobotName
    odom_received: Count = 0
    odom_rejected: Count = 0
    odom_coalesced: Count = Field(0, description="odometry messages superseded unprocessed by a newer one while "
                                  "the robot was behind (a dense stream is thinned, never refused)")
    scans_received: Count = 0
    scans_processed: Count = 0
    scans_rejected: Count = 0
    keyframes: Count = 0
    loop_closures_accepted: Count = 0
    loop_closures_rejected: Count = 0
    queue_depth: Count = 0
    last_stamp: Optional[Finite] = Field(None, description="stamp of the newest input, seconds")
    last_scan_stamp: Optional[Finite] = Field(
        None, description="stamp of the newest processed scan (stored, with --data-dir): a resuming robot "
                          "sends what comes after it")
    restoring: bool = Field(False, description="still loading its stored map: counters not final yet")
    mode: Literal["mapping", "localization"] = Field("mapping", description="localization: on a saved map")
    loop_closures_pending: Count = Field(0, description="verified, waiting for a consistent second one")
    loop_precision: Optional[Finite] = Field(
        None, ge=0, le=1, description="share of accepted loop closures the current solution violates by no more "
                                      "than 20 cm and 1 deg (None: no loops yet)")
    loop_closures_violated: Count = 0
    localized: bool = Field(False, description="localization mode: the robot has a fix on the map")
    relocalizations: Count = Field(0, description="localization mode: fixes found by searching the map")
    degenerate_scans: Count = Field(0, description="scans (sweeps) whose match left a direction to odometry "
                                                   "(a corridor): their factor's covariance is wide along it")
    sparse_scans: Count = Field(0, description="scans (sweeps) with returns on fewer than half of their beams")
    errors_by_code: dict[CodeName, Count] = Field(default_factory=dict)
    worker_restarts: Count = Field(0, description="times its pipeline process died and was started again "
                                                  "(restored from the store when the service has one)")
    host: Optional[str] = Field(None, max_length=64, description="the service host that owns the robot (a fleet "
                                                                 "of hosts on one PostgreSQL store)")


class ServiceStatus(_Model):
    version: str = Field(min_length=1, max_length=64)
    uptime_s: Finite = Field(ge=0, description="seconds since service start")
    robots: list[RobotStatus] = Field(default_factory=list)
    unattributed_errors: dict[CodeName, Count] = Field(
        default_factory=dict, description="refused input no robot's status counts, by code: keys naming no "
                                          "valid robot (no errors key to answer on), robots not created yet")
