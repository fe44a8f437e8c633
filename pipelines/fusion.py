"""The motion model every pipeline shares: odometry moves the published pose (graph/fuser.py),
scans correct it.

    odometry ─► add_odometry ─► fuser.predict ─────────────► published pose
    scan     ─► (the pipeline's frontend and graph) ─► _place ─► fuser.correct

``OdometryFusion`` is the part of a pipeline that owns ``fuser``, ``odometry`` (the
stream's poses, to find a scan's odometry pose at its stamp), ``_last_odom_stamp``,
``_last_scan_stamp``, ``odom_processed`` and ``_global_cov`` (the graph's part of the
published covariance). ``DeadReckoning`` is a robot before its first scan: odometry only,
until the scan says which pipeline the robot needs, which then ``continue_from``\\s it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from graph.fuser import FuserConfig, PoseFuser
from pipelines.contract import FusedPose, OdometryOutcome
from pipelines.history import PoseHistory
from proto.errors import NotReady, TimeBackwards
from proto.se2 import adjoint, compose, tangent_to_world

__all__ = ["OdometryFusion", "DeadReckoning"]


@dataclass(frozen=True)
class _Offset:
    relative: np.ndarray
    covariance: np.ndarray


_AT_KEYFRAME = _Offset(np.zeros(3), np.zeros((3, 3)))


class OdometryFusion:
    """Odometry moves the published pose: the fuser's prediction, per message."""

    _FUSION_STATE = ("fuser", "odometry", "_last_odom_stamp", "odom_processed")

    def _init_fusion(self, config: FuserConfig) -> None:
        """The fusion state every pipeline starts with."""
        self.fuser = PoseFuser(config)
        self.odometry = PoseHistory()
        self._global_cov = np.zeros((3, 3))
        self._last_scan_stamp = -np.inf
        self._last_odom_stamp = -np.inf
        self.odom_processed = 0

    def continue_from(self, before: "OdometryFusion") -> None:
        """Take over the odometry a robot sent before its first scan (the filter, the stream)."""
        for field in self._FUSION_STATE:
            setattr(self, field, getattr(before, field))

    def add_odometry(self, stamp: float, pose) -> OdometryOutcome:
        if stamp < self._last_odom_stamp:
            raise TimeBackwards(f"odometry stamp {stamp:.6f} is before the previous {self._last_odom_stamp:.6f}")
        self._last_odom_stamp = stamp
        pose = np.asarray(pose, float)
        self.odometry.append(stamp, pose)
        self.fuser.predict(pose, stamp)
        self.odom_processed += 1
        return OdometryOutcome(self.fuser.pose, self.published_covariance(), bool(self.fuser.initialized))

    def published_covariance(self) -> np.ndarray:
        """What a pose query reports: the graph's marginal of the anchor keyframe (carried to
        the last scan, map frame) plus the filter's local part (match and odometry since)."""
        return self.fuser.covariance + self._global_cov

    def fused_pose(self) -> Optional[FusedPose]:
        """The published pose now, after the last correction; None before the filter has a map
        pose. Without it a robot that stands still while it scans (no odometry after the scan)
        would be answered the pose from before the scan."""
        if not self.fuser.initialized or not np.isfinite(self._last_odom_stamp):
            return None
        return FusedPose(float(self._last_odom_stamp), np.asarray(self.fuser.pose, float),
                         np.asarray(self.published_covariance(), float))

    def last_scan_stamp(self) -> Optional[float]:
        return float(self._last_scan_stamp) if np.isfinite(self._last_scan_stamp) else None

    def odometry_at(self, stamp: float) -> np.ndarray | None:
        found = self.odometry.at(stamp)
        return None if found is None else found[0]

    def _place(self, anchor_pose, anchor_cov, result, odom_pose, stamp: float, correct: bool = True):
        """The scan's map pose from its anchor keyframe's, and its covariance (map frame): the
        anchor's marginal carried to the scan plus the scan's own match uncertainty. The
        fuser is corrected with the local part only: successive scans share the anchor's
        (global) error, so feeding the marginal each scan would count it many times over;
        the published covariance adds it back (``_global_cov``)."""
        pose = compose(anchor_pose, result.relative)
        Ainv = np.linalg.inv(adjoint(result.relative))
        B = tangent_to_world(pose[2])
        self._global_cov = B @ Ainv @ anchor_cov @ Ainv.T @ B.T
        world_cov = self._global_cov + B @ result.covariance @ B.T
        if correct:
            local_cov = B @ (result.covariance + np.diag(np.square(self.config.anchor_sigma))) @ B.T
            self.fuser.correct(pose, local_cov, odom_pose)
            if self.fuser.initialized and self.fuser.stamp is None:
                self.fuser.stamp = stamp
        return pose, world_cov

    def _place_keyframe(self, key: int, odom_pose, stamp: float):
        """_place for a scan that is a keyframe itself (sweeps, turntable scans): no offset."""
        return self._place(self.graph.pose(key), self.graph.marginal_covariance(key), _AT_KEYFRAME, odom_pose, stamp)

    def _scan_odometry(self, stamp: float, odom_pose) -> np.ndarray:
        """A scan's odometry pose (its own, or the stream's at its stamp); refuses time going back."""
        if stamp < self._last_scan_stamp:
            raise TimeBackwards(f"scan stamp {stamp:.6f} is before the previous {self._last_scan_stamp:.6f}")
        if odom_pose is None:
            odom_pose = self.odometry_at(stamp)
            if odom_pose is None:
                if not len(self.odometry):
                    raise NotReady("no odometry received yet; a scan needs odometry at its stamp")
                odom_pose = self.odometry.latest[1]  # newer than all odometry: hold the last
        return np.asarray(odom_pose, float)


class DeadReckoning(OdometryFusion):
    """A robot that has sent no scan yet: its published pose is its odometry."""

    def __init__(self, config: FuserConfig | None = None):
        self._init_fusion(config or FuserConfig())
