"""Matching a scan against a saved map of reference scans (AMOS self-localization).

The map is the exploration phase's result: keyframe scans at their globally
consistent poses. A new scan is matched against the reference scans nearest to
its predicted pose (AMOS took the single nearest; a few neighbours placed
together cover what one scan alone does not see), in the nearest keyframe's
frame, so the match and its covariance are those of an ordinary scan match.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from frontends.icp2d import ICPConfig, PointToLineICP, build_reference
from frontends.matching import MatchResult
from frontends.scan2d import ScanPoints
from proto.se2 import between, compose, wrap


class MapMatchConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    neighbours: int = Field(6, ge=1, description="reference scans placed together for one match")
    radius: float = Field(4.0, gt=0, description="reference scans farther than this from the guess are not used (m)")
    heading_weight: float = Field(1.0, ge=0, description="m per rad when ranking references by pose distance")
    min_inlier_ratio: float = Field(0.5, ge=0, le=1)
    max_rmse: float = Field(0.06, gt=0, description="point-to-line rmse of a usable match (m)")
    icp: ICPConfig = ICPConfig(max_correspondence=0.5, min_correspondence=0.08)
    cache: int = Field(256, ge=0, description="references kept built (a robot revisits the same places)")


@dataclass(frozen=True)
class MapMatch:
    pose: np.ndarray          # map frame
    covariance: np.ndarray    # in the scan's tangent
    reference_keys: tuple     # rows of the references used
    result: MatchResult


class MapReference:
    """Reference scans at frozen map poses; ``match`` places a scan among its nearest ones."""

    def __init__(self, poses: np.ndarray, scans: list[ScanPoints], config: MapMatchConfig | None = None):
        self.config = config or MapMatchConfig()
        self.poses = np.asarray(poses, float).reshape(-1, 3)
        if len(self.poses) != len(scans) or not len(scans):
            raise ValueError(f"a map needs one scan per pose ({len(self.poses)} poses, {len(scans)} scans)")
        self.scans = scans
        self.tree = cKDTree(self.poses[:, :2])
        self.icp = PointToLineICP(self.config.icp)
        self._cache: dict[tuple, object] = {}

    def __len__(self) -> int:
        return len(self.poses)

    def nearest(self, pose, k: int | None = None) -> np.ndarray:
        """Rows of the reference scans nearest to ``pose`` (position, then heading), nearest first."""
        cfg = self.config
        k = k or cfg.neighbours
        want = min(len(self.poses), 4 * k)
        d, rows = self.tree.query(np.asarray(pose, float)[:2], k=want, distance_upper_bound=cfg.radius)
        d, rows = np.atleast_1d(d), np.atleast_1d(rows)
        ok = np.isfinite(d)
        d, rows = d[ok], rows[ok]
        if not len(rows):
            return rows
        dtheta = np.abs(wrap(self.poses[rows, 2] - pose[2]))
        order = np.argsort(d + cfg.heading_weight * dtheta)
        return rows[order[:k]]

    def match(self, points: np.ndarray, guess) -> MapMatch | None:
        """The scan's map pose from ``guess`` (map frame), or None when it does not fit the map."""
        cfg = self.config
        guess = np.asarray(guess, float)
        rows = self.nearest(guess)
        if not len(rows):
            return None
        key = tuple(sorted(int(r) for r in rows))
        centre = key[0]
        ref = self._cache.get(key)
        if ref is None:
            ref = build_reference([(between(self.poses[centre], self.poses[r]), self.scans[r]) for r in key])
            if cfg.cache:
                if len(self._cache) >= cfg.cache:
                    self._cache.pop(next(iter(self._cache)))
                self._cache[key] = ref
        m = self.icp.match(ref, points, between(self.poses[centre], guess))
        if not m.converged or m.inlier_ratio < cfg.min_inlier_ratio or m.rmse > cfg.max_rmse:
            return None
        world = compose(self.poses[centre], m.pose)
        # The covariance is in the scan's own tangent: unchanged by placing the match in the map.
        return MapMatch(world, m.covariance, key, replace(m, pose=world))
