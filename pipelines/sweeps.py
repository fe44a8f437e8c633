"""A robot with a spinning 2D laser: the path of one sweep from frontend to graph to fuser.

    odometry ─────────────────────────────────────────────► fuser.predict ─► published pose
    sweep ─► SweepFrontend (continuous-time match to the previous sweep) ─► keyframe + factor
          ─► graph (iSAM2; earlier overlapping sweeps matched too) ─► fuser.correct
          ─► planes of the deskewed sweep: the robot's plane map (relocalization)

Every sweep is a keyframe: one sweep is 1.4 s of motion, and its factor is the match.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from frontends.ct_match import CTMatchConfig, TimedCloud, match_sweeps, se2_to_matrix
from proto.factors import RelativePoseFactor
from frontends.plane_localize import PlaneLocalizeResult, PlaneLocalizer, PlaneLocalizerConfig, PlaneMap
from frontends.planes import Plane, RegionGrowConfig, segment_planes
from proto.se2 import between, compose
from frontends.sweep3d import Sweep3DConfig, SweepFrontend, SweepResult
from frontends.voxel_features import voxel_features
from graph.fuser import FuserConfig
from maps.occupancy import place_scans
from graph.pose_graph import GraphConfig, PoseGraph2D

from frontends.spin_geometry import from_message
from pipelines.contract import Capability, Counters, Outcome
from pipelines.fusion import OdometryFusion
from proto.errors import NotReady
from proto.models import SpinningSweep


class NeighbourSweepConfig(BaseModel):
    """Lu-Milios for sweeps: each new sweep also matched against earlier ones it overlaps."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    enabled: bool = True
    radius: float = Field(1.5, gt=0, description="m between the sweeps' poses")
    min_separation: int = Field(3, ge=2, description="keyframes back (nearer ones are chained already)")
    max_matches: int = Field(2, ge=0)
    # the deskewed sweeps are rigid: one trajectory sample per sweep
    match: CTMatchConfig = CTMatchConfig(samples_per_sweep=1, schedule=((0.6, 0.8), (0.3, 0.4), (0.3, 0.25)))
    max_error: float = Field(0.05, gt=0, description="m RMS of the pairs above which a match is refused")
    min_pairs: int = Field(80, ge=1)


class SweepPipelineConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    sweep: Sweep3DConfig = Sweep3DConfig()
    graph: GraphConfig = GraphConfig()
    fuser: FuserConfig = FuserConfig()
    neighbours: NeighbourSweepConfig = NeighbourSweepConfig()
    anchor_sigma: tuple[float, float, float] = Field((0.01, 0.01, 0.005), description="keyframe noise in the fuser's corrections")
    keep_points: int = Field(20000, ge=0, description="deskewed points kept per keyframe (map, neighbours)")
    # the planes of each deskewed sweep: the robot's plane map, searched by relocalization;
    # growing over non-planar voxels on a plane finds the furniture that tells look-alike
    # rooms apart (benchmarks/bench_plane_localize.py: 61 % -> 81 % found, none wrong)
    planes: RegionGrowConfig = RegionGrowConfig(grow_nonplanar=True)
    localizer: PlaneLocalizerConfig = PlaneLocalizerConfig()


@dataclass
class SweepKeyframe:
    key: int
    stamp: float
    cloud: TimedCloud          # deskewed, strided to keep_points: one rigid "line"
    flags: tuple[str, ...]
    planes: list[Plane]        # segmented from the deskewed sweep, in its base frame


