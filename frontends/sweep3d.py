"""The spinning-laser frontend: each sweep becomes a keyframe and a relative-pose factor.

    sweep (points at their own times) + odometry at its scanlines
        ─► continuous-time match against the previous sweep (frontends/ct_match.py)
        ─► Pose2 factor previous -> this sweep, covariance (degenerate directions flagged)
        ─► the sweep deskewed into its own frame (for planes and the map)

Each sweep's scanline poses are seeded by chaining odometry onto the previous sweep's
corrected end, so the frontend's frame follows the matches, not the odometry's drift.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from frontends.ct_match import CTMatchConfig, CTMatchResult, TimedCloud, match_sweeps, matrix_to_se2, se2_to_matrix
from proto.factors import RelativePoseFactor
from frontends.laser2d import odometry_covariance
from proto.se2 import between

__all__ = ["Sweep3DConfig", "SweepResult", "SweepFrontend", "deskew"]


class Sweep3DConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    match: CTMatchConfig = CTMatchConfig()
    max_range: float = Field(30.0, gt=0, description="m: farther returns are dropped (the seed's Hokuyo reaches 30 m)")
    min_return_fraction: float = Field(0.5, gt=0, lt=1, description="fewer returns than this share of the beams: 'sparse'")
    odometry_sigma: tuple[float, float] = Field((0.05, 0.1), description="fallback factor noise per m / per rad")


@dataclass
class SweepResult:
    key: int
    stamp: float
    factor: RelativePoseFactor | None      # previous sweep -> this one (None for the first)
    pose: np.ndarray                       # (x, y, theta) in the frontend's frame
    deskewed: np.ndarray                   # (N, 3) points in this sweep's base frame at its stamp
    flags: tuple[str, ...]                 # "degenerate", "sparse", "odometry" (no match)
    match: CTMatchResult | None
    seconds: float
    lines: np.ndarray = field(repr=False, default=None)   # (L, 4, 4) corrected scanline poses


def deskew(cloud: TimedCloud, lines: np.ndarray) -> np.ndarray:
    """A sweep's points in its own base frame at its last scanline, under per-line poses."""
    rel = np.linalg.inv(lines[-1]) @ lines                       # each line in the end frame
    R, t = rel[cloud.line, :3, :3], rel[cloud.line, :3, 3]
    return np.einsum("nij,nj->ni", R, cloud.points) + t


class SweepFrontend:
    """Matches each sweep to the previous one; stateful (the previous sweep and its poses)."""

    def __init__(self, config: Sweep3DConfig | None = None):
        self.config = config or Sweep3DConfig()
        self._prev: tuple[int, TimedCloud, np.ndarray, np.ndarray, bool] | None = None  # key, cloud, lines, odom end, matched
        self._next_key = 0

    def process(self, sweep, odom_at: Callable[[float], np.ndarray]) -> SweepResult:
        """sweep: frontends.spin_geometry.SweepPoints (or points/line/line_stamps); odom_at(t) -> (x, y, theta)."""
        t0 = time.perf_counter()
        cfg = self.config
        cloud = TimedCloud.of(sweep)
        odom = np.array([odom_at(float(t)) for t in cloud.line_stamps])      # one per scanline
        odom_lines = se2_to_matrix(odom)
        flags: list[str] = []
        total, valid = getattr(sweep, "beams_total", 0), getattr(sweep, "beams_valid", 0)
        if total and valid < cfg.min_return_fraction * total:
            flags.append("sparse")
        key = self._next_key
        self._next_key += 1
        if self._prev is None:
            lines = odom_lines
            factor, match, matched = None, None, False
        else:
            pkey, pcloud, plines, podom_end, pmatched = self._prev
            # odometry's motion since the previous sweep's end, chained onto its corrected end
            seed = plines[-1] @ np.linalg.inv(se2_to_matrix(podom_end)) @ odom_lines
            match = match_sweeps(pcloud, plines, cloud, seed, cfg.match, a_matched=pmatched)
            if match.pairs == 0:
                delta = between(podom_end, odom[-1])
                factor = RelativePoseFactor(pkey, key, delta, odometry_covariance(delta, *cfg.odometry_sigma),
                                            "odometry", source="odometry")
                lines, matched = seed, False
                flags.append("odometry")
            else:
                factor = RelativePoseFactor(pkey, key, match.relative_se2, match.covariance, "scan",
                                            source="ct_match")
                lines, matched = match.b_lines, True
                if match.degenerate:
                    flags.append("degenerate")
            # the previous sweep's refined poses stay with it (they only matter for the next match)
        self._prev = (key, cloud, lines, odom[-1], matched)
        return SweepResult(key, cloud.stamp, factor, matrix_to_se2(lines[-1]), deskew(cloud, lines),
                           tuple(flags), match, time.perf_counter() - t0, lines)
