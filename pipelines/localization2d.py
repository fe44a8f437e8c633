"""Localization on a saved map (AMOS self-localization; Cartographer's pure localization).

    odometry ───────────────────────────────────────────► fuser.predict ──► published pose
    scan ─► frontend (local match, keyframes) ─► window node ◄─ map match (nearest reference scans)
                                                     └─► window solve ─► fuser.correct

The map is frozen: nothing is added to it. The robot's own keyframes live in a
sliding window (graph/window.py) chained by the local matcher and pinned to the
map by matches against the nearest reference scans, so the graph and the work per
scan stay bounded while it drives. Where it starts is found by the relocalizer
(frontends/relocalize.py): within the start prior when one is known (the odometry
frame taken as the map frame, to within ``start_sigma``), over the whole map when
not; and again over the whole map when the map matches stop agreeing with the
window (the robot was carried somewhere: kidnapped).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from frontends.laser2d import Laser2DConfig, Laser2DFrontend
from frontends.map_reference import MapMatchConfig, MapReference
from frontends.relocalize import RelocalizeResult, Relocalizer, RelocalizerConfig
from frontends.scan2d import make_scan_points, scan_message_points
from graph.fuser import FuserConfig
from graph.window import SlidingWindow2D, WindowConfig
from pipelines.contract import Capability, Counters, Outcome
from pipelines.fusion import OdometryFusion
from pipelines.records import StoredMap
from proto.errors import NotReady
from proto.models import LaserScan2D
from proto.se2 import compose, inverse, tangent_error


class LocalizationConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    laser: Laser2DConfig = Laser2DConfig()
    map_match: MapMatchConfig = MapMatchConfig()
    window: WindowConfig = WindowConfig()
    relocalizer: RelocalizerConfig = RelocalizerConfig()
    fuser: FuserConfig = FuserConfig()
    # Where the robot starts when nobody says: the odometry frame is the map frame to
    # within this (m, m, rad); None searches the whole map for the first scan.
    start_sigma: tuple[float, float, float] | None = (1.0, 1.0, np.radians(20.0))
    gate_chi2: float = Field(16.27, gt=0, description="chi-square(3) at 99.9 %: a map match beyond it disagrees")
    lost_after: int = Field(6, ge=1, description="keyframes in a row without an agreeing map match: lost")
    map_inflation: float = Field(2.0, ge=1.0, description="map-match covariance / match covariance "
                                 "(the reference scans carry the map's own error)")
    anchor_sigma: tuple[float, float, float] = Field((0.01, 0.01, 0.005))


class LaserLocalization(OdometryFusion):
    """One robot localizing with a 2D laser on a frozen map."""

    kind = "laser2d"
    capabilities = frozenset({Capability.RELOCALIZE})

    def __init__(self, name: str, stored: StoredMap, config: LocalizationConfig | None = None):
        self.name = name
        self.config = config or LocalizationConfig()
        cfg = self.config
        if not stored.keyframes:
            raise ValueError("the map holds no keyframes")
        scans = [make_scan_points(k.points, cfg.laser.normal_neighbours, cfg.laser.normal_radius)
                 for k in stored.keyframes]
        poses = stored.poses()
        self.map = MapReference(poses, scans, cfg.map_match)
        self.relocalizer = Relocalizer(poses, scans, cfg.relocalizer)
        self.frontend = Laser2DFrontend(cfg.laser)
        self.window = SlidingWindow2D(cfg.window)
        self._init_fusion(cfg.fuser)
        self.localized = False
        self.misses = 0
        self.relocalizations = 0
        self.relocalize_failures = 0
        self.map_matches = 0
        self.map_rejected = 0
        self.scans_processed = 0
        self.loops_accepted = self.loops_rejected = 0  # none: the map is frozen
        self._hint: tuple[np.ndarray, np.ndarray] | None = None  # a start prior given by a query
        self._last_points: np.ndarray | None = None
        self._anchor_key: int | None = None
        # trajectory: rows (stamp, key, relative); node poses frozen once they leave the window
        self._stamps: list[float] = []
        self._rows: list[int] = []
        self._relative: list[np.ndarray] = []
        self._node_pose: dict[int, np.ndarray] = {}
        self.update_ms: list[float] = []   # per scan

    # -- scans -------------------------------------------------------------------------------
    def add(self, msg: LaserScan2D) -> Outcome:
        """One LaserScan2D: its ranges as points in base_link (through its mount), then add_scan."""
        points, odom = scan_message_points(msg, self.config.laser.max_range)
        return replace(self.add_scan(msg.stamp, points, odom), fused=self.fused_pose())

    def add_scan(self, stamp: float, points: np.ndarray, odom_pose=None) -> Outcome:
        t0 = time.perf_counter()
        odom_pose = self._scan_odometry(stamp, odom_pose)
        result = self.frontend.process(points, odom_pose, stamp)
        self._last_scan_stamp = stamp
        self._last_points = points
        kf = result.new_keyframe
        if kf is not None:
            if not self.localized or self._hint is not None:
                self._fix(kf.key, points, odom_pose, result)
            else:
                self._track(kf.key, points, result)
        key = result.anchor if kf is None else kf.key
        if key not in self._node_pose:  # no fix yet: the frontend's dead reckoning, in the prior's frame
            self._node_pose[key] = np.asarray(result.local_pose, float).copy()
        self._anchor_key = key
        rel = result.relative
        self._stamps.append(stamp)
        self._rows.append(key)
        self._relative.append(np.asarray(rel, float))
        anchor_cov = self.window.latest_covariance() if self.localized else np.diag([1e2, 1e2, 10.0])
        pose, world_cov = self._place(self._node_pose[key], anchor_cov, result, odom_pose, stamp,
                                      correct=self.localized)
        self.scans_processed += 1
        ms = (time.perf_counter() - t0) * 1e3
        self.update_ms.append(ms)
        return Outcome(stamp, pose, world_cov, kf.key if kf is not None else None, 0, 0,
                       result.match is not None, ms)

    def _odom_to_map(self, odom_pose) -> np.ndarray:
        return np.asarray(odom_pose, float)

    def _fix(self, key: int, points, odom_pose, result) -> None:
        """The first (or a requested) fix: relocalize within the prior, or over the whole map."""
        cfg = self.config
        if self._hint is not None:
            hint, hint_cov = self._hint
        elif cfg.start_sigma is not None and not self.relocalizations and self.relocalize_failures < cfg.lost_after:
            # the start prior, until it has failed lost_after keyframes in a row: then it was wrong
            hint, hint_cov = self._odom_to_map(odom_pose), np.diag(np.square(cfg.start_sigma))
        else:
            hint = hint_cov = None
        found = self.relocalizer.relocalize(points, hint, hint_cov)
        self._hint = None
        if found.success:
            self._reset(key, found)
        else:
            self.relocalize_failures += 1

    def _reset(self, key: int, found: RelocalizeResult) -> None:
        self.window.reset(key, found.pose, found.covariance)
        self._node_pose[key] = found.pose.copy()
        self.localized = True
        self.misses = 0
        self.relocalizations += 1
        self.fuser.initialized = False  # the next correction places the filter at once

    def _track(self, key: int, points, result) -> None:
        cfg = self.config
        factor = result.factor
        delta, cov = factor.delta, factor.covariance
        P = self.window.predicted_covariance(delta, cov)
        guess = self.window.add_node(key, delta, cov)
        m = self.map.match(points, guess)
        agrees = False
        if m is not None:
            S = P + m.covariance * cfg.map_inflation
            e = tangent_error(m.pose, guess)
            agrees = float(e @ np.linalg.solve(S, e)) < cfg.gate_chi2
        if agrees:
            self.window.add_map_match(key, m.pose, m.covariance * cfg.map_inflation)
            self.map_matches += 1
            self.misses = 0
        else:
            self.map_rejected += m is not None
            self.misses += 1
        self.window.solve()
        for k in self.window.keys:
            self._node_pose[k] = self.window.poses[k]
        if self.misses >= cfg.lost_after:
            found = self.relocalizer.relocalize(points)  # the whole map: the robot may be anywhere
            if found.success:
                self._reset(key, found)
            else:
                self.relocalize_failures += 1
                self.misses = 0  # try again after another lost_after keyframes

    # -- status and queries ----------------------------------------------------------------------
    def counters(self) -> Counters:
        return Counters(scans_processed=self.scans_processed, keyframes=len(self.window), mode="localization",
                        last_scan_stamp=self.last_scan_stamp(), localized=bool(self.localized),
                        relocalizations=int(self.relocalizations))

    def relocalize(self, hint=None, hint_covariance=None) -> RelocalizeResult:
        """Search the map for the latest scan now; on success the robot continues from there."""
        if self._last_points is None:
            raise NotReady(f"robot {self.name!r} has sent no scan yet: nothing to relocalize")
        found = self.relocalizer.relocalize(self._last_points, hint, hint_covariance)
        if found.success:
            key = self._anchor_key
            # the anchor keyframe takes the found pose corrected back by the scan's offset
            rel = self._relative[-1]
            self._reset(key, replace(found, pose=compose(found.pose, inverse(rel))))
            self._node_pose[key] = self.window.poses[key]
        return found

    def set_start(self, pose, covariance) -> None:
        """A start prior (an initial pose): the next keyframe relocalizes within it."""
        self._hint = (np.asarray(pose, float), np.asarray(covariance, float))

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        if not self._stamps:
            return np.zeros(0), np.zeros((0, 3))
        anchors = np.array([self._node_pose[k] for k in self._rows])
        return np.asarray(self._stamps), compose(anchors, np.asarray(self._relative))

    @property
    def graph(self) -> SlidingWindow2D:
        return self.window
