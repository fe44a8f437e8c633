"""Verifying a loop-closure candidate: is keyframe k really seen from near keyframe j?

The reference is a small submap of keyframes around j placed at their current
graph poses (relative to j). A correlative search over a window absorbs the
drift, ICP refines, and the match is accepted only when the scan agrees with
the submap closely: the loop factor it yields is then a measurement, not a
guess.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .correlative import CorrelativeConfig, CorrelativeMatcher
from .factors import RelativePoseFactor
from .icp2d import ICPConfig, PointToLineICP, build_reference
from .matching import MatchResult
from .scan2d import ScanPoints
from .se2 import between


class LoopConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    min_inlier_ratio: float = Field(0.75, ge=0, le=1)
    max_rmse: float = Field(0.05, gt=0, description="point-to-line rmse of an accepted match (m)")
    min_score: float = Field(0.55, ge=0, le=1, description="correlative score needed")
    # Cartographer weighs loops ~10x below local links; measured here: full Intel
    # 0.0229 ± 0.0699 m with 1, 0.0188 ± 0.0438 m with 10 (FR079 unchanged).
    covariance_inflation: float = Field(10.0, ge=1.0, description="loop factor covariance / match covariance")
    max_sigma: float = Field(0.025, gt=0, description="largest position sigma of an accepted match (m)")
    correlative: CorrelativeConfig = CorrelativeConfig()
    icp: ICPConfig = ICPConfig(max_correspondence=0.3, min_correspondence=0.08)


@dataclass(frozen=True)
class LoopVerdict:
    accepted: bool
    reason: str
    factor: RelativePoseFactor | None
    match: MatchResult | None
    score: float


class LoopVerifier:
    def __init__(self, config: LoopConfig | None = None):
        self.config = config or LoopConfig()
        self.icp = PointToLineICP(self.config.icp)
        self.correlative = CorrelativeMatcher(self.config.correlative)

    def verify(self, key_j: int, submap: list[tuple[np.ndarray, ScanPoints]], key_k: int,
               scan_k: ScanPoints, guess, search: bool = True) -> LoopVerdict:
        """submap: (pose relative to j, scan) pairs; guess: pose of k relative to j."""
        cfg = self.config
        reference = build_reference(submap)
        guess = np.asarray(guess, float)
        # ICP straight from the graph's guess is enough when drift is small; the
        # correlative search (100x the cost) runs only when that fails.
        match = self.icp.match(reference, scan_k.points, guess)
        problem = self._problem(match)
        score = float("nan")
        used_search = False
        if problem is not None and search:
            found = self.correlative.match(self.correlative.grid(reference.points), scan_k.points, guess)
            score = found.score
            if score < cfg.min_score:
                return LoopVerdict(False, f"correlative score {score:.2f} < {cfg.min_score}", None, None, score)
            match = self.icp.match(reference, scan_k.points, found.pose)
            problem = self._problem(match)
            used_search = True
        if problem is not None:
            return LoopVerdict(False, problem, None, match, score)
        # A loop's error is not the local matcher's: the submap's keyframes carry the
        # graph's own error, so a loop weighs less than a link of the local chain.
        factor = RelativePoseFactor(key_j, key_k, match.pose, match.covariance * cfg.covariance_inflation,
                                    "loop", robust=True,
                                    source="correlative+icp" if used_search else "icp")
        return LoopVerdict(True, "ok", factor, match, score)


    def _problem(self, match: MatchResult) -> str | None:
        cfg = self.config
        if not match.converged:
            return "icp did not converge"
        sigma = float(np.sqrt(np.linalg.eigvalsh(match.covariance[:2, :2])[-1]))
        if sigma > cfg.max_sigma:
            # A corridor: along it the match is any of many local minima.
            return f"degenerate match (sigma {sigma:.3f} m > {cfg.max_sigma})"
        if match.inlier_ratio < cfg.min_inlier_ratio:
            return f"inlier ratio {match.inlier_ratio:.2f} < {cfg.min_inlier_ratio}"
        if match.rmse > cfg.max_rmse:
            return f"rmse {match.rmse:.3f} > {cfg.max_rmse}"
        return None


def relative_submap(center_pose, neighbours: list[tuple[np.ndarray, ScanPoints]]):
    """Express (world pose, scan) pairs relative to center_pose."""
    return [(between(center_pose, p), s) for p, s in neighbours]
