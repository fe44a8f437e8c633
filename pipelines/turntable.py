"""A robot with a camera + line-laser turntable scanner (Project 88): frames to scans to a map.

    frame (stripe or image, turntable angle) ─► triangulated points, in the scan's frame
    last frame of a 360-deg scan ─► cleaned ─► GICP with z-lock against the world cloud
        ─► keyframe + factor in the graph ─► world cloud ─► traversability grid
    queries: the grid (array, PNG), the next exploration target, a path to a goal

Odometry drives the published pose between scans, as for every robot; a scan's points
are carried into the scan's frame by odometry (the seed's robot stands still while its
turntable turns, but nothing here needs it to).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from frontends.cloud_clean import remove_outliers, voxel_down
from proto.factors import RelativePoseFactor
from frontends.registration3d import ZLockConfig, register_zlock
from proto.se2 import between, compose
from frontends.triangulation import ScannerConfig, extract_stripe, to_scanner_frame, triangulate
from graph.fuser import FuserConfig
from maps.planning import PlanError, frontier, plan
from graph.pose_graph import GraphConfig, PoseGraph2D
from maps.traversability import GridConfig, TraversabilityGrid, analyse

from pipelines.contract import Capability, Counters, Outcome
from pipelines.fusion import OdometryFusion
from proto.errors import BadInput, NotReady
from proto.models import ExploreTarget, Path2D, Pose2D, TraversabilityMap, TurntableFrame

log = logging.getLogger("zenloc.turntable")


class TurntablePipelineConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    graph: GraphConfig = GraphConfig()
    fuser: FuserConfig = FuserConfig()
    grid: GridConfig = GridConfig()
    registration: ZLockConfig = ZLockConfig()
    clean: bool = Field(True, description="statistical outlier removal on each scan")
    scan_voxel: float = Field(0.01, gt=0, description="m: each scan downsampled to this before it joins the world")
    min_points: int = Field(200, ge=1, description="a scan with fewer points is refused (nothing to register)")
    anchor_sigma: tuple[float, float, float] = Field((0.01, 0.01, 0.005), description="keyframe noise in the fuser's corrections")


@dataclass
class _Scan:
    scan_id: int
    stamp0: float
    odom0: np.ndarray
    chunks: list                # (N, 3) arrays in the scan's frame (its first frame's odometry pose)
    frames: int = 0


@dataclass
class ScanRecord:
    key: int
    stamp: float
    points: np.ndarray          # (N, 3) in the scan's own frame, cleaned and downsampled
    registration: object        # ZLockResult (None for the first scan)


class TurntableMapping(OdometryFusion):
    """A robot with a camera + line-laser turntable scanner: each full turn a keyframe."""

    kind = "turntable"
    capabilities = frozenset({Capability.CLOUD, Capability.TRAVERSABILITY, Capability.EXPLORE, Capability.PLAN})

    def __init__(self, name: str, config: TurntablePipelineConfig | None = None):
        self.name = name
        self.config = config or TurntablePipelineConfig()
        self.graph = PoseGraph2D(self.config.graph)
        self._init_fusion(self.config.fuser)
        self.scans: list[ScanRecord] = []
        self._current: _Scan | None = None
        self._grid: TraversabilityGrid | None = None
        self._grid_stamp = 0.0
        self.scans_processed = 0            # frames, as the service counts "scans" (acked messages)
        self.loops_accepted = self.loops_rejected = 0
        self.odometry_fallbacks = 0
        self._scan_odom: dict[int, np.ndarray] = {}   # each scan's odometry pose at its first frame

    # -- frames -------------------------------------------------------------------------------
    def add(self, msg: TurntableFrame) -> Outcome:
        return replace(self.add_frame(msg), fused=self.fused_pose())

    def add_frame(self, msg) -> Outcome:
        """One proto.TurntableFrame; completes its scan on the scan's last step."""
        t0 = time.perf_counter()
        odom = self._scan_odometry(msg.stamp, None)
        self._last_scan_stamp = msg.stamp
        cur = self._current
        finished = None
        if cur is not None and msg.scan_id != cur.scan_id:
            if msg.scan_id < cur.scan_id:
                raise BadInput(f"scan_id {msg.scan_id} after {cur.scan_id}: scans must not go back")
            finished = self._finish()          # the previous scan ended without its last step
            cur = None
        if cur is None:
            cur = self._current = _Scan(msg.scan_id, msg.stamp, odom, [])
        pts = self._frame_points(msg)
        if pts.shape[0]:
            # into the scan's frame: the odometry since its first frame (zero for a still robot)
            rel = between(cur.odom0, odom)
            c, s = np.cos(rel[2]), np.sin(rel[2])
            xy = pts[:, :2] @ np.array([[c, s], [-s, c]]) + rel[:2]
            cur.chunks.append(np.column_stack([xy, pts[:, 2]]))
        cur.frames += 1
        if msg.step == msg.steps - 1:
            finished = self._finish()
        self.scans_processed += 1
        if self.scans:
            last = self.scans[-1]
            pose = self.graph.pose(last.key)
            cov = self.graph.marginal_covariance(last.key)
        else:
            pose, cov = odom, np.diag([1e-4, 1e-4, 1e-5])
        return Outcome(msg.stamp, pose, cov, finished, 0, 0, finished is not None,
                       (time.perf_counter() - t0) * 1e3)

    def _frame_points(self, msg) -> np.ndarray:
        """A frame's points in the scanner frame S (base_link-aligned, on the floor)."""
        cfg = _scanner_config(msg.scanner)
        if msg.image is not None:
            stripe = extract_stripe(np.asarray(msg.image), cfg)
            iu, iv = stripe.iu, stripe.rows.astype(float)
        else:
            iu = np.asarray(msg.stripe_columns, float)
            iv = np.asarray(msg.stripe_rows, float)
            iu = np.where(iu < 0, np.nan, iu)
        ok = np.isfinite(iu)
        if not ok.any():
            return np.zeros((0, 3))
        cam = triangulate(iu[ok], iv[ok], cfg)
        return to_scanner_frame(cam, float(msg.turntable_angle), cfg)

    # -- a complete scan ----------------------------------------------------------------------
    def _finish(self) -> int | None:
        cur, self._current = self._current, None
        pts = np.concatenate(cur.chunks) if cur.chunks else np.zeros((0, 3))
        if self.config.clean and pts.shape[0] > 50:
            pts, _ = remove_outliers(pts)
        pts = voxel_down(pts, self.config.scan_voxel) if pts.shape[0] else pts
        if pts.shape[0] < self.config.min_points:
            raise BadInput(f"scan {cur.scan_id} has {pts.shape[0]} points after cleaning "
                           f"(< {self.config.min_points}): not added to the map")
        key = len(self.scans)
        if not self.scans:
            self.graph.add_keyframe(key, cur.stamp0, cur.odom0, [])
            reg = None
        else:
            prev = self.scans[-1]
            prev_pose = self.graph.pose(prev.key)
            guess = compose(prev_pose, between(self._scan_odom[prev.key], cur.odom0))   # by odometry
            world = self.world_points()
            reg = register_zlock(pts, world, guess, self.config.registration,
                                 odometry_delta=between(self._scan_odom[prev.key], cur.odom0))
            if reg.used_odometry:
                self.odometry_fallbacks += 1
                log.warning("robot %s: scan %d not registered (%s); placed by odometry", self.name, key, reg.reason)
            found = np.asarray(reg.delta, float)
            delta = between(prev_pose, found)
            factor = RelativePoseFactor(prev.key, key, delta, np.asarray(reg.covariance, float),
                                        "odometry" if reg.used_odometry else "scan", source="zlock_gicp")
            self.graph.add_keyframe(key, cur.stamp0, found, [factor])
        self._scan_odom[key] = cur.odom0
        self.scans.append(ScanRecord(key, cur.stamp0, pts, reg))
        self.graph.add_scan(cur.stamp0, key, np.zeros(3))
        self._place_keyframe(key, cur.odom0, cur.stamp0)
        self._grid = None
        return key

    def world_points(self) -> np.ndarray:
        """Every scan's points placed by the graph's current poses (map frame)."""
        if not self.scans:
            return np.zeros((0, 3))
        poses = self.graph.poses(fresh=False)
        out = []
        for rec, p in zip(self.scans, poses):
            c, s = np.cos(p[2]), np.sin(p[2])
            xy = rec.points[:, :2] @ np.array([[c, s], [-s, c]]) + p[:2]
            out.append(np.column_stack([xy, rec.points[:, 2]]))
        return np.concatenate(out)

    # -- the map and plans --------------------------------------------------------------------
    def robot_pose(self) -> np.ndarray:
        if self.fuser.initialized:
            return self.fuser.pose
        if not self.scans:
            raise NotReady(f"robot {self.name!r} has no complete scan yet")
        return self.graph.pose(self.scans[-1].key)

    def grid(self) -> TraversabilityGrid:
        if not self.scans:
            raise NotReady(f"robot {self.name!r} has no complete scan yet: no map")
        if self._grid is None:
            # the robot stands where it scanned last: its dead zone there is known safe
            poses = self.graph.poses(fresh=False)
            self._grid = analyse(self.world_points(), poses[-1, :2], self.config.grid, known_safe=poses[:, :2])
            self._grid_stamp = self.scans[-1].stamp
        return self._grid

    def explore(self):
        """(frontier or None, path to its target or None)."""
        g = self.grid()
        f = frontier(g, self.config.grid, visited=self.graph.poses(fresh=False)[:, :2])
        if f is None:
            return None, None
        try:
            path = plan(g, f.target, self.robot_pose()[:2])
        except PlanError:
            path = None
        return f, path

    def plan_to(self, goal_xy):
        return plan(self.grid(), np.asarray(goal_xy, float), self.robot_pose()[:2])

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        return self.graph.trajectory()

    def counters(self) -> Counters:
        return Counters(scans_processed=self.scans_processed, keyframes=len(self.graph),
                        last_scan_stamp=self.last_scan_stamp())

    # -- the queries, as messages --------------------------------------------------------------
    def traversability_map(self) -> TraversabilityMap:
        g = self.grid()
        return TraversabilityMap(robot=self.name, stamp=self._grid_stamp, origin_x=float(g.origin[0]),
                                 origin_y=float(g.origin[1]), resolution=float(g.resolution), cells=g.as_codes(),
                                 scans=len(self.scans), points=int(sum(len(s.points) for s in self.scans)))

    def explore_target(self) -> ExploreTarget:
        f, path = self.explore()
        stamp = self._grid_stamp
        if f is None:
            return ExploreTarget(robot=self.name, stamp=stamp, done=True)
        return ExploreTarget(
            robot=self.name, stamp=stamp, done=False, target=Pose2D(x=float(f.target[0]), y=float(f.target[1])),
            frontier_cells=len(f.cells), frontier_centroid=Pose2D(x=float(f.centroid[0]), y=float(f.centroid[1])),
            path=None if path is None else self._path_message(path))

    def plan_path(self, x: float, y: float) -> Path2D:
        try:
            path = self.plan_to((x, y))
        except PlanError as exc:
            return Path2D(robot=self.name, stamp=self._grid_stamp, success=False, reason=str(exc)[:2000],
                          goal=Pose2D(x=x, y=y))
        return self._path_message(path)

    def _path_message(self, path) -> Path2D:
        pts = np.asarray(path.xy, float).reshape(-1, 2)
        return Path2D(robot=self.name, stamp=self._grid_stamp, success=True, reason="ok",
                      start=Pose2D(x=float(pts[0, 0]), y=float(pts[0, 1])) if len(pts) else None,
                      goal=Pose2D(x=float(pts[-1, 0]), y=float(pts[-1, 1])) if len(pts) else None,
                      points=pts, length=float(path.length))


def _scanner_config(s) -> ScannerConfig:
    """The frontend's config from the wire's LineLaserScanner."""
    return ScannerConfig(pu=s.pu, pv=s.pv, qu_deg=float(np.degrees(s.qu)), qv_deg=float(np.degrees(s.qv)),
                         boom=s.boom, laser_angle_deg=float(np.degrees(s.laser_angle)),
                         mount_height=s.mount_height, laser_colour=s.laser_colour)