class SweepMapping(OdometryFusion):
    """A robot mapping with a spinning 2D laser: every sweep a keyframe."""

    kind = "sweep"
    capabilities = frozenset({Capability.CLOUD, Capability.RELOCALIZE})

    def __init__(self, name: str, config: SweepPipelineConfig | None = None):
        self.name = name
        self.config = config or SweepPipelineConfig()
        self.frontend = SweepFrontend(self.config.sweep)
        self.graph = PoseGraph2D(self.config.graph)
        self._init_fusion(self.config.fuser)
        self.keyframes: list[SweepKeyframe] = []
        self.scans_processed = 0
        self.loops_accepted = 0
        self.loops_rejected = 0
        self.flag_counts: dict[str, int] = {}
        self.last_result: SweepResult | None = None
        self._plane_map: tuple[int, PlaneMap] | None = None     # (keyframes it holds, map)

    def _odom_at(self, t: float) -> np.ndarray:
        found = self.odometry.at(t)
        if found is not None:
            return found[0]
        # outside the buffered span: hold the nearest end (a sweep may start before odometry)
        return self.odometry.poses[0] if t < self.odometry.stamps[0] else self.odometry.latest[1]

    def add(self, msg: SpinningSweep) -> Outcome:
        """One SpinningSweep: its ranges as timed points in base_link, then add_sweep."""
        out = self.add_sweep(msg.stamp, from_message(msg, max_range=self.config.sweep.max_range),
                             viewpoint=tuple((msg.mount.matrix() @ msg.laser.matrix())[:3, 3]))
        return replace(out, fused=self.fused_pose())

    def add_sweep(self, stamp: float, sweep, odom_pose=None, viewpoint=(0.1, 0.0, 1.0)) -> Outcome:
        """sweep: frontends.spin_geometry.SweepPoints (points at their own times, per-line stamps);
        viewpoint: the laser in base_link (m): the planes' normals face it."""
        t0 = time.perf_counter()
        odom_pose = self._scan_odometry(stamp, odom_pose)
        result = self.frontend.process(sweep, self._odom_at)
        self._last_scan_stamp = stamp
        for f in result.flags:
            self.flag_counts[f] = self.flag_counts.get(f, 0) + 1
        factors: list[RelativePoseFactor] = []
        if result.factor is None:
            initial = odom_pose
        else:
            initial = compose(self.graph.pose(result.factor.from_key), result.factor.delta)
            factors.append(result.factor)
        cloud = self._keyframe_cloud(result)
        if self.config.neighbours.enabled and self.keyframes:
            factors.extend(self._neighbour_factors(result.key, cloud, initial))
        self.graph.add_keyframe(result.key, stamp, initial, factors)
        self.keyframes.append(SweepKeyframe(result.key, stamp, cloud, result.flags,
                                            self._planes(result.deskewed, viewpoint)))
        self.graph.add_scan(stamp, result.key, np.zeros(3))
        pose, world_cov = self._place_keyframe(result.key, odom_pose, stamp)
        self.scans_processed += 1
        self.last_result = result
        return Outcome(stamp, pose, world_cov, result.key, 0, 0, result.match is not None,
                       (time.perf_counter() - t0) * 1e3)

    def _planes(self, points: np.ndarray, viewpoint) -> list[Plane]:
        f = voxel_features(points, 0.3)
        cfg = self.config.planes.model_copy(update={"viewpoint": tuple(float(v) for v in viewpoint)})
        return segment_planes(f, cfg).planes

    def relocalize(self, hint=None, hint_covariance=None) -> PlaneLocalizeResult:
        """Where the latest sweep lies on the plane map of the sweeps before it (the graph's
        poses), searched over the whole map or within the hint. Reports; moves nothing."""
        if len(self.keyframes) < 2:
            raise NotReady(f"robot {self.name!r} has {len(self.keyframes)} sweeps: no map to search yet")
        n = len(self.keyframes) - 1
        if self._plane_map is None or self._plane_map[0] != n:
            poses = self.graph.poses(fresh=True)
            self._plane_map = (n, PlaneMap.from_sweeps([(poses[i], kf.planes)
                                                        for i, kf in enumerate(self.keyframes[:n])]))
        prior = None if hint is None else (np.asarray(hint, float), np.asarray(hint_covariance, float))
        localizer = PlaneLocalizer(self._plane_map[1], self.config.localizer)
        return localizer.localize(self.keyframes[-1].planes, prior)

    def _keyframe_cloud(self, result: SweepResult) -> TimedCloud:
        pts = result.deskewed
        n = self.config.keep_points
        if pts.shape[0] > n > 0:
            pts = pts[:: int(np.ceil(pts.shape[0] / n))]
        return TimedCloud(pts, np.zeros(pts.shape[0], np.int64), np.array([result.stamp]))

    def _neighbour_factors(self, key: int, cloud: TimedCloud, pose: np.ndarray) -> list[RelativePoseFactor]:
        cfg = self.config.neighbours
        if len(self.keyframes) < cfg.min_separation:
            return []
        poses = self.graph.poses(fresh=False)
        older = poses[: len(self.keyframes) - cfg.min_separation + 1]
        d = np.hypot(*(older[:, :2] - pose[:2]).T)
        out = []
        for j in np.argsort(d)[: cfg.max_matches]:
            if d[j] > cfg.radius:
                break
            kf = self.keyframes[j]
            guess = between(poses[j], pose)
            m = match_sweeps(kf.cloud, se2_to_matrix(np.zeros(3))[None], cloud, se2_to_matrix(guess)[None],
                             cfg.match)
            ok = m.pairs >= cfg.min_pairs and m.rms <= cfg.max_error and not m.degenerate
            if not ok:
                self.loops_rejected += 1
                continue
            self.loops_accepted += 1
            out.append(RelativePoseFactor(kf.key, key, m.relative_se2,
                                          m.covariance, "loop",
                                          robust=True, source="ct_match_rigid"))
        return out

    # -- status and queries -----------------------------------------------------------------------
    def counters(self) -> Counters:
        return Counters(scans_processed=self.scans_processed, keyframes=len(self.graph),
                        loops_accepted=self.loops_accepted, loops_rejected=self.loops_rejected,
                        last_scan_stamp=self.last_scan_stamp(),
                        degenerate_scans=self.flag_counts.get("degenerate", 0),
                        sparse_scans=self.flag_counts.get("sparse", 0))

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        return self.graph.trajectory()

    def world_points(self) -> np.ndarray:
        """Every keyframe's deskewed (kept) points at the graph's current poses: the robot's 3D
        map (map frame; what ``map?format=ply`` sends)."""
        if not self.keyframes:
            raise NotReady(f"robot {self.name!r} has no sweep yet: no map")
        return place_scans(self.graph.poses(fresh=False), [kf.cloud.points for kf in self.keyframes])[0]
