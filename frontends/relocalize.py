"""Relocalization, the kidnapped robot: where in a saved map is this scan, with no prior?

The map (keyframe poses in the map frame, each keyframe's scan in its own frame)
becomes, once at load (Intel, 2,900 keyframes: ~2 s):

* which map cells are walls: every keyframe beam is traced, and a cell the map's
  beams crossed more often than they ended in (a person, a door that moved) is
  left out; what stays is the static map;
* one likelihood grid over the whole map (a Gaussian of the distance to the
  nearest static cell, as the correlative matcher's) and its max-pooled pyramid,
  the bounds of a branch-and-bound search (Olson 2009; Cartographer's fast
  correlative matcher): a pyramid cell holds the best leaf cell under it, so the
  mean over the scan points at a coarse cell bounds every pose below it;
* a mask of the poses worth searching: within ``reach`` of a keyframe (the robot
  drove there when the map was made, so its scan can look like the map's);
* one point-to-line ICP reference of the static map points with normals.

A query searches every heading (360 deg at ``step_theta``) over the whole mask,
level by level: the pyramid's bounds prune every (heading, block) that cannot
reach ``candidate_ratio`` of the best score found, and what is left at the leaf
cell is every pose that scores near the best, so a place that looks like
another (a row of identical offices, a corridor) shows up as two hypotheses
instead of a lucky pick. The few best distinct hypotheses are refined by ICP and
scored again on all the scan's points, with the map's negative information: the
score is the share of returns close to a static map point times the share of
beams that do not pass through a map wall on their way. The best is returned
only when it fits (ICP inlier ratio, rmse, covariance, score, few returns in
the map's known free space) and beats the second distinct one by a margin;
anything else is a failure with its reason, not a guess.

Everything per point, beam or pose is numpy; the Python loops run over pyramid
levels and hypotheses only. Per query on Intel: ~0.2-0.5 s (one core).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.ndimage import distance_transform_edt

from frontends.icp2d import ICPConfig, PointToLineICP, Reference
from frontends.matching import UNINFORMATIVE, MatchResult
from frontends.scan2d import ScanPoints, make_scan_points
from proto.se2 import rotate_vectors, transform_points, wrap


class RelocalizerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    resolution: float = Field(0.1, gt=0, description="leaf cell of the global search (m); ICP refines from it")
    sigma: float = Field(0.15, gt=0, description="likelihood width of the search grid (m)")
    step_theta: float = Field(np.radians(1.5), gt=0, description="heading step of the search (rad)")
    levels: int = Field(4, ge=1, le=8, description="pyramid levels: the top block is resolution * 2**levels")
    search_points: int = Field(90, ge=10, description="scan points used in the search")
    search_voxel: float = Field(0.2, ge=0, description="the search points are spread over space at this cell (m)")
    max_point_range: float = Field(30.0, gt=0, description="scan points farther than this are dropped (m)")
    reach: float = Field(1.5, gt=0, description="poses farther than this from every keyframe are not searched (m)")
    candidate_ratio: float = Field(0.8, gt=0, le=1,
                                   description="leaf poses scoring this fraction of the best are hypotheses")
    max_nodes: int = Field(400_000, ge=1000, description="per level; beyond it the search keeps the best bounds")
    max_candidates: int = Field(8, ge=1, description="distinct hypotheses refined by ICP")
    distinct_xy: float = Field(0.3, gt=0, description="hypotheses this far apart are distinct (m)")
    distinct_theta: float = Field(np.radians(6.0), gt=0, description="or this far apart in heading (rad)")
    min_score: float = Field(0.45, ge=0, le=1, description="search score (mean likelihood) needed")
    # Calibrated on Intel (250 whole-map queries, seeds 0 and 1; 150 second-half scans in a
    # first-half map, seed 1): 0.75 made no wrong answer in the whole map and 2 of 150 in the
    # half map (scans from places the half map lacks, matched to look-alikes); 0.8 made none
    # in either but fails 6-8 % of the whole-map queries (changed doors, moved chairs).
    min_fit: float = Field(0.75, ge=0, le=1, description="refined score needed")
    max_margin: float = Field(0.95, gt=0, le=1,
                              description="second distinct refined score / best must be below this")
    max_contradicted: float = Field(0.12, ge=0, le=1, description="share of returns allowed in the map's free space")
    min_inlier_ratio: float = Field(0.7, ge=0, le=1)
    max_rmse: float = Field(0.06, gt=0, description="point-to-line rmse of an accepted pose (m)")
    max_sigma: float = Field(0.05, gt=0, description="largest position sigma of an accepted pose (m)")
    # Intel, 97 correct whole-map answers vs the pipeline's poses: mean NEES 2.1 with 1, 0.52
    # with 4; 2 leaves room for the map's own error between passes, which that test cannot see.
    covariance_inflation: float = Field(2.0, ge=1.0, description="returned covariance / match covariance "
                                        "(the map's own error is not in the match's)")
    fit_sigma: float = Field(0.05, gt=0, description="likelihood width of the refined score (m)")
    see_through_stop: float = Field(0.3, ge=0, description="a beam's last stretch before its return is not "
                                    "checked against the map's walls (m)")
    min_occupancy: float = Field(0.3, ge=0, le=1, description="a map cell is a wall when the map's beams "
                                 "ended in it this share of the times they reached it")
    free_crossings: int = Field(2, ge=1, description="map beams through a cell that make it known free space")
    free_clearance: float = Field(0.25, ge=0, description="known free space is this far from any wall (m)")
    map_voxel: float = Field(0.04, ge=0, description="map points are thinned to one per cell of this (m)")
    normal_neighbours: int = Field(7, ge=3)
    normal_radius: float = Field(0.5, gt=0)
    icp: ICPConfig = ICPConfig(max_correspondence=0.4, min_correspondence=0.08)


@dataclass(frozen=True)
class RelocalizeResult:
    success: bool
    pose: np.ndarray           # (x, y, theta) in the map frame; on failure the best rejected guess, or NaN
    covariance: np.ndarray     # 3x3 in the pose's local tangent (gtsam Pose2 convention)
    score: float               # refined score in [0, 1]: mean likelihood of all scan points x share of
                               # beams that cross no map wall
    keyframe: int              # row of the map keyframe nearest the pose (-1: none)
    candidates_tried: int      # distinct hypotheses refined by ICP
    reason: str                # "ok" or why it failed
    seconds: float
    margin: float = 0.0        # second distinct hypothesis' refined score / best (0: no rival)
    search_score: float = 0.0  # best score of the global search (mean likelihood of the search points)
    match: MatchResult | None = None
    # refined hypotheses, best first: x, y, theta, score, fit (returns near the map), share of beams
    # through a map wall, share of returns in the map's free space
    hypotheses: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))

    @property
    def confidence(self) -> float:
        """0 when failed; else how clearly the pose beats the next distinct one, in (0, 1]."""
        return float(1.0 - self.margin) if self.success else 0.0


@dataclass(frozen=True)
class _Grid:
    origin: np.ndarray     # map coordinates of cell (0, 0)
    resolution: float
    levels: list           # level k: (H, W) float32, max of level 0 over [y, y + 2^k) x [x, x + 2^k)
    masks: list            # level k: (H, W) bool, some leaf pose in the block is searchable
    occupied: np.ndarray   # (H, W) bool, a static map point in the cell
    known_free: np.ndarray  # (H, W) bool, the map's beams crossed it and no wall is near

    @property
    def shape(self) -> tuple[int, int]:
        return self.levels[0].shape


class Relocalizer:
    """A saved map, indexed once for global localization of single scans."""

    def __init__(self, poses: np.ndarray, scans, config: RelocalizerConfig | None = None):
        """poses: (N, 3) keyframe poses in the map frame; scans: N keyframe scans in their
        own frames, each a ScanPoints or an (n_i, 2) array of beam-ordered points."""
        self.config = c = config or RelocalizerConfig()
        self.poses = np.asarray(poses, float).reshape(-1, 3)
        if len(self.poses) != len(scans) or not len(self.poses):
            raise ValueError(f"need one scan per keyframe pose and at least one: {len(self.poses)} poses, "
                             f"{len(scans)} scans")
        t0 = time.perf_counter()
        described = [s if isinstance(s, ScanPoints) else
                     make_scan_points(np.asarray(s, float).reshape(-1, 2), c.normal_neighbours, c.normal_radius)
                     for s in scans]
        pts = np.concatenate([transform_points(p, s.points) for p, s in zip(self.poses, described)])
        nrm = np.concatenate([rotate_vectors(p[2], s.normals) for p, s in zip(self.poses, described)])
        wts = np.concatenate([s.weights for s in described])
        owner = np.repeat(np.arange(len(described)), [len(s) for s in described])
        if len(pts) < 3:
            raise ValueError("the map has fewer than 3 points")
        self.origin, self.shape = self._geometry(pts)
        # Walls, not passers-by: a cell the map's own beams crossed more often than they
        # ended in is no wall (a person, a door that moved), so it is left out.
        static, crossings = self._static_cells(pts, owner)
        keep = static[self._cells(pts)]
        self.static_fraction = float(keep.mean())
        pts, nrm, wts = pts[keep], nrm[keep], wts[keep]
        if len(pts) < 3:
            raise ValueError("the map has fewer than 3 static points")
        self.points = pts
        thin = _voxel_indices(pts, c.map_voxel)
        self.reference = Reference.build(pts[thin], nrm[thin], wts[thin])
        self.icp = PointToLineICP(c.icp)
        self.grid = self._build_grid(pts, static, crossings)
        self.load_seconds = time.perf_counter() - t0

    # -- map side, once ------------------------------------------------------------------
    def _geometry(self, pts: np.ndarray):
        c = self.config
        res = c.resolution
        # Any scan point of a searched pose lands inside: the margin holds the longest
        # beam beyond the farthest searchable pose, plus a top block.
        lo_area = np.minimum(pts.min(axis=0), self.poses[:, :2].min(axis=0) - c.reach)
        hi_area = np.maximum(pts.max(axis=0), self.poses[:, :2].max(axis=0) + c.reach)
        margin = c.max_point_range + (2 ** c.levels + 2) * res
        lo = lo_area - margin
        shape = tuple(int(v) for v in (np.ceil((hi_area + margin - lo) / res).astype(int) + 1)[::-1])
        return lo, shape                                     # rows = y, cols = x

    def _cells(self, pts: np.ndarray) -> np.ndarray:
        """Flat cell index of map points."""
        cells = np.floor((pts - self.origin) / self.config.resolution).astype(np.int64)
        return cells[:, 1] * self.shape[1] + cells[:, 0]

    def _static_cells(self, pts: np.ndarray, owner: np.ndarray, chunk: int = 400_000) -> np.ndarray:
        """Flat bool: the cell holds returns and the map's beams ended there at least
        ``min_occupancy`` of the times they reached it."""
        c = self.config
        res = c.resolution
        size = self.shape[0] * self.shape[1]
        hits = np.bincount(self._cells(pts), minlength=size)
        origins = self.poses[owner, :2]
        d = pts - origins
        r = np.hypot(d[:, 0], d[:, 1])
        step = 0.7 * res
        n = np.maximum(np.floor((np.minimum(r, c.max_point_range) - c.see_through_stop) / step), 0).astype(np.int64)
        u = d / np.maximum(r, 1e-9)[:, None]
        passes = np.zeros(size, dtype=np.int64)
        # Every beam sampled from its origin to just before its return, in chunks of samples.
        ends = np.cumsum(n)
        start = 0
        while start < len(n):
            stop = int(np.searchsorted(ends, (ends[start - 1] if start else 0) + chunk, side="right"))
            stop = max(stop, start + 1)
            sel = np.arange(start, stop)
            beam = np.repeat(sel, n[sel])
            first = np.repeat(ends[sel] - n[sel], n[sel])
            t = (np.arange(ends[sel][0] - n[sel][0], ends[sel][-1]) - first + 1) * step
            q = origins[beam] + u[beam] * t[:, None]
            cells = np.floor((q - self.origin) / res).astype(np.int64)
            passes += np.bincount(cells[:, 1] * self.shape[1] + cells[:, 0], minlength=size)
            start = stop
        # Samples are ~1.4 per crossed cell: count crossings, not samples.
        crossings = passes / (res / step)
        return (hits > 0) & (hits >= c.min_occupancy * (hits + crossings)), crossings

    def _build_grid(self, pts: np.ndarray, static: np.ndarray, crossings: np.ndarray) -> _Grid:
        c = self.config
        res = c.resolution
        shape = self.shape
        free = ~static.reshape(shape)
        dist = distance_transform_edt(free) * res
        base = np.exp(-0.5 * (dist / c.sigma) ** 2).astype(np.float32)
        near = np.ones(shape, dtype=bool)
        kc = np.floor((self.poses[:, :2] - self.origin) / res).astype(int)
        near[kc[:, 1], kc[:, 0]] = False
        mask = distance_transform_edt(near) * res <= c.reach
        levels, masks = [base], [mask]
        for k in range(1, c.levels + 1):
            levels.append(_block_max(levels[-1], 2 ** (k - 1)))
            masks.append(_block_max(masks[-1], 2 ** (k - 1)))
        known_free = (crossings.reshape(shape) >= c.free_crossings) & (dist > c.free_clearance)
        return _Grid(self.origin, res, levels, masks, ~free, known_free)

    # -- per query -----------------------------------------------------------------------
    def relocalize(self, points, hint=None, hint_covariance=None) -> RelocalizeResult:
        """Place one scan (points in the robot frame, ScanPoints or (M, 2)) in the map.

        hint, hint_covariance: a pose (x, y, theta) and its world-additive 3x3
        covariance (default: 1 m and 20 deg sigmas); the search is then confined to
        the hint's 3-sigma region (position ellipse, heading interval), still only
        where the map has a keyframe within ``reach``, instead of the whole map.
        """
        t0 = time.perf_counter()
        c = self.config
        pts = points.points if isinstance(points, ScanPoints) else np.asarray(points, float).reshape(-1, 2)
        pts = pts[np.isfinite(pts).all(axis=1)]
        pts = pts[np.hypot(pts[:, 0], pts[:, 1]) <= c.max_point_range]
        if len(pts) < c.icp.min_inliers:
            return self._failed(t0, f"scan has {len(pts)} usable points, need {c.icp.min_inliers}")
        search = _spread(pts, c.search_voxel, c.search_points)
        angles, region = self._region(hint, hint_covariance)
        if not len(angles):
            return self._failed(t0, "hint region holds no heading")
        leaves, scores, explored = self._search(search, angles, region)
        if not len(scores):
            return self._failed(t0, "no map pose inside the search region" if hint is not None
                                else "no searchable pose")
        best = float(scores.max())
        if best < c.min_score:
            return self._failed(t0, f"search score {best:.2f} < {c.min_score}", search_score=best)
        hyps = self._distinct(leaves, scores)
        # Each hypothesis scored on all the scan's points: how close its returns are to
        # the map, times the share of its beams that do not cross a wall of the map.
        refined = []
        for pose in hyps:
            m = self.icp.match(self.reference, pts, pose)
            if not m.converged:   # out of iterations on the way: once more from where it got to
                m = self.icp.match(self.reference, pts, m.pose)
            fit, seen, bad = self._fit(pts, m.pose), self._see_through(pts, m.pose), self._contradicted(pts, m.pose)
            refined.append((m, fit * (1.0 - seen), fit, seen, bad))
        refined.sort(key=lambda h: -h[1])
        table = np.array([[*h[0].pose, *h[1:]] for h in refined])
        match, score = refined[0][:2]
        # The runner-up must be a distinct place: two hypotheses that ICP pulls into one
        # pose are the same answer.
        rival = max((h[1] for h in refined[1:] if self._distinct_pose(h[0].pose, match.pose)), default=0.0)
        margin = rival / max(score, 1e-9)
        cov = match.covariance * c.covariance_inflation
        kf = int(np.argmin(np.hypot(*(self.poses[:, :2] - match.pose[:2]).T)))
        problem = self._problem(match, score, margin, refined[0][4])
        return RelocalizeResult(problem is None, match.pose.copy(), cov if problem is None else UNINFORMATIVE.copy(),
                                score, kf, len(refined), problem or "ok", time.perf_counter() - t0, margin, best,
                                match, table)

    def _problem(self, match: MatchResult, score: float, margin: float, contradicted: float) -> str | None:
        c = self.config
        if not match.converged:
            return "icp did not converge"
        if match.inlier_ratio < c.min_inlier_ratio:
            return f"inlier ratio {match.inlier_ratio:.2f} < {c.min_inlier_ratio}"
        if match.rmse > c.max_rmse:
            return f"rmse {match.rmse:.3f} > {c.max_rmse}"
        sigma = float(np.sqrt(max(np.linalg.eigvalsh(match.covariance[:2, :2])[-1], 0.0)))
        if sigma > c.max_sigma:
            return f"degenerate match (sigma {sigma:.3f} m > {c.max_sigma})"
        if score < c.min_fit:
            return f"refined score {score:.2f} < {c.min_fit}"
        if contradicted > c.max_contradicted:
            return f"{contradicted:.0%} of the returns in the map's free space"
        if margin >= c.max_margin:
            return f"ambiguous: a distinct pose scores {margin:.2f} of the best"
        return None

    def _failed(self, t0: float, reason: str, search_score: float = 0.0) -> RelocalizeResult:
        return RelocalizeResult(False, np.full(3, np.nan), UNINFORMATIVE.copy(), 0.0, -1, 0, reason,
                                time.perf_counter() - t0, 0.0, search_score)

    def _region(self, hint, hint_covariance):
        """Headings to search and a filter of (level, ix, iy) blocks, from the hint."""
        c = self.config
        n = int(np.ceil(2 * np.pi / c.step_theta))
        angles = np.arange(n) * (2 * np.pi / n) - np.pi
        if hint is None:
            return angles, None
        hint = np.asarray(hint, float)
        cov = np.diag([1.0, 1.0, np.radians(20.0) ** 2]) if hint_covariance is None else \
            np.asarray(hint_covariance, float)
        half = 3.0 * np.sqrt(max(cov[2, 2], 0.0))
        if half < np.pi:
            angles = angles[np.abs(wrap(angles - hint[2])) <= half + c.step_theta / 2]
        P = 0.5 * (cov[:2, :2] + cov[:2, :2].T) + 1e-9 * np.eye(2)
        g = self.grid

        def inside(level: int, ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
            # Block centre against the 3-sigma ellipse grown by the block (a Minkowski sum
            # bound: E(9P) + ball(h) lies in E(18P + 2h^2 I)); leaves: the ellipse itself.
            size = 2 ** level
            h = (size - 1) / 2 * g.resolution * np.sqrt(2.0)
            Q = 9.0 * P if level == 0 else 18.0 * P + 2.0 * h * h * np.eye(2)
            d = np.column_stack([g.origin[0] + (ix + (size - 1) / 2) * g.resolution - hint[0],
                                 g.origin[1] + (iy + (size - 1) / 2) * g.resolution - hint[1]])
            return np.einsum("ni,ij,nj->n", d, np.linalg.inv(Q), d) <= 1.0

        return angles, inside

    def _search(self, pts: np.ndarray, angles: np.ndarray, region):
        """Branch and bound over (heading, x, y): every leaf pose within candidate_ratio of the best.

        Returns leaves (L, 3) as (x, y, theta), their scores (L,) and the nodes evaluated.
        """
        c = self.config
        g = self.grid
        H, W = g.shape
        cos, sin = np.cos(angles)[:, None], np.sin(angles)[:, None]
        qx = np.floor((cos * pts[:, 0] - sin * pts[:, 1]) / g.resolution).astype(np.int64)
        qy = np.floor((sin * pts[:, 0] + cos * pts[:, 1]) / g.resolution).astype(np.int64)
        offsets = qy * W + qx                                   # (A, n): flat offset of each point per heading
        top = c.levels
        size = 2 ** top
        iy, ix = np.nonzero(g.masks[top][::size, ::size])
        ix, iy = ix * size, iy * size
        if region is not None:
            ok = region(top, ix, iy)
            ix, iy = ix[ok], iy[ok]
        if not len(ix):
            return np.zeros((0, 3)), np.zeros(0), 0
        na = len(angles)
        a = np.repeat(np.arange(na), len(ix))
        ix, iy = np.tile(ix, na), np.tile(iy, na)
        bound = self._bounds(top, offsets, a, ix, iy)
        explored = len(bound)
        # A first lower bound: follow the best few blocks down to a leaf.
        floor = self._descend(offsets, a, ix, iy, bound, top, region)
        for level in range(top, 0, -1):
            tau = c.candidate_ratio * floor
            keep = np.flatnonzero(bound >= tau)
            if len(keep) * 4 > c.max_nodes:
                keep = keep[np.argpartition(-bound[keep], c.max_nodes // 4)[: c.max_nodes // 4]]
            a, ix, iy = _children(a[keep], ix[keep], iy[keep], 2 ** (level - 1))
            ok = g.masks[level - 1][iy, ix]
            if region is not None:
                ok &= region(level - 1, ix, iy)
            a, ix, iy = a[ok], ix[ok], iy[ok]
            bound = self._bounds(level - 1, offsets, a, ix, iy)
            explored += len(bound)
            if level - 1 == 0 and len(bound):
                floor = max(floor, float(bound.max()))
        keep = bound >= c.candidate_ratio * floor
        a, ix, iy, score = a[keep], ix[keep], iy[keep], bound[keep]
        leaves = np.column_stack([g.origin[0] + ix * g.resolution, g.origin[1] + iy * g.resolution, angles[a]])
        return leaves, score, explored

    def _descend(self, offsets, a, ix, iy, bound, top, region, beam: int = 16) -> float:
        g = self.grid
        sel = np.argsort(-bound)[:beam]
        a, ix, iy = a[sel], ix[sel], iy[sel]
        for level in range(top, 0, -1):
            a, ix, iy = _children(a, ix, iy, 2 ** (level - 1))
            ok = g.masks[level - 1][iy, ix]
            if region is not None:
                ok &= region(level - 1, ix, iy)
            a, ix, iy = a[ok], ix[ok], iy[ok]
            if not len(a):
                return 0.0
            b = self._bounds(level - 1, offsets, a, ix, iy)
            sel = np.argsort(-b)[:beam]
            a, ix, iy, b = a[sel], ix[sel], iy[sel], b[sel]
        return float(b.max())

    def _bounds(self, level: int, offsets, a, ix, iy, chunk: int = 40_000) -> np.ndarray:
        table = self.grid.levels[level].ravel()
        W = self.grid.shape[1]
        out = np.empty(len(a), dtype=np.float32)
        for s in range(0, len(a), chunk):
            sl = slice(s, s + chunk)
            idx = offsets[a[sl]] + (iy[sl] * W + ix[sl])[:, None]
            out[sl] = table[idx].mean(axis=1)
        return out

    def _distinct(self, leaves: np.ndarray, scores: np.ndarray) -> list[np.ndarray]:
        """The best leaf, then the best leaf distinct from those picked, and so on."""
        c = self.config
        order = np.argsort(-scores)[:20_000]
        leaves = leaves[order]
        alive = np.ones(len(leaves), dtype=bool)
        picked = []
        while alive.any() and len(picked) < c.max_candidates:
            i = int(np.flatnonzero(alive)[0])
            picked.append(leaves[i])
            near = (np.hypot(leaves[:, 0] - leaves[i, 0], leaves[:, 1] - leaves[i, 1]) < c.distinct_xy) & \
                (np.abs(wrap(leaves[:, 2] - leaves[i, 2])) < c.distinct_theta)
            alive &= ~near
        return picked

    def _distinct_pose(self, p, q) -> bool:
        c = self.config
        return bool(np.hypot(p[0] - q[0], p[1] - q[1]) >= c.distinct_xy
                    or abs(wrap(p[2] - q[2])) >= c.distinct_theta)

    def _see_through(self, pts: np.ndarray, pose) -> float:
        """Fraction of the beams that pass through an occupied map cell on their way to
        their return: free space the map contradicts (a wall the scan looks through)."""
        c = self.config
        g = self.grid
        r = np.hypot(pts[:, 0], pts[:, 1])
        reach = r - c.see_through_stop
        use = reach > g.resolution
        if not use.any():
            return 0.0
        u = pts[use] / r[use, None]
        step = g.resolution / 2
        t = np.arange(1, int(np.ceil(reach[use].max() / step)) + 1) * step          # (S,)
        inside = t[None, :] <= reach[use, None]                                       # (B, S)
        ct, st = np.cos(pose[2]), np.sin(pose[2])
        wx = ct * u[:, 0] - st * u[:, 1]
        wy = st * u[:, 0] + ct * u[:, 1]
        cx = np.floor((pose[0] - g.origin[0] + wx[:, None] * t[None, :]) / g.resolution).astype(np.int64)
        cy = np.floor((pose[1] - g.origin[1] + wy[:, None] * t[None, :]) / g.resolution).astype(np.int64)
        H, W = g.shape
        cells = np.clip(cy, 0, H - 1) * W + np.clip(cx, 0, W - 1)
        # Walls the scan itself sees do not count: a beam grazing a wall it also hits
        # runs alongside it; a wall the scan looks through is one it has no return near.
        own = np.floor((transform_points(pose, pts) - g.origin) / g.resolution).astype(np.int64)
        k = int(np.ceil(c.see_through_stop / g.resolution))
        d = np.arange(-k, k + 1)
        near = (np.clip(own[:, 1, None, None] + d[None, :, None], 0, H - 1) * W
                + np.clip(own[:, 0, None, None] + d[None, None, :], 0, W - 1)).ravel()
        mask = g.occupied.ravel().copy()
        mask[near] = False
        hit = mask[cells] & inside
        return float(hit.any(axis=1).sum() / len(pts))

    def _contradicted(self, pts: np.ndarray, pose) -> float:
        """Fraction of the scan's returns that land where the map saw free space."""
        g = self.grid
        q = np.floor((transform_points(pose, pts) - g.origin) / g.resolution).astype(np.int64)
        H, W = g.shape
        return float(g.known_free[np.clip(q[:, 1], 0, H - 1), np.clip(q[:, 0], 0, W - 1)].mean())

    def _fit(self, pts: np.ndarray, pose) -> float:
        """Mean narrow likelihood of all the scan's points at pose (exact nearest map point)."""
        d, _ = self.reference.tree.query(transform_points(pose, pts), k=1,
                                         distance_upper_bound=5 * self.config.fit_sigma)
        return float(np.exp(-0.5 * (np.minimum(d, 1e3) / self.config.fit_sigma) ** 2).mean())


