"""The 2D laser frontend: scan-to-local-map matching with keyframes.

Like Cartographer's local SLAM, it keeps its own drifting "local" frame: each
scan is matched against the last keyframes placed in that frame, so the
frontend never waits for, nor jumps with, the global optimizer. Out come, per
scan, its pose relative to the current keyframe and, when a new keyframe is
made, the relative-pose factor linking it to the previous one.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from frontends.ccf import CCFConfig, ExtendedCCF
from frontends.combined import CombinedConfig, CombinedMatcher
from frontends.cox import CoxConfig, ExtendedCox
from proto.errors import BadInput
from proto.factors import RelativePoseFactor
from frontends.icp2d import ROUGHNESS_NOISE, ICPConfig, PointToLineICP
from frontends.idc import ExtendedIDC, IDCConfig
from frontends.matching import IDEAL_SENSOR, MatchResult
from frontends.projection import ProjectionConfig, projection_filter_placed
from frontends.scan2d import ScanPoints, make_scan_points
from proto.se2 import between, compose, tangent_error, tangent_to_world, wrap


# The 2D matchers the frontend can use (make_matcher builds them).
MATCHERS = ("icp", "cox", "ccf", "idc", "combined")
MATCHER_CONFIGS = ("icp", "cox", "ccf", "idc")  # Laser2DConfig fields with a noise model


class Laser2DConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    matcher: str = Field("icp", description="scan matcher for local matching: " + ", ".join(MATCHERS))
    keyframe_distance: float = Field(0.25, gt=0, description="m moved before a new keyframe")
    keyframe_angle: float = Field(0.17, gt=0, description="rad turned before a new keyframe")
    local_map_keyframes: int = Field(15, ge=1)
    max_range: float = Field(40.0, gt=0, description="beams beyond this are ignored (m)")
    min_points: int = Field(30, ge=3)
    min_inlier_ratio: float = Field(0.25, ge=0, le=1, description="below: the match is not used")
    novel_inlier_ratio: float = Field(0.6, ge=0, le=1, description="below: the scan is a keyframe sooner")
    normal_neighbours: int = Field(7, ge=3)
    normal_radius: float = Field(0.5, gt=0)
    # When the match from odometry's guess fails: try standing still, constant velocity and
    # odometry's translation reversed (wheel encoders that read reversing as forward driving),
    # and take a match only if it explains at least retry_inlier_ratio of the scan.
    retry_guesses: bool = True
    retry_inlier_ratio: float = Field(0.6, ge=0, le=1)
    # Odometry noise for scans the matcher could not place (per metre / per radian).
    odometry_fallback_sigma: tuple[float, float] = (0.2, 0.2)
    # Odometry between consecutive scans as the matcher's prior (per metre / per
    # radian). Off by default: on Intel and FR079 the scans alone match better
    # (FR079's short relations: 0.058 m with a (0.2, 0.2) prior, 0.022 m without).
    odometry_prior_sigma: tuple[float, float] | None = None
    # Lu's projection filter before matching: drop the scan's points no recent
    # keyframe could see (behind walls, out of view).
    projection_filter: bool = False
    projection_keyframes: int = Field(3, ge=1, description="recent keyframes the projection filter checks")
    projection: ProjectionConfig = ProjectionConfig()
    # The local match's covariance from the roughness model (the scan's own roughness; fitted on
    # Intel, checked on FR079: frontends/icp2d.py); the loop verifier and Lu-Milios matches keep
    # their own ICPConfig (the residual model their gates are tuned to). Full logs, offline
    # (benchmarks/offline_pipeline.py): Intel 0.0141 m / 0.215 deg, FR079 0.0299 m / 0.426 deg,
    # as with the residual model.
    icp: ICPConfig = ICPConfig(noise=ROUGHNESS_NOISE)
    cox: CoxConfig = CoxConfig()
    ccf: CCFConfig = CCFConfig()
    idc: IDCConfig = IDCConfig()
    combined: CombinedConfig = CombinedConfig()

    @field_validator("matcher")
    @classmethod
    def _known_matcher(cls, v: str) -> str:
        if v not in MATCHERS:
            raise ValueError(f"unknown 2D matcher {v!r}; available: {', '.join(MATCHERS)}")
        return v


@dataclass
class Keyframe:
    key: int
    stamp: float
    local_pose: np.ndarray
    scan: ScanPoints         # points with normals: what loop closure matches
    features: object         # what the local matcher made of it (matcher.describe)


@dataclass(frozen=True)
class FrontendResult:
    stamp: float
    anchor: int                  # keyframe this scan's pose is expressed in
    relative: np.ndarray         # scan pose in the anchor keyframe's frame
    covariance: np.ndarray       # of ``relative`` (anchor held fixed)
    local_pose: np.ndarray
    match: MatchResult | None    # None for the first scan or an unmatched one
    new_keyframe: Keyframe | None
    factor: RelativePoseFactor | None  # previous keyframe -> new keyframe


def odometry_covariance(delta, sigma_per_m: float, sigma_per_rad: float) -> np.ndarray:
    """A plain proportional odometry model for a relative motion delta."""
    d = float(np.hypot(delta[0], delta[1]))
    a = abs(float(delta[2]))
    st = sigma_per_m * d + 0.02 * a + 0.01
    sr = sigma_per_rad * a + 0.01 * d + np.radians(0.5)
    return np.diag([st * st, st * st, sr * sr])


def ideal_sensor(config: Laser2DConfig) -> Laser2DConfig:
    """The same config for a simulated range finder: every matcher's noise model says
    the residuals are independent and there is no systematic error."""
    return config.model_copy(update={
        name: getattr(config, name).model_copy(update={"noise": IDEAL_SENSOR})
        for name in MATCHER_CONFIGS})


def make_matcher(name: str, config: "Laser2DConfig"):
    """The 2D matcher ``name`` with its part of the frontend config."""
    if name == "icp":
        return PointToLineICP(config.icp, config.normal_neighbours, config.normal_radius)
    if name == "cox":
        return ExtendedCox(config.cox)
    if name == "ccf":
        return ExtendedCCF(config.ccf)
    if name == "idc":
        return ExtendedIDC(config.idc)
    if name == "combined":
        return CombinedMatcher(ExtendedCox(config.cox), ExtendedIDC(config.idc), config.combined)
    raise ValueError(f"unknown 2D matcher {name!r}; available: {', '.join(MATCHERS)}")


class Laser2DFrontend:
    def __init__(self, config: Laser2DConfig | None = None):
        self.config = config or Laser2DConfig()
        self.matcher = make_matcher(self.config.matcher, self.config)
        self.keyframes: deque[Keyframe] = deque(maxlen=self.config.local_map_keyframes)
        self._reference = None
        self._next_key = 0
        self._last_local: np.ndarray | None = None
        self._last_odom: np.ndarray | None = None
        self._last_step: np.ndarray | None = None   # the last scan's motion, local frame
        self.matched = 0
        self.fallbacks = 0
        self.recovered = 0    # matches found from another guess than odometry's

    @property
    def anchor(self) -> Keyframe | None:
        return self.keyframes[-1] if self.keyframes else None

    def process(self, points: np.ndarray, odom_pose, stamp: float) -> FrontendResult:
        """Place one scan (points in base_link) given the odometry pose at its stamp."""
        cfg = self.config
        odom_pose = np.asarray(odom_pose, float)
        if self.anchor is None:
            if len(points) < cfg.min_points:
                raise BadInput(f"first scan has {len(points)} valid points, need {cfg.min_points}")
            self._last_local, self._last_odom = odom_pose.copy(), odom_pose
            kf = self._add_keyframe(stamp, odom_pose, points)
            return FrontendResult(stamp, kf.key, np.zeros(3), np.diag([1e-6, 1e-6, 1e-8]),
                                  odom_pose.copy(), None, kf, None)

        motion = between(self._last_odom, odom_pose)
        guess = compose(self._last_local, motion)
        anchor = self.anchor
        match = None
        if len(points) >= cfg.min_points:
            # The reference lives in the anchor keyframe's frame (see _add_keyframe).
            guess_rel = between(anchor.local_pose, guess)
            prior = None
            if cfg.odometry_prior_sigma is not None:
                # Odometry since the last scan as a soft prior (world-additive covariance).
                B = tangent_to_world(guess_rel[2])
                prior = B @ odometry_covariance(motion, *cfg.odometry_prior_sigma) @ B.T
            used = self._visible(points, guess_rel) if cfg.projection_filter else points
            match = self.matcher.match(self._reference, used, guess_rel, prior_covariance=prior)
            # Degenerate matches are used (fused with odometry below); failed ones are not.
            if not match.usable(cfg.min_inlier_ratio, degenerate_ok=True):
                match = self._other_guesses(used, anchor, motion) if cfg.retry_guesses else None
            if match is not None:
                match = replace(match, pose=compose(anchor.local_pose, match.pose))
        if match is not None:
            local, cov = match.pose, match.covariance
            if match.degenerate:
                local, cov = self._with_odometry(local, cov, guess, anchor)
            self.matched += 1
        else:
            local = guess
            rel_prev = between(anchor.local_pose, guess)
            cov = odometry_covariance(rel_prev, *cfg.odometry_fallback_sigma)
            self.fallbacks += 1
        self._last_step = between(self._last_local, local)
        self._last_local, self._last_odom = local, odom_pose
        relative = between(anchor.local_pose, local)

        dist = np.hypot(relative[0], relative[1])
        moved = dist >= cfg.keyframe_distance
        turned = abs(relative[2]) >= cfg.keyframe_angle
        # A scan the map explains poorly (a door opened, a new room) is new
        # information: keep it sooner, so the local map follows the robot.
        novel = match is not None and match.inlier_ratio < cfg.novel_inlier_ratio and dist >= cfg.keyframe_distance / 2
        if moved or turned or novel:
            kf = self._add_keyframe(stamp, local, points)
            if match is not None:
                factor = RelativePoseFactor(anchor.key, kf.key, relative, cov, "scan", source=match.matcher)
            else:  # unmatched: odometry carries the chain, and says so
                factor = RelativePoseFactor(anchor.key, kf.key, relative, cov, "odometry", source="odometry")
            return FrontendResult(stamp, kf.key, np.zeros(3), np.diag([1e-6, 1e-6, 1e-8]),
                                  local, match, kf, factor)
        return FrontendResult(stamp, anchor.key, relative, cov, local, match, None, None)

    def checkpoint(self) -> tuple:
        """The frontend's state now (keyframes are never changed once made: a shallow copy)."""
        return (tuple(self.keyframes), self._reference, self._next_key, self._last_local, self._last_odom,
                self._last_step, self.matched, self.fallbacks, self.recovered)

    def rollback(self, state: tuple) -> None:
        """Back to a ``checkpoint``: a scan that could not be taken leaves no trace."""
        (kfs, self._reference, self._next_key, self._last_local, self._last_odom, self._last_step,
         self.matched, self.fallbacks, self.recovered) = state
        self.keyframes = deque(kfs, maxlen=self.config.local_map_keyframes)

    def restore(self, keyframes: list[tuple[int, float, np.ndarray, np.ndarray]], next_key: int,
                last_local, last_odom) -> None:
        """Resume after a restart: the last keyframes (key, stamp, local pose, points), the
        next key to give out and where the last scan was (local frame and odometry)."""
        self.keyframes.clear()
        for key, stamp, local_pose, points in keyframes[-self.config.local_map_keyframes:]:
            self._next_key = key
            self._add_keyframe(stamp, local_pose, points)
        self._next_key = next_key
        self._last_local = np.asarray(last_local, float).copy()
        self._last_odom = np.asarray(last_odom, float).copy()

    def _add_keyframe(self, stamp: float, local_pose, points) -> Keyframe:
        cfg = self.config
        scan = make_scan_points(points, cfg.normal_neighbours, cfg.normal_radius)
        features = scan if isinstance(self.matcher, PointToLineICP) else self.matcher.describe(points)
        kf = Keyframe(self._next_key, stamp, np.asarray(local_pose, float), scan, features)
        self._next_key += 1
        self.keyframes.append(kf)
        # In the new keyframe's frame: matchers with polar rules (IDC's matching
        # range) need the origin near the scans, and the numbers stay small.
        self._reference = self.matcher.build_reference(
            [(between(kf.local_pose, k.local_pose), k.features) for k in self.keyframes])
        return kf

    def _other_guesses(self, points: np.ndarray, anchor: Keyframe, motion) -> MatchResult | None:
        """When the match from odometry's guess fails, odometry itself may be wrong: a wheel
        encoder that reads reversing as forward driving (FR079), a slip, a stall. Try the
        robot standing still since the last scan, going on as it went (constant velocity) and
        odometry's translation reversed; keep the best match that clears a stricter bar
        (the scan must explain most of itself, and pin down every direction)."""
        cfg = self.config
        step = self._last_step if self._last_step is not None else np.zeros(3)
        guesses = (self._last_local, compose(self._last_local, step),
                   compose(self._last_local, np.array([-motion[0], -motion[1], motion[2]])))
        best = None
        for g in guesses:
            m = self.matcher.match(self._reference, points, between(anchor.local_pose, g))
            if m.usable(max(cfg.retry_inlier_ratio, cfg.min_inlier_ratio)) and \
                    (best is None or m.inlier_ratio > best.inlier_ratio):
                best = m
        if best is not None:
            self.recovered += 1
        return best

    def _with_odometry(self, pose, cov, guess, anchor):
        """A degenerate match (a corridor's length) fused with the odometry guess.

        The scan pins down what it can, odometry the rest: one Kalman update in the
        scan's tangent, so the factor's covariance stays bounded where the scan says
        nothing (and the graph stays solvable without a separate odometry factor).
        """
        P_odo = odometry_covariance(between(anchor.local_pose, guess), *self.config.odometry_fallback_sigma)
        info_odo = np.linalg.inv(P_odo)
        C = np.linalg.inv(np.linalg.inv(cov) + info_odo)
        step = C @ info_odo @ tangent_error(guess, pose)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        fused = np.array([pose[0] + c * step[0] - s * step[1], pose[1] + s * step[0] + c * step[1],
                          wrap(pose[2] + step[2])])
        return fused, 0.5 * (C + C.T)

    def _visible(self, points: np.ndarray, guess_rel) -> np.ndarray:
        """The projection filter: the scan's points that the last keyframes could have seen."""
        cfg = self.config
        anchor = self.anchor
        recent = list(self.keyframes)[-cfg.projection_keyframes:]
        _, keep = projection_filter_placed([(between(anchor.local_pose, k.local_pose), k.scan.points) for k in recent],
                                           points, guess_rel, cfg.projection)
        # A view the map has not seen yet (a new room) is matched whole rather than not at all.
        return points[keep] if keep.sum() >= max(cfg.min_points, len(points) // 2) else points
