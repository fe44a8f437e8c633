"""Verifying a loop-closure candidate: is keyframe k really seen from near keyframe j?

The reference is a small submap of keyframes around j placed at their current
graph poses (relative to j). A correlative search over a window absorbs the
drift, ICP refines, and the match is accepted only when the scan agrees with
the submap closely: the loop factor it yields is then a measurement, not a
guess.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from frontends.correlative import CorrelativeConfig, CorrelativeMatcher
from proto.factors import RelativePoseFactor
from frontends.icp2d import ICPConfig, PointToLineICP, Reference, build_reference
from frontends.matching import MatchResult
from frontends.scan2d import ScanPoints
from proto.se2 import between, transform_points, wrap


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
    icp: ICPConfig = ICPConfig(max_correspondence=0.3, min_correspondence=0.08, honest_normals=True)
    # A loop the graph's covariance excluded (a place hypothesis beyond the joint marginal's
    # gate) is a look-alike more often than not: it must explain more of the scan.
    strict_min_inlier_ratio: float = Field(0.85, ge=0, le=1)
    # A global search (window wider than correlative's) finds look-alikes more easily: it
    # needs a better score.
    wide_min_score: float = Field(0.6, ge=0, le=1, description="correlative score needed by a wide search")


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
        # Submaps by the caller's key (which keyframes, at which poses): successive keyframes
        # verify against the same submap until the graph's estimate moves, and its ICP
        # reference (a KD-tree) and likelihood grid cost as much as a match.
        self._submaps: OrderedDict = OrderedDict()

    def _submap(self, submap, key):
        """[reference or None, grid or None] of a submap, shared under ``key`` (None: not kept)."""
        if key is None:
            return [None, None]
        entry = self._submaps.get(key)
        if entry is None:
            entry = self._submaps[key] = [None, None]
            if len(self._submaps) > 16:
                self._submaps.popitem(last=False)
        else:
            self._submaps.move_to_end(key)
        return entry

    def verify(self, key_j: int, submap: list[tuple[np.ndarray, ScanPoints]], key_k: int,
               scan_k: ScanPoints, guess, search: bool = True,
               window: tuple[float, float] | None = None, strict: bool = False,
               icp_first: bool = True, submap_key=None) -> LoopVerdict:
        """submap: (pose relative to j, scan) pairs; guess: pose of k relative to j.

        window (m, rad): a global search, for a guess the graph is unsure of (large
        drift): when ICP from the guess fails, branch and bound over that window instead
        of the correlative default. strict: the match must hold strict_min_inlier_ratio.
        icp_first False: straight to the search (a place hypothesis: its translation is only
        "near j", from where ICP seldom converges, and a failing ICP costs twice the search).
        submap_key: a hashable that names this exact submap (its keyframes and their poses):
        its reference and grid are kept for the next verification against it.
        """
        cfg = self.config
        guess = np.asarray(guess, float)
        kept = self._submap(submap, submap_key)

        def reference_of():
            if kept[0] is None:
                kept[0] = build_reference(submap)
            return kept[0]

        def grid_of():
            if kept[1] is None:
                kept[1] = self.correlative.grid(reference_of().points if kept[0] is not None or icp_first else
                                                np.concatenate([transform_points(p, sc.points) for p, sc in submap]))
            return kept[1]

        reference = reference_of() if icp_first else None
        # ICP straight from the graph's guess is enough when drift is small; the
        # correlative search (100x the cost) runs only when that fails.
        if icp_first:
            match = self.icp.match(reference, scan_k.points, guess)
            problem = self._problem(match, strict)
        else:
            match, problem = None, "no icp from the guess"
        score = float("nan")
        used_search = False
        if problem is not None and search:
            grid = grid_of()
            if window is None:
                found, need = self.correlative.match(grid, scan_k.points, guess), cfg.min_score
            else:
                found, need = self.correlative.match_wide(grid, scan_k.points, guess, *window), cfg.wide_min_score
            score = found.score
            if score < need:
                return LoopVerdict(False, f"correlative score {score:.2f} < {need}", None, None, score)
            match = self.icp.match(reference_of(), scan_k.points, found.pose)
            problem = self._problem(match, strict)
            used_search = True
        if problem is not None:
            return LoopVerdict(False, problem, None, match, score)
        # A loop's error is not the local matcher's: the submap's keyframes carry the
        # graph's own error, so a loop weighs less than a link of the local chain.
        factor = RelativePoseFactor(key_j, key_k, match.pose, match.covariance * cfg.covariance_inflation,
                                    "loop", robust=True,
                                    source=("wide+icp" if window is not None else "correlative+icp")
                                    if used_search else "icp")
        # (a wide search's loop that ICP alone found is an "icp" loop)
        return LoopVerdict(True, "ok", factor, match, score)


    def _problem(self, match: MatchResult, strict: bool = False) -> str | None:
        cfg = self.config
        if not match.converged:
            return "icp did not converge"
        sigma = float(np.sqrt(np.linalg.eigvalsh(match.covariance[:2, :2])[-1]))
        if sigma > cfg.max_sigma:
            # A corridor: along it the match is any of many local minima.
            return f"degenerate match (sigma {sigma:.3f} m > {cfg.max_sigma})"
        need = cfg.strict_min_inlier_ratio if strict else cfg.min_inlier_ratio
        if match.inlier_ratio < need:
            return f"inlier ratio {match.inlier_ratio:.2f} < {need}"
        if match.rmse > cfg.max_rmse:
            return f"rmse {match.rmse:.3f} > {cfg.max_rmse}"
        return None


def relative_submap(center_pose, neighbours: list[tuple[np.ndarray, ScanPoints]]):
    """Express (world pose, scan) pairs relative to center_pose."""
    return [(between(center_pose, p), s) for p, s in neighbours]


# -- Lu-Milios: every pair of overlapping keyframes is a measurement ---------------------------------
class NeighbourConfig(BaseModel):
    """Lu and Milios (1997) relate every pair of scans that overlap, not only consecutive
    ones: a new keyframe is matched against the earlier keyframes near its estimated pose
    (not its anchor: the local chain links it already), each verified match a factor."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    enabled: bool = True
    radius: float = Field(1.5, gt=0, description="m between keyframe poses for their scans to overlap")
    max_angle: float = Field(np.radians(60.0), gt=0, description="rad between their headings")
    max_neighbours: int = Field(3, ge=1)
    # The last local_map_keyframes (15) are tied to the new scan already, through the
    # scan-to-map match of the frontend; a pairwise factor to them counts the same scan
    # noise twice. Full Intel: 2 gives 0.0138 m (4948 factors, iSAM2 1.8x slower, 0.65 mm
    # from the batch optimum), 15 gives 0.0141 m (1901 factors, 0.014 mm); both beat 0.0150.
    min_gap: int = Field(15, ge=2, description="keyframes back a neighbour must be (1: the anchor)")
    spacing: int = Field(3, ge=1, description="neighbours at least this many keyframes apart")
    min_inlier_ratio: float = Field(0.7, ge=0, le=1)
    max_rmse: float = Field(0.05, gt=0)
    max_sigma: float = Field(0.025, gt=0, description="largest position sigma of an accepted match (m)")
    # The estimate is good locally: a match far from it is a wrong local minimum (or a
    # loop, which is the loop search's business, with its consistency check).
    max_correction_xy: float = Field(0.15, gt=0)
    max_correction_theta: float = Field(np.radians(3.0), gt=0)
    # The new scan's noise is in its chain factor too (the local map holds the neighbours'
    # scans): a neighbour factor is not independent of the chain, and weighs less.
    covariance_inflation: float = Field(3.0, ge=1.0)
    icp: ICPConfig = ICPConfig(max_correspondence=0.3, min_correspondence=0.1)


