"""One robot's localization pipeline: the path of a scan from frontend to graph to fuser.

    odometry ──────────────────────────────► fuser.predict ──► published pose
    scan ─► frontend (local match) ─► graph (keyframes, loops) ─► fuser.correct

Transport-free on purpose: the zenoh layer hands it validated messages, the
offline benchmarks call it directly, and both see the same behaviour.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from frontends.factors import RelativePoseFactor
from frontends.laser2d import FrontendResult, Laser2DConfig, Laser2DFrontend, odometry_covariance
from frontends.loop_closure import LoopConfig, LoopVerifier, relative_submap
from frontends.scan2d import ScanPoints
from frontends.se2 import adjoint, between, compose, tangent_to_world
from graph.fuser import FuserConfig, PoseFuser
from graph.loops import ConsistencyConfig, LoopConsistency, LoopSearchConfig, loop_candidates
from graph.pose_graph import GraphConfig, PoseGraph2D

from .errors import NotReady, TimeBackwards
from .odom_buffer import PoseHistory


class PipelineConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    laser: Laser2DConfig = Laser2DConfig()
    graph: GraphConfig = GraphConfig()
    loop_search: LoopSearchConfig = LoopSearchConfig()
    loop: LoopConfig = LoopConfig()
    consistency: ConsistencyConfig = ConsistencyConfig()
    fuser: FuserConfig = FuserConfig()
    odometry_sigma: tuple[float, float] = Field((0.1, 0.1), description="odometry factor noise per m / per rad")
    # The local matcher already uses odometry as its prior, so a second odometry
    # factor beside each scan factor counts it twice, and a biased odometry (Intel's
    # rotation) then bends the graph: on Intel's first 400 s the relation error was
    # 0.143 m with both, 0.014 m without. Unmatched scans still get odometry factors.
    odometry_factors: bool = False
    # A wider submap gives the correlative search more to hold on to (full Intel:
    # 0.0188 ± 0.0438 m with 4 each side, 0.0145 ± 0.0123 m with 8; FR079 unchanged).
    loop_submap_half: int = Field(8, ge=0, description="keyframes each side of a loop candidate in its submap")
    loop_every: int = Field(1, ge=1, description="search loops at every n-th keyframe")
    anchor_sigma: tuple[float, float, float] = Field((0.01, 0.01, 0.005), description="keyframe noise in the fuser's corrections")


@dataclass(frozen=True)
class ScanOutcome:
    stamp: float
    pose: np.ndarray          # graph pose of the scan (map frame)
    covariance: np.ndarray
    keyframe: int | None      # key if this scan became a keyframe
    loops_accepted: int
    loops_rejected: int
    matched: bool
    processing_ms: float


@dataclass
class _KeyframeRecord:
    key: int
    scan: ScanPoints
    odom: np.ndarray


class RobotPipeline:
    def __init__(self, name: str, config: PipelineConfig | None = None):
        self.name = name
        self.config = config or PipelineConfig()
        self.frontend = Laser2DFrontend(self.config.laser)
        self.graph = PoseGraph2D(self.config.graph)
        self.verifier = LoopVerifier(self.config.loop)
        self.consistency = LoopConsistency(self.config.consistency)
        self.fuser = PoseFuser(self.config.fuser)
        self.odometry = PoseHistory()
        self.fused = PoseHistory()
        self.keyframes: list[_KeyframeRecord] = []
        self._path_length: list[float] = []
        self._anchor_cov = np.zeros((3, 3))
        self._last_scan_stamp = -np.inf
        self._last_odom_stamp = -np.inf
        self.loops_accepted = 0
        self.loops_rejected = 0
        self.loop_log: list | None = None  # set to a list to record every verification
        self.scans_processed = 0
        self.odom_processed = 0

    # -- odometry: every message moves the published pose -------------------------------
    def add_odometry(self, stamp: float, pose) -> tuple[np.ndarray, np.ndarray]:
        if stamp < self._last_odom_stamp:
            raise TimeBackwards(f"odometry stamp {stamp:.6f} is before the previous {self._last_odom_stamp:.6f}")
        self._last_odom_stamp = stamp
        pose = np.asarray(pose, float)
        self.odometry.append(stamp, pose)
        self.fuser.predict(pose, stamp)
        self.odom_processed += 1
        if self.fuser.initialized:
            self.fused.append(stamp, self.fuser.pose, self.fuser.covariance)
        return self.fuser.pose, self.fuser.covariance

    def odometry_at(self, stamp: float) -> np.ndarray | None:
        found = self.odometry.at(stamp)
        return None if found is None else found[0]

    # -- scans: the local match, the graph, the loops, the correction ------------------------
    def add_scan(self, stamp: float, points: np.ndarray, odom_pose=None) -> ScanOutcome:
        t0 = time.perf_counter()
        if stamp < self._last_scan_stamp:
            raise TimeBackwards(f"scan stamp {stamp:.6f} is before the previous {self._last_scan_stamp:.6f}")
        if odom_pose is None:
            odom_pose = self.odometry_at(stamp)
            if odom_pose is None:
                if not len(self.odometry):
                    raise NotReady("no odometry received yet; a scan needs odometry at its stamp")
                odom_pose = self.odometry.latest[1]  # newer than all odometry: hold the last
        odom_pose = np.asarray(odom_pose, float)
        result = self.frontend.process(points, odom_pose, stamp)
        self._last_scan_stamp = stamp
        accepted = rejected = 0
        if result.new_keyframe is not None:
            accepted, rejected = self._insert_keyframe(result, odom_pose, stamp)
        self.graph.add_scan(stamp, result.anchor, result.relative)
        anchor_pose = self.graph.pose(result.anchor)
        pose = compose(anchor_pose, result.relative)
        # The graph pose's uncertainty in the map frame: the anchor's marginal carried
        # to the scan, plus the scan's own match uncertainty.
        Ainv = np.linalg.inv(adjoint(result.relative))
        B = tangent_to_world(pose[2])
        world_cov = B @ (Ainv @ self._anchor_cov @ Ainv.T + result.covariance) @ B.T
        # The fuser gets only the local part: successive graph poses share the anchor's
        # (global) error, so feeding the marginal each scan would count it many times
        # over; with the local part the published pose follows the graph closely.
        local_cov = B @ (result.covariance + np.diag(np.square(self.config.anchor_sigma))) @ B.T
        self.fuser.correct(pose, local_cov, odom_pose)
        if self.fuser.initialized and self.fuser.stamp is None:
            self.fuser.stamp = stamp
        self.scans_processed += 1
        return ScanOutcome(stamp, pose, world_cov, result.new_keyframe.key if result.new_keyframe else None,
                           accepted, rejected, result.match is not None,
                           (time.perf_counter() - t0) * 1e3)

    def _insert_keyframe(self, result: FrontendResult, odom_pose, stamp: float) -> tuple[int, int]:
        kf = result.new_keyframe
        factors: list[RelativePoseFactor] = []
        if result.factor is not None:
            prev = self.keyframes[-1]
            initial = compose(self.graph.pose(prev.key), result.factor.delta)
            factors.append(result.factor)
            if self.config.odometry_factors:
                delta = between(prev.odom, odom_pose)
                factors.append(RelativePoseFactor(prev.key, kf.key, delta,
                                                  odometry_covariance(delta, *self.config.odometry_sigma),
                                                  "odometry", source="odometry"))
            step = float(np.hypot(*result.factor.delta[:2]))
        else:
            initial = kf.local_pose
            step = 0.0
        self.graph.add_keyframe(kf.key, stamp, initial, factors)
        self.keyframes.append(_KeyframeRecord(kf.key, kf.scan, odom_pose.copy()))
        self._path_length.append((self._path_length[-1] if self._path_length else 0.0) + step)
        accepted = rejected = 0
        if len(self.keyframes) % self.config.loop_every == 0:
            accepted, rejected = self._close_loops(len(self.keyframes) - 1)
        self._anchor_cov = self.graph.marginal_covariance(kf.key)
        return accepted, rejected

    def _close_loops(self, row: int) -> tuple[int, int]:
        poses = self.graph.poses(fresh=False)
        rows = loop_candidates(poses, np.asarray(self._path_length), row, self.config.loop_search)
        if not rows:
            return 0, 0
        current = self.keyframes[row]
        factors = []
        rejected = 0
        half = self.config.loop_submap_half
        expired_before = self.consistency.expired
        for j in rows:
            lo, hi = max(0, j - half), min(row - self.config.loop_search.min_separation + 1, j + half + 1)
            neighbours = [(poses[i], self.keyframes[i].scan) for i in range(lo, max(hi, j + 1))]
            submap = relative_submap(poses[j], neighbours)
            guess = between(poses[j], poses[row])
            verdict = self.verifier.verify(self.keyframes[j].key, submap, current.key, current.scan, guess)
            if verdict.accepted:
                factors.extend(self.consistency.offer(verdict.factor, poses, row))
            else:
                rejected += 1
            if self.loop_log is not None:
                self.loop_log.append((self.graph.stamps[current.key], self.keyframes[j].key, current.key,
                                      guess, verdict))
        if factors:
            self.graph.add_factors(factors)
        rejected += self.consistency.expired - expired_before
        self.loops_accepted += len(factors)
        self.loops_rejected += rejected
        return len(factors), rejected

    # -- queries ----------------------------------------------------------------------------
    def latest_pose(self) -> tuple[float, np.ndarray, np.ndarray]:
        if not self.fuser.initialized or not len(self.fused):
            raise NotReady(f"robot {self.name!r} has no pose yet (needs odometry and a first scan)")
        stamp, pose, cov = self.fused.latest
        return stamp, pose, cov

    def pose_at(self, stamp: float) -> tuple[np.ndarray, np.ndarray]:
        found = self.fused.at(stamp)
        if found is None:
            raise NotReady(f"no pose at {stamp:.6f}: outside the buffered span")
        return found

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        return self.graph.trajectory()
