"""Plane-based global localization (Achim, section 4): where on a known plane map is this sweep?

A sweep of the spinning laser holds some 65,000 points but only a few dozen planes
(floor, ceiling, walls, table tops), so a pose hypothesis is scored on planes, not
points, and many more hypotheses can be tried per second.

The map (:class:`PlaneMap`) is a list of planes in the map frame, duplicates of
one physical plane seen from several sweeps merged, and split once into

* walls: the vertical planes as oriented 2D lines ``nu . p + delta = 0`` with
  their extent along the line and in height;
* flats: the horizontal planes as heights with an xy box (floor, ceiling, table
  and cabinet tops); the floors also bound where the robot can be.

A query (:meth:`PlaneLocalizer.localize`) with the sweep's planes in the robot's
base frame, the pose searched being (x, y, theta) on the flat floor:

1. headings: every (scan wall, map wall) pair votes for the heading that makes
   their normals agree, area-weighted, in a circular histogram; its peaks are the
   headings tried (a blind heading sweep would spend almost every sample on
   headings where no wall lines up);
2. samples: a jittered grid over the map's floor (uniform over free space) at each
   heading, or draws from the prior's Gaussian when one is given;
3. score, vectorized over (sample, scan plane, map plane) triples that agree in
   heading (a sorted table of pair headings and ``searchsorted``, no loop over
   samples): a scan plane is placed in the map by the sample and matched to the
   map plane it agrees with best: normal, offset and extent overlap, each with a
   Gaussian kernel, so a plane the map does not explain costs nothing more than
   zero (robust); the score is the area-weighted mean match;
4. the best distinct samples are refined by Gauss-Newton on plane-to-plane
   residuals (scan wall centroid to map wall line, wall heading to map wall
   heading); the covariance is the inverse information of the matched walls (a
   corridor's walls say nothing along it), widened by the a posteriori variance
   factor when the residuals are larger than assumed;
5. each refined hypothesis gets a log-likelihood: every scan plane once, matched
   (narrow kernels) or an outlier, and every map plane the robot should see there
   (facing it, in range, no map plane in between: rays to points spread over the
   map's surfaces) that the scan lacks, by the chance that such a plane is
   segmented at all (range, incidence, bearing, size). Most of what tells two
   look-alike rooms apart is furniture, so a cabinet face must weigh as much as a
   wall, which an area-weighted score does not give;
6. accepted only when the best explains enough of the scan's plane area, shows
   enough of the map surface in view, pins down every direction, and is clearly
   more likely than the best distinct runner-up (margin: their likelihood ratio);
   anything else is a failure with its reason, not a guess.

The result has the fields of :class:`frontends.relocalize.RelocalizeResult`, so the
service answers one relocalization query for both sensors.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from frontends.matching import UNINFORMATIVE, tangent_covariance
from frontends.planes import Plane
from proto.se2 import wrap

from frontends.plane_map import (PlaneLocalizeResult, PlaneMap, PlaneMapConfig, _expand, _Flats, _flats,  # noqa: F401
                                 _inverse_information, _kinds, _mahalanobis, _sigma_xy, _Walls, _walls, merge_planes,
                                 place_plane, plane_from_face)

__all__ = ["PlaneMapConfig", "PlaneMap", "PlaneLocalizerConfig", "PlaneLocalizer", "PlaneLocalizeResult",
           "place_plane", "merge_planes", "plane_from_face"]


# -- planes ------------------------------------------------------------------------------------

class PlaneLocalizerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    vertical_tol: float = Field(np.radians(10.0), gt=0, description="a scan wall's normal is this close to "
                                "horizontal (rad)")
    horizontal_tol: float = Field(np.radians(10.0), gt=0, description="a scan flat's normal is this close to "
                                  "vertical (rad)")
    min_area: float = Field(0.1, ge=0, description="smaller scan planes are left out (m^2)")
    max_planes: int = Field(40, ge=1, description="the largest scan planes used")
    # headings
    theta_bin: float = Field(np.radians(1.0), gt=0, description="heading histogram bin (rad)")
    theta_smooth: float = Field(np.radians(2.0), gt=0, description="heading histogram smoothing sigma (rad)")
    theta_proposals: int = Field(8, ge=1, description="histogram peaks searched")
    min_peak: float = Field(0.05, ge=0, le=1, description="peaks below this share of the top one are dropped")
    # the search
    xy_step: float = Field(0.2, gt=0, description="grid of the uniform samples (m); each is jittered in its cell")
    search_sigma: float = Field(0.15, gt=0, description="offset kernel of the search (m): about the grid step")
    search_angle_sigma: float = Field(np.radians(3.0), gt=0, description="heading kernel of the search (rad)")
    search_margin: float = Field(0.3, ge=0, description="extents overlap within this in the search (m)")
    height_sigma: float = Field(0.05, gt=0, description="height kernel of flats (m)")
    area_exponent: float = Field(0.5, ge=0, le=1, description="a scan plane weighs area ** this in the score: "
                                 "1 lets the walls and ceiling drown a cabinet that tells two rooms apart, 0 "
                                 "lets every small plane count as much as a wall")
    horizontal_weight: float = Field(0.5, ge=0, description="weight of a flat relative to a wall of the same "
                                     "area (a flat says nothing of the heading and little of the position)")
    prior_samples: int = Field(3000, ge=100, description="least draws from a prior's Gaussian")
    max_samples: int = Field(150_000, ge=1000, description="samples per query at most")
    max_triples: int = Field(1_500_000, ge=10_000, description="(sample, scan, map) triples per chunk")
    # hypotheses and refinement
    max_candidates: int = Field(10, ge=1, description="distinct samples refined by Gauss-Newton")
    distinct_xy: float = Field(0.5, gt=0, description="hypotheses this far apart are distinct (m)")
    distinct_theta: float = Field(np.radians(10.0), gt=0, description="or this far apart in heading (rad)")
    iterations: int = Field(12, ge=1, description="Gauss-Newton iterations")
    fit_sigma: float = Field(0.05, gt=0, description="offset kernel of the refined score (m)")
    fit_angle_sigma: float = Field(np.radians(1.5), gt=0, description="heading kernel of the refined score (rad)")
    fit_margin: float = Field(0.15, ge=0, description="extents overlap within this in the refined score (m)")
    # what the map says should be seen
    sensor_xyz: tuple[float, float, float] = Field((0.1, 0.0, 1.0), description="the laser in the base "
                                                   "frame (m): rays to the map's surfaces start there")
    max_range: float = Field(8.0, gt=0, description="map surfaces farther than this are not expected (m)")
    # Chance that a visible map surface shows up in the scan's planes, measured on the simulated
    # flat (40 sweeps of SpinLaser, segment_planes defaults): ~0.9 within 3 m, 0.45 at 4-5 m,
    # 0.2 at 5-6 m, nothing beyond 6 m; a third as often at grazing incidence (|cos| < 0.2);
    # walls behind the robot (bearing > 150 deg) 0.16, the laser's beams crowding forward;
    # planes under 1 m^2 (shelf boards, chairs) 0.15, 1-2 m^2 0.7.
    detect_best: float = Field(0.9, gt=0, le=1, description="chance for a big plane near, facing the robot")
    detect_range: float = Field(4.5, gt=0, description="range where a visible surface is segmented half as "
                                "often as nearby (m)")
    detect_falloff: float = Field(0.5, gt=0, description="width of that drop (m)")
    detect_incidence: float = Field(0.4, gt=0, le=1, description="below this |cos| of the incidence angle a "
                                    "visible surface is segmented proportionally less often")
    detect_area: float = Field(0.9, gt=0, description="a map plane of this area is segmented half as often as "
                               "a large one (m^2)")
    detect_blind: float = Field(np.radians(150.0), gt=0, description="bearing from the heading beyond which "
                                "surfaces are seldom segmented (rad)")
    # covariance: a plane's offset and heading errors beyond its points' noise. A floor for what
    # the simulator's static sweeps on a ground-truth map do not have (their errors are ~1 mm,
    # NEES 0.01): the map's own pose error, deskew residue, segmentation bias on real walls.
    plane_sigma: float = Field(0.02, gt=0, description="offset error of a matched wall (m): map error, "
                               "segmentation bias, deskew")
    angle_sigma: float = Field(np.radians(0.5), gt=0, description="heading error of a matched wall (rad)")
    covariance_floor: tuple[float, float, float] = Field((1e-6, 1e-6, 1e-7),
                                                         description="x, y (m^2), theta (rad^2)")
    # acceptance
    min_score: float = Field(0.4, ge=0, le=1, description="refined fit (score x coverage) needed")
    min_coverage: float = Field(0.4, ge=0, le=1, description="share of the map surface expected in view "
                                "(detection-weighted) that the scan must show")
    min_explained: float = Field(0.6, ge=0, le=1, description="share of the scan's plane area matched")
    min_walls: int = Field(2, ge=1, description="matched walls needed")
    # Calibrated on 150 sweeps of flat(0..2) against their ground-truth faces: with these three
    # the truth was the most likely hypothesis in 87 %, and a look-alike that was more likely
    # still came within 0.40 of it at best; 0.1 accepts 70 % with none wrong (the rest see
    # only the rooms' shells: nothing tells the rooms apart, and the margin says so). Held
    # out, flat(3) and flat(4): 62 % and 70 % of 40 each, none wrong.
    outlier: float = Field(0.05, gt=0, lt=1, description="likelihood of a scan plane the map does not explain "
                           "relative to one it does (clutter, people, a moved table)")
    expect_weight: float = Field(0.5, ge=0, description="weight of the expected-but-unseen map planes in the "
                                 "log-likelihood (< 1: the detection chances are not independent)")
    max_margin: float = Field(0.1, gt=0, le=1, description="likelihood of the second distinct hypothesis / "
                              "the best's must be below this")
    max_sigma: float = Field(0.1, gt=0, description="largest position sigma of an accepted pose (m)")
    max_sigma_theta: float = Field(np.radians(2.0), gt=0, description="heading sigma of an accepted pose (rad)")
    prior_gate: float = Field(4.0, gt=0, description="refined hypotheses beyond this Mahalanobis distance of "
                              "the prior are dropped")
    seed: int = 0


_SHARED = 32   # poses at one heading from which _wall_best shares the rotated scan


@dataclass(frozen=True)
class _Kernel:
    sigma: float           # offset (m)
    angle: float           # heading (rad)
    margin: float          # extent slack (m)
    height: float          # flat height (m)
    widen: float = 1.0     # a short wall's heading kernel is up to this many times wider


@dataclass(frozen=True)
class _Scan:
    walls: _Walls
    flats: _Flats
    wall_w: np.ndarray      # (Sw,) score weight
    flat_w: np.ndarray      # (Sf,)
    ends: tuple             # wall end points in the base frame
    z_overlap: np.ndarray   # (Sw, Mw) share of the scan wall's height inside the map wall's
    arrays: tuple           # normals, offsets, box lo, box hi of the walls and flats (base frame)

    @property
    def total(self) -> float:
        return float(self.wall_w.sum() + self.flat_w.sum())


class PlaneLocalizer:
    """Global localization of one sweep's planes on a PlaneMap (see the module doc)."""

    def __init__(self, plane_map: PlaneMap, config: PlaneLocalizerConfig | None = None):
        self.map = plane_map
        self.config = c = config or PlaneLocalizerConfig()
        self._search = _Kernel(c.search_sigma, c.search_angle_sigma, c.search_margin, c.height_sigma)
        self._fit = _Kernel(c.fit_sigma, c.fit_angle_sigma, c.fit_margin, c.height_sigma, 3.0)
        self.cells = self._free_cells()

    def _free_cells(self) -> np.ndarray:
        """(C, 2) lower corners of the xy grid cells whose centre is on a floor (or in the map's bounds)."""
        step = self.config.xy_step
        lo, hi = self.map.bounds
        gx, gy = np.meshgrid(np.arange(lo[0], hi[0], step), np.arange(lo[1], hi[1], step))
        cells = np.column_stack([gx.ravel(), gy.ravel()])
        floors = self.map.floors
        if len(floors):
            mid = cells[:, None, :] + step / 2
            inside = np.all((mid >= floors[None, :, 0]) & (mid <= floors[None, :, 1]), axis=2).any(axis=1)
            cells = cells[inside]
        return cells

    # -- the query -----------------------------------------------------------------------------
    def localize(self, scan_planes: Sequence[Plane], prior=None, rng=None) -> PlaneLocalizeResult:
        """Place a sweep (its planes in the robot's base frame) on the map.

        prior: None (anywhere on the map's floor, any heading) or (pose, covariance), a pose
        (x, y, theta) and its world-additive 3x3 covariance: samples are drawn from that
        Gaussian and hypotheses beyond ``prior_gate`` sigmas of it are dropped.
        """
        t0 = time.perf_counter()
        c = self.config
        rng = np.random.default_rng(c.seed) if rng is None else rng
        scan = self._scan(list(scan_planes))
        if len(scan.walls) < 2:
            return self._failed(t0, f"scan has {len(scan.walls)} usable walls, need 2")
        prior = None if prior is None else (np.asarray(prior[0], float), np.asarray(prior[1], float))
        headings = self._headings(scan)
        samples = self._samples(headings, prior, rng)
        if not len(samples):
            return self._failed(t0, "no pose to search (prior off the map?)")
        scores, _ = self._score(samples, scan, self._search)
        best = float(scores.max())
        hyps = self._distinct(samples, scores)
        refined = [self._refine(h, scan) for h in hyps]
        if prior is not None:
            refined = [r for r in refined if _mahalanobis(r[0], prior) <= c.prior_gate]
            if not refined:
                return self._failed(t0, "no hypothesis inside the prior", best, len(samples), len(hyps))
        poses = np.array([r[0] for r in refined])
        loglik, fit, explained, coverage = self._evaluate(poses, scan)
        # hypotheses that refined into one pose are one answer: the runner-up is a distinct place
        order = []
        for i in np.argsort(-loglik):
            if all(self._distinct_pose(poses[i], poses[j]) for j in order):
                order.append(int(i))
        b = order[0]
        pose, cov, walls = refined[b]
        margin = float(np.exp(loglik[order[1]] - loglik[b])) if len(order) > 1 else 0.0
        table = np.array([[*poses[i], loglik[i], fit[i], explained[i], coverage[i], refined[i][2],
                           _sigma_xy(refined[i][1])] for i in order])
        problem = self._problem(float(fit[b]), float(explained[b]), float(coverage[b]), walls, cov, margin)
        local = tangent_covariance(cov, float(pose[2]), c.covariance_floor)
        return PlaneLocalizeResult(problem is None, pose, local, float(fit[b]), -1, len(refined), problem or "ok",
                                   time.perf_counter() - t0, margin, best, float(explained[b]), float(coverage[b]),
                                   len(samples), table)

    def _problem(self, fit, explained, coverage, walls, cov, margin) -> str | None:
        c = self.config
        if explained < c.min_explained:
            return f"{explained:.0%} of the scan's plane area explained, need {c.min_explained:.0%}"
        if coverage < c.min_coverage:
            return f"the scan shows {coverage:.0%} of the map surface in view, need {c.min_coverage:.0%}"
        if fit < c.min_score:
            return f"refined score {fit:.2f} < {c.min_score}"
        sigma = _sigma_xy(cov)
        if sigma > c.max_sigma or np.sqrt(max(cov[2, 2], 0.0)) > c.max_sigma_theta:
            return f"degenerate match (sigma {sigma:.3f} m, {np.degrees(np.sqrt(max(cov[2, 2], 0))):.1f} deg)"
        if walls < c.min_walls:
            return f"{walls} walls matched, need {c.min_walls}"
        if margin >= c.max_margin:
            return f"ambiguous: a distinct pose is {margin:.2f} as likely as the best"
        return None

    def _failed(self, t0, reason, search_score=0.0, samples=0, tried=0) -> PlaneLocalizeResult:
        return PlaneLocalizeResult(False, np.full(3, np.nan), UNINFORMATIVE.copy(), 0.0, -1, tried, reason,
                                   time.perf_counter() - t0, 0.0, search_score, 0.0, 0.0, samples)

    # -- the scan ------------------------------------------------------------------------------
    def _scan(self, planes: list[Plane]) -> _Scan:
        c = self.config
        planes = sorted(planes, key=lambda p: -p.area)[: c.max_planes]
        wr, fr = _kinds(planes, c.vertical_tol, c.horizontal_tol, c.min_area)
        walls = _walls(planes, wr, c.plane_sigma, c.angle_sigma)
        flats = _flats(planes, fr)
        m = self.map.walls
        # share of each scan wall's height inside each map wall's (heights do not move with the pose)
        h = np.maximum(walls.z1 - walls.z0, 0.05)[:, None]
        zo = np.minimum(walls.z1[:, None], m.z1[None] + c.search_margin) - \
            np.maximum(walls.z0[:, None], m.z0[None] - c.search_margin)
        used = [planes[i] for i in np.concatenate([wr, fr])]
        arrays = (np.array([p.normal for p in used]).reshape(-1, 3), np.array([p.offset for p in used]),
                  np.array([p.extent_min for p in used]).reshape(-1, 3),
                  np.array([p.extent_max for p in used]).reshape(-1, 3))
        return _Scan(walls, flats, walls.area ** c.area_exponent,
                     flats.area ** c.area_exponent * c.horizontal_weight, walls.ends(),
                     np.clip(zo / h, 0.0, 1.0), arrays)

    def _headings(self, scan: _Scan) -> np.ndarray:
        """Headings where the scan's wall normals line up with the map's: peaks of the
        area-weighted circular histogram of the pair headings."""
        c = self.config
        m = self.map.walls
        delta = wrap(m.phi[None, :] - scan.walls.phi[:, None]).ravel()
        weight = (scan.walls.area[:, None] * np.sqrt(m.area)[None, :]).ravel()
        nb = int(round(2 * np.pi / c.theta_bin))
        width = 2 * np.pi / nb
        hist = np.bincount(((delta + np.pi) / width).astype(int) % nb, weight, nb)
        k = max(int(np.ceil(3 * c.theta_smooth / width)), 1)
        kern = np.exp(-0.5 * (np.arange(-k, k + 1) * width / c.theta_smooth) ** 2)
        smooth = np.convolve(np.concatenate([hist[-k:], hist, hist[:k]]), kern, mode="valid")
        peak = (smooth >= np.roll(smooth, 1)) & (smooth > np.roll(smooth, -1)) & \
            (smooth >= c.min_peak * smooth.max())
        top = np.flatnonzero(peak)[np.argsort(-smooth[peak])][: c.theta_proposals]
        centres = -np.pi + (top + 0.5) * width
        # each peak at the weighted circular mean of the pair headings near it
        near = np.abs(wrap(delta[None, :] - centres[:, None])) <= 2 * c.theta_smooth
        w = near * weight[None, :]
        return np.arctan2(w @ np.sin(delta), w @ np.cos(delta))

    # -- samples -------------------------------------------------------------------------------
    def _samples(self, headings: np.ndarray, prior, rng) -> np.ndarray:
        """(N, 3) poses: uniform over the floor at each heading, or drawn from the prior."""
        c = self.config
        if prior is None:
            per = max(1, min(len(self.cells), c.max_samples // max(len(headings), 1)))
            cells = self.cells if per == len(self.cells) else self.cells[rng.choice(len(self.cells), per, False)]
            xy = np.concatenate([cells + rng.uniform(0, c.xy_step, cells.shape) for _ in headings])
            return np.column_stack([xy, np.repeat(headings, len(cells))])
        mean, cov = prior
        cov = 0.5 * (cov + cov.T)
        sd = np.sqrt(max(cov[2, 2], 0.0))
        near = headings[np.abs(wrap(headings - mean[2])) <= 3 * sd + 3 * c.search_angle_sigma]
        # enough draws to cover the 3-sigma ellipse at the grid step, at each heading tried
        area = 9 * np.pi * np.sqrt(max(np.linalg.det(cov[:2, :2]), 1e-12))
        n = int(np.clip(area / c.xy_step ** 2 * max(len(near), 1) * 2, c.prior_samples, c.max_samples))
        draws = rng.multivariate_normal(mean, cov + 1e-12 * np.eye(3), n)
        if len(near):   # three in four draws take the nearest histogram heading, the rest keep theirs
            snap = rng.random(n) < 0.75
            pick = np.argmin(np.abs(wrap(draws[snap, 2, None] - near[None, :])), axis=1)
            draws[snap, 2] = near[pick]
        draws[:, 2] = wrap(draws[:, 2])
        lo, hi = self.map.bounds
        return draws[np.all((draws[:, :2] >= lo) & (draws[:, :2] <= hi), axis=1)]

    def _distinct(self, samples: np.ndarray, scores: np.ndarray) -> list[np.ndarray]:
        """The best sample, then the best one distinct from those picked, and so on."""
        c = self.config
        top = np.argsort(-scores)[:20_000]
        cand = samples[top]
        alive = np.ones(len(cand), bool)
        picked = []
        while alive.any() and len(picked) < c.max_candidates:
            i = int(np.flatnonzero(alive)[0])
            picked.append(cand[i])
            alive &= (np.hypot(*(cand[:, :2] - cand[i, :2]).T) >= c.distinct_xy) | \
                (np.abs(wrap(cand[:, 2] - cand[i, 2])) >= c.distinct_theta)
        return picked

    def _distinct_pose(self, p, q) -> bool:
        c = self.config
        return bool(np.hypot(p[0] - q[0], p[1] - q[1]) >= c.distinct_xy or abs(wrap(p[2] - q[2])) >= c.distinct_theta)

    # -- scoring -------------------------------------------------------------------------------
    def _score(self, poses: np.ndarray, scan: _Scan, k: _Kernel) -> tuple[np.ndarray, np.ndarray]:
        """Score (N,) of each pose, and the share of the scan's plane area it explains (N,)."""
        wall = self._wall_best(poses, scan, k)
        flat = self._flat_best(poses, scan, k)
        total = max(scan.total, 1e-12)
        score = (wall @ scan.wall_w + flat @ scan.flat_w) / total
        area = scan.walls.area.sum() + scan.flats.area.sum()
        explained = ((wall > 0.5) @ scan.walls.area + (flat > 0.5) @ scan.flats.area) / max(area, 1e-12)
        return score, explained

    def _pairs(self, scan: _Scan):
        """(scan wall, map wall) pairs sorted by the heading that aligns them, each also at +-2 pi
        so a window near +-pi finds it."""
        m = self.map.walls
        S, M = len(scan.walls), len(m)
        si, mi = np.repeat(np.arange(S), M), np.tile(np.arange(M), S)
        d = wrap(m.phi[mi] - scan.walls.phi[si])
        d = np.concatenate([d - 2 * np.pi, d, d + 2 * np.pi])
        si, mi = np.tile(si, 3), np.tile(mi, 3)
        order = np.argsort(d)
        return d[order], si[order], mi[order]

    def _wall_best(self, poses: np.ndarray, scan: _Scan, k: _Kernel) -> np.ndarray:
        """(N, Sw) best match value of each scan wall over the map walls, per pose."""
        N, S = len(poses), len(scan.walls)
        best = np.zeros(N * S)
        if not S or not len(self.map.walls):
            return best.reshape(N, S)
        pairs = self._pairs(scan)
        # the uniform search tries a few headings, each at every position: there the rotated
        # scan is shared and the offset test of every pair is one product over positions
        heading, group, count = np.unique(poses[:, 2], return_inverse=True, return_counts=True)
        for g in np.flatnonzero(count >= _SHARED):
            self._wall_best_shared(poses, np.flatnonzero(group == g), heading[g], scan, k, pairs, best)
        self._wall_best_each(poses, np.flatnonzero(count[group] < _SHARED), scan, k, pairs, best)
        return best.reshape(N, S)

    def _wall_best_shared(self, poses, rows, theta: float, scan: _Scan, k: _Kernel, pairs, best) -> None:
        """_wall_best for poses[rows], all at heading theta (into best, in place)."""
        W, sw, S = self.map.walls, scan.walls, len(scan.walls)
        d, si, mi = pairs
        tol = 3 * k.widen * k.angle
        lo, hi = np.searchsorted(d, [theta - tol, theta + tol])
        s, m = si[lo:hi], mi[lo:hi]
        if not len(s):
            return
        c, n = np.cos(theta), np.sin(theta)
        cx, cy = sw.centroid[s, 0], sw.centroid[s, 1]
        nu = W.nu[m]
        const = nu[:, 0] * (c * cx - n * cy) + nu[:, 1] * (n * cx + c * cy) + W.delta[m]
        step = max(self.config.max_triples // len(s), 1)
        for start in range(0, len(rows), step):
            sel = rows[start:start + step]
            r = poses[sel, :2] @ nu.T + const                      # (n, P) offset residuals
            i, j = np.nonzero(np.abs(r) < 3 * k.sigma)
            v = self._wall_match(poses[sel[i]], scan, s[j], m[j], r[i, j], k)
            np.maximum.at(best, sel[i] * S + s[j], v)

    def _wall_best_each(self, poses, rows, scan: _Scan, k: _Kernel, pairs, best) -> None:
        """_wall_best for poses[rows], any headings: (pose, scan wall, map wall) triples of the
        pairs within the heading gate, in chunks of at most max_triples (into best, in place)."""
        if not len(rows):
            return
        S = len(scan.walls)
        d, si, mi = pairs
        tol = 3 * k.widen * k.angle
        lo = np.searchsorted(d, poses[rows, 2] - tol)
        hi = np.searchsorted(d, poses[rows, 2] + tol)
        ends = np.cumsum(hi - lo)
        start = 0
        while start < len(rows):
            base = ends[start - 1] if start else 0
            stop = max(int(np.searchsorted(ends, base + self.config.max_triples, side="right")), start + 1)
            owner, idx = _expand(lo[start:stop], hi[start:stop])
            owner = rows[owner + start]
            s, m = si[idx], mi[idx]
            v = self._wall_values(poses[owner], scan, s, m, k)
            np.maximum.at(best, owner * S + s, v)
            start = stop

    def _wall_values(self, pose: np.ndarray, scan: _Scan, s: np.ndarray, m: np.ndarray, k: _Kernel) -> np.ndarray:
        """Match value in [0, 1] of scan wall s to map wall m with the robot at pose, per triple
        (pose (T, 3) or (3,))."""
        W, sw = self.map.walls, scan.walls
        pose = np.broadcast_to(pose, (len(s), 3))
        cos, sin = np.cos(pose[:, 2]), np.sin(pose[:, 2])
        cx, cy = sw.centroid[s, 0], sw.centroid[s, 1]
        r = W.nu[m, 0] * (cos * cx - sin * cy + pose[:, 0]) + W.nu[m, 1] * (sin * cx + cos * cy + pose[:, 1]) \
            + W.delta[m]
        out = np.zeros(len(s))
        near = np.abs(r) < 3 * k.sigma       # most triples are parallel walls elsewhere: stop here
        out[near] = self._wall_match(pose[near], scan, s[near], m[near], r[near], k)
        return out

    def _wall_match(self, pose, scan: _Scan, s, m, r, k: _Kernel) -> np.ndarray:
        """The match value of triples whose offset residual r (scan wall centroid to map wall
        line) is known: offset and heading kernels x extent overlap x height overlap."""
        W, sw = self.map.walls, scan.walls
        th, tx, ty = pose[:, 2], pose[:, 0], pose[:, 1]
        cos, sin = np.cos(th), np.sin(th)
        a = wrap(th + sw.phi[s] - W.phi[m])
        # a heading error matters by how far it moves the wall's ends: a short wall's normal
        # (a cabinet side, a few voxels) is a few degrees off and still the same wall
        half = np.maximum(0.5 * (sw.s1[s] - sw.s0[s]), 0.1)
        sa = np.minimum(np.hypot(k.angle, k.sigma / half), k.widen * k.angle)
        val = np.exp(-0.5 * ((r / k.sigma) ** 2 + (a / sa) ** 2))
        e0, e1 = scan.ends
        ux, uy = -W.nu[m, 1], W.nu[m, 0]
        p0 = ux * (cos * e0[s, 0] - sin * e0[s, 1] + tx) + uy * (sin * e0[s, 0] + cos * e0[s, 1] + ty)
        p1 = ux * (cos * e1[s, 0] - sin * e1[s, 1] + tx) + uy * (sin * e1[s, 0] + cos * e1[s, 1] + ty)
        a0, a1 = np.minimum(p0, p1), np.maximum(p0, p1)
        overlap = (np.minimum(a1, W.s1[m] + k.margin) - np.maximum(a0, W.s0[m] - k.margin)) / np.maximum(a1 - a0, 0.2)
        return val * np.clip(overlap, 0.0, 1.0) * scan.z_overlap[s, m]

    def _flat_best(self, poses: np.ndarray, scan: _Scan, k: _Kernel) -> np.ndarray:
        """(N, Sf) best match value of each scan flat over the map flats of its height, per pose:
        the height kernel x the share of the flat's (rotation-free) square inside the map flat's box."""
        sf, mf = scan.flats, self.map.flats
        N = len(poses)
        best = np.zeros((N, len(sf)))
        if not len(sf) or not len(mf):
            return best
        dz = sf.height[:, None] - mf.height[None, :]
        s, m = np.nonzero(np.abs(dz) < 3 * k.height)
        if not len(s):
            return best
        kz = np.exp(-0.5 * (dz[s, m] / k.height) ** 2)
        cos, sin = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
        cx, cy = sf.centroid[s, 0][None], sf.centroid[s, 1][None]
        X = cos * cx - sin * cy + poses[:, :1]
        Y = sin * cx + cos * cy + poses[:, 1:2]
        rho = sf.radius[s][None]
        g = k.margin

        def share(C, lo, hi):
            return np.clip((np.minimum(C + rho, hi + g) - np.maximum(C - rho, lo - g)) / (2 * rho), 0.0, 1.0)

        v = kz[None] * share(X, mf.lo[m, 0][None], mf.hi[m, 0][None]) * share(Y, mf.lo[m, 1][None], mf.hi[m, 1][None])
        np.maximum.at(best, (np.arange(N)[:, None], s[None, :]), v)
        return best

    def _evaluate(self, poses: np.ndarray, scan: _Scan):
        """Per refined pose: log-likelihood, fit (score x coverage), explained area share, coverage.

        The log-likelihood counts each scan plane once, log(outlier + (1 - outlier) match),
        so an unexplained cabinet face weighs as much as an unexplained wall, and adds each
        map plane expected in view but not shown, log(1 - p_detect x unshown share): the
        planes one would expect to see there. Clutter unexplained at every pose cancels
        out of the ratio between two hypotheses.
        """
        c = self.config
        score, explained = self._score(poses, scan, self._fit)
        match = np.concatenate([self._wall_best(poses, scan, self._fit), self._flat_best(poses, scan, self._fit)],
                               axis=1)
        loglik = np.log(c.outlier + (1.0 - c.outlier) * match).sum(axis=1)
        coverage = np.zeros(len(poses))
        for i, pose in enumerate(poses):
            pts, owner, weight, detect = self._expected(pose)
            if not len(pts):
                continue
            shown = self._shown(pose, scan, pts)
            coverage[i] = weight[shown].sum() / max(weight.sum(), 1e-12)
            n = len(self.map.planes)
            p = np.zeros(n)
            np.maximum.at(p, owner, detect)
            unshown = np.bincount(owner, detect * ~shown, n) / np.maximum(np.bincount(owner, detect, n), 1e-12)
            loglik[i] += c.expect_weight * np.log(np.maximum(1.0 - p * unshown, 1e-6)).sum()
        return loglik, score * coverage, explained, coverage

    def _visible(self, pose):
        """Map surface points the sensor at pose faces, within range and with no map plane in
        between: (points, owner plane, range, |cos| of the incidence angle, bearing from the
        robot's heading)."""
        c, M = self.config, self.map
        cos, sin = np.cos(pose[2]), np.sin(pose[2])
        sx, sy, sz = c.sensor_xyz
        o = np.array([pose[0] + cos * sx - sin * sy, pose[1] + sin * sx + cos * sy, sz])
        pts, owner = M.surface, M.surface_plane
        ray = pts - o
        rng = np.linalg.norm(ray, axis=1)
        n = M.normals[owner]
        facing = -np.einsum("ij,ij->i", n, ray)        # > 0: the sensor is on the normal's side
        near = (rng <= c.max_range) & (rng > 0.05)
        if M.config.oriented:
            near &= facing > 0.0
        pts, owner, ray, rng, facing = pts[near], owner[near], ray[near], rng[near], facing[near]
        # occlusion: the segment o -> p crosses another map plane inside its box
        N, D, lo, hi = M.occluders
        den = ray @ N.T                                           # (P, Q)
        t = -(o @ N.T + D)[None, :] / np.where(np.abs(den) > 1e-9, den, np.nan)
        cross = (t > 1e-3) & (t < 1 - 1e-3)
        hit = o[None, None, :] + np.nan_to_num(t)[:, :, None] * ray[:, None, :]
        cross &= np.all((hit >= lo[None]) & (hit <= hi[None]), axis=2)
        cross &= owner[:, None] != M.used[None, :]
        ok = ~cross.any(axis=1)
        bearing = wrap(np.arctan2(ray[ok, 1], ray[ok, 0]) - pose[2])
        return pts[ok], owner[ok], rng[ok], np.abs(facing[ok]) / rng[ok], bearing

    def _expected(self, pose):
        """Visible map surface points at pose, their owner plane, how much each is expected in
        the scan's planes (its plane's score weight spread over its points x detection) and
        the chance that a plane is segmented there (fewer returns far away, at grazing
        incidence and behind the robot; small planes seldom)."""
        c, M = self.config, self.map
        pts, owner, rng, inc, bearing = self._visible(pose)
        count = np.bincount(M.surface_plane, minlength=len(M.planes))
        w = M.areas ** c.area_exponent * np.where(M.is_flat, c.horizontal_weight, 1.0) / np.maximum(count, 1)
        size = 1.0 / (1.0 + np.exp(-(M.areas - c.detect_area) / (0.25 * c.detect_area)))
        detect = (c.detect_best * np.clip(inc / c.detect_incidence, 0.0, 1.0)
                  / (1.0 + np.exp((rng - c.detect_range) / c.detect_falloff))
                  / (1.0 + np.exp((np.abs(bearing) - c.detect_blind) / np.radians(10.0)))
                  * size[owner])
        return pts, owner, w[owner] * detect, detect

    def _shown(self, pose, scan: _Scan, pts: np.ndarray) -> np.ndarray:
        """(P,) some scan plane passes through the map point (at pose), within its box."""
        c = self.config
        cos, sin = np.cos(pose[2]), np.sin(pose[2])
        q = pts - [pose[0], pose[1], 0.0]
        qb = np.column_stack([cos * q[:, 0] + sin * q[:, 1], -sin * q[:, 0] + cos * q[:, 1], q[:, 2]])
        sn, sd, slo, shi = scan.arrays
        g = c.fit_margin + 3 * c.fit_sigma
        on = np.abs(qb @ sn.T + sd[None]) < 3 * c.fit_sigma
        on &= np.all((qb[:, None] >= slo[None] - g) & (qb[:, None] <= shi[None] + g), axis=2)
        return on.any(axis=1)

    # -- refinement ----------------------------------------------------------------------------
    def _refine(self, pose: np.ndarray, scan: _Scan):
        """Gauss-Newton on (x, y, theta), kernels narrowing from the search's to the fit's.

        Returns the pose, its world-additive covariance and the number of matched walls.
        """
        c = self.config
        pose = np.asarray(pose, float).copy()
        n = c.iterations
        for it in range(n):
            f = min(it / max(n // 2, 1), 1.0)
            k = _Kernel(c.search_sigma * (c.fit_sigma / c.search_sigma) ** f,
                        c.search_angle_sigma * (c.fit_angle_sigma / c.search_angle_sigma) ** f,
                        c.search_margin + f * (c.fit_margin - c.search_margin), c.height_sigma, self._fit.widen)
            s, m, w = self._correspond(pose, scan, k)
            if not len(s):
                break
            H, g, _ = self._normal_equations(pose, scan, s, m, w)
            # damped: a direction no wall fixes (a corridor's length) stays where it is
            step = -np.linalg.solve(H + 1e-6 * np.trace(H) * np.eye(3) + 1e-12 * np.eye(3), g)
            pose += step
            pose[2] = wrap(pose[2])
            if f >= 1.0 and abs(step[0]) + abs(step[1]) < 1e-4 and abs(step[2]) < 1e-5:
                break
        s, m, w = self._correspond(pose, scan, self._fit)
        inlier = w > 0.5
        n = int(inlier.sum())
        H, _, chi2 = self._normal_equations(pose, scan, s[inlier], m[inlier], np.ones(n))
        # a posteriori variance factor: residuals larger than the sigmas assumed widen the covariance
        dof = 2 * n - 3
        factor = max(1.0, chi2 / dof) if dof > 0 else 1.0
        return pose, _inverse_information(H) * factor, n

    def _correspond(self, pose, scan: _Scan, k: _Kernel):
        """For each scan wall, its best map wall at pose and the match value (only values > 0)."""
        S, M = len(scan.walls), len(self.map.walls)
        s, m = np.repeat(np.arange(S), M), np.tile(np.arange(M), S)
        v = self._wall_values(pose, scan, s, m, k).reshape(S, M)
        best = v.argmax(axis=1)
        val = v[np.arange(S), best]
        keep = val > 1e-3
        return np.flatnonzero(keep), best[keep], val[keep]

    def _normal_equations(self, pose, scan: _Scan, s, m, w):
        """H, g and chi2 of the weighted residuals: scan wall centroid to map wall line (m), and
        wall heading to map wall heading (rad), in world-additive (x, y, theta)."""
        W, sw = self.map.walls, scan.walls
        cos, sin = np.cos(pose[2]), np.sin(pose[2])
        rc = np.column_stack([cos * sw.centroid[s, 0] - sin * sw.centroid[s, 1],
                              sin * sw.centroid[s, 0] + cos * sw.centroid[s, 1]])
        nu = W.nu[m]
        r_d = (nu * (rc + pose[:2])).sum(axis=1) + W.delta[m]
        J_d = np.column_stack([nu, nu[:, 0] * -rc[:, 1] + nu[:, 1] * rc[:, 0]])
        r_a = wrap(pose[2] + sw.phi[s] - W.phi[m])
        J_a = np.tile([0.0, 0.0, 1.0], (len(s), 1))
        wd, wa = w / sw.sigma_d[s] ** 2, w / sw.sigma_a[s] ** 2
        H = (J_d.T * wd) @ J_d + (J_a.T * wa) @ J_a
        g = J_d.T @ (wd * r_d) + J_a.T @ (wa * r_a)
        return H, g, float(wd @ r_d ** 2 + wa @ r_a ** 2)