def _children(a, ix, iy, half: int):
    """The four sub-blocks (half the size) of each block."""
    a4 = np.repeat(a, 4)
    dx = np.tile(np.array([0, half, 0, half]), len(a))
    dy = np.tile(np.array([0, 0, half, half]), len(a))
    return a4, np.repeat(ix, 4) + dx, np.repeat(iy, 4) + dy


def _block_max(table: np.ndarray, shift: int) -> np.ndarray:
    """out[y, x] = max of table over [y, y + 2 shift) x [x, x + 2 shift), from a table
    already pooled over shift: the max of four shifted copies (zero beyond the edge)."""
    out = table.copy()
    out[:, :-shift] = np.maximum(out[:, :-shift], table[:, shift:])
    out[:-shift, :] = np.maximum(out[:-shift, :], out[shift:, :])
    return out


def _voxel_indices(pts: np.ndarray, cell: float) -> np.ndarray:
    """One point per occupied cell (the first), in input order."""
    if cell <= 0:
        return np.arange(len(pts))
    keys = np.floor(pts / cell).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first)


def _spread(pts: np.ndarray, cell: float, n: int) -> np.ndarray:
    """At most n points spread over space: one per cell, then an even pick in beam order."""
    pts = pts[_voxel_indices(pts, cell)]
    if len(pts) > n:
        pts = pts[np.linspace(0, len(pts) - 1, n).astype(int)]
    return pts