class NeighbourMatcher:
    """Pairwise scan matching of a new keyframe against the overlapping earlier ones."""

    def __init__(self, config: NeighbourConfig | None = None):
        self.config = config or NeighbourConfig()
        self.icp = PointToLineICP(self.config.icp)
        # KD-trees of the keyframes matched lately (a neighbour is near the robot, so the same
        # few come back while it stays in one place); bounded, or a long log keeps one per keyframe
        self._references: OrderedDict[int, Reference] = OrderedDict()
        self.tried = 0
        self.accepted = 0

    def candidates(self, poses: np.ndarray, pose, new_row: int) -> list[int]:
        """Rows at least min_gap below ``new_row`` whose poses overlap ``pose``, nearest first."""
        cfg = self.config
        exclude_from = new_row - cfg.min_gap + 1
        if exclude_from <= 0:
            return []
        d = np.hypot(*(poses[:exclude_from, :2] - np.asarray(pose)[:2]).T)
        turn = np.abs(wrap(poses[:exclude_from, 2] - pose[2]))
        near = np.flatnonzero((d < cfg.radius) & (turn < cfg.max_angle))
        out: list[int] = []
        for row in near[np.argsort(d[near], kind="stable")]:
            if all(abs(int(row) - o) >= cfg.spacing for o in out):
                out.append(int(row))
                if len(out) == cfg.max_neighbours:
                    break
        return out

    _KEPT = 128   # references kept (about 20 kB each)

    def reference(self, key: int, scan: ScanPoints) -> Reference:
        ref = self._references.get(key)
        if ref is None:
            ref = self._references[key] = Reference.build(scan.points, scan.normals, scan.weights)
            if len(self._references) > self._KEPT:
                self._references.popitem(last=False)
        else:
            self._references.move_to_end(key)
        return ref

    def match(self, key_j: int, scan_j: ScanPoints, key_k: int, scan_k: ScanPoints, guess) -> RelativePoseFactor | None:
        """The factor j -> k if k's scan matches j's near ``guess`` (k relative to j)."""
        cfg = self.config
        self.tried += 1
        guess = np.asarray(guess, float)
        m = self.icp.match(self.reference(key_j, scan_j), scan_k.points, guess)
        if not m.converged or m.inlier_ratio < cfg.min_inlier_ratio or m.rmse > cfg.max_rmse:
            return None
        if float(np.sqrt(np.linalg.eigvalsh(m.covariance[:2, :2])[-1])) > cfg.max_sigma:
            return None
        corr = between(guess, m.pose)
        if np.hypot(corr[0], corr[1]) > cfg.max_correction_xy or abs(corr[2]) > cfg.max_correction_theta:
            return None
        self.accepted += 1
        return RelativePoseFactor(key_j, key_k, m.pose, m.covariance * cfg.covariance_inflation, "scan",
                                  robust=True, source="lu-milios")
