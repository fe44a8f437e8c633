"""Point-to-line ICP against a reference of points with normals (a k-d tree, frontends/kdtree.py).

Gauss-Newton on (x, y, theta) with a shrinking correspondence distance and
Huber weights. The covariance comes from the match itself: the Hessian of the
point-to-line residuals gives its shape (a corridor gives a large variance along
the corridor, a cluttered room a small one), the noise model its size (from the
residuals and the scan's own roughness, frontends/matching.py MatchNoise).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from frontends.matching import (MatchNoise, MatchResult, failed_match, hessian_covariance, is_degenerate,
                                scan_roughness, tangent_covariance)
from frontends.kdtree import KDTree, kdtree
from frontends.scan2d import ScanPoints, make_scan_points
from proto.se2 import rotate_vectors, transform_points, wrap


_TINY = 1e-9 * np.eye(3)   # keeps a degenerate normal matrix solvable
# The roughness model (frontends/matching.py MatchNoise), effective_points fitted on Intel's relation
# pairs (95 % inside the 95 % ellipsoid; benchmarks/bench_covariance.py --calibrate intel). On FR079's,
# out of sample: NEES mean 5.7, 89.6 % inside the 99 % ellipsoid (the residual model fitted the same
# way: 8.7, 78 %). For the frontend: PipelineConfig laser.icp.noise = {"model": "roughness",
# "effective_points": 1.55} (full logs: Intel 0.0141 m / 0.214 deg, 99.66 % of loops held).
ROUGHNESS_NOISE = MatchNoise(effective_points=1.55)
# The default, as before (effective_points 3.5: NEES 1.77 on Intel's relation pairs, 6.80 on FR079's;
# its 5 mm / 0.1 deg floor). Not the roughness model, because the loop verifier and the Lu-Milios
# matches (frontends/loop_closure.py) take their ICPConfig's noise from here too, and their gates are
# tuned to this one: with the roughness model there, full Intel held 99.30 % of its loops (3,037
# accepted), with this one 99.54-99.66 % (3,243-3,256).
RESIDUAL_NOISE = MatchNoise(model="residual", effective_points=3.5, floor=(2.5e-5, 2.5e-5, 3e-6))


class ICPConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    max_iterations: int = Field(30, ge=1)
    gate_levels: int = Field(3, ge=1, description="correspondence gates from max to min")
    max_correspondence: float = Field(0.5, gt=0, description="initial gate (m)")
    min_correspondence: float = Field(0.1, gt=0, description="final gate (m)")
    huber: float = Field(0.03, gt=0, description="Huber threshold on point-to-line residual (m)")
    tolerance_xy: float = Field(1e-4, gt=0)
    tolerance_theta: float = Field(5e-5, gt=0)
    min_inliers: int = Field(20, ge=3)
    noise: MatchNoise = RESIDUAL_NOISE   # or ROUGHNESS_NOISE (above)
    # A normal fitted to a few close points is tilted by their range noise; along a
    # corridor's walls those tilts add up to information the scan does not have (in a
    # simulated corridor, a loop match 17 m off along it claimed a sigma of 2.4 cm there).
    # honest_normals: in the covariance, a correspondence informs the weakest translation
    # direction only where its normal's component along it exceeds normal_noise_sigmas times
    # that normal's own angular noise (from its line fit: the weight 1 - l_min / l_max).
    honest_normals: bool = False
    normal_noise_sigmas: float = Field(3.0, gt=0)


@dataclass(frozen=True)
class Reference:
    """What a scan is matched against: points, normals and weights in one frame."""

    points: np.ndarray
    normals: np.ndarray
    weights: np.ndarray
    tree: KDTree
    packed: np.ndarray        # (N, 5): x, y, normal x, normal y, weight (one gather per iteration)

    @classmethod
    def build(cls, points, normals, weights) -> "Reference":
        packed = np.column_stack([points, normals, weights]).astype(float, copy=False)
        # points, normals and weights are views of the packed rows (no second copy)
        return cls(packed[:, :2], packed[:, 2:4], packed[:, 4], kdtree(packed[:, :2]), packed)

    def __len__(self) -> int:
        return len(self.points)


def _solve3(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    """H^-1 g for a symmetric 3x3 H (cofactors: the matcher solves one per iteration, and
    np.linalg.solve's overhead was 10 % of a match); LinAlgError when H is singular."""
    a, b, c = H[0, 0], H[0, 1], H[0, 2]
    d, e, f = H[1, 1], H[1, 2], H[2, 2]
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    det = a * A + b * B + c * C
    if not np.isfinite(det) or abs(det) <= 1e-300:
        raise np.linalg.LinAlgError("singular normal matrix")
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    g0, g1, g2 = g[0], g[1], g[2]
    return np.array([A * g0 + B * g1 + C * g2, B * g0 + D * g1 + E * g2, C * g0 + E * g1 + F * g2]) / det


class PointToLineICP:
    name = "icp"

    def __init__(self, config: ICPConfig | None = None, normal_neighbours: int = 7, normal_radius: float = 0.5):
        self.config = config or ICPConfig()
        self.normal_neighbours = normal_neighbours
        self.normal_radius = normal_radius
        self._last_roughness: tuple[np.ndarray, float] | None = None
        cfg = self.config
        self._levels = [float(x) for x in np.geomspace(cfg.max_correspondence, cfg.min_correspondence, cfg.gate_levels)]

    def describe(self, points: np.ndarray) -> ScanPoints:
        return make_scan_points(points, self.normal_neighbours, self.normal_radius)

    def build_reference(self, placed) -> Reference:
        return build_reference(placed)

    def match(self, reference: Reference, points: np.ndarray, guess, point_weights=None,
              prior_covariance=None) -> MatchResult:
        """Match points (scan frame) to the reference, starting from guess.

        prior_covariance (world-additive x, y, theta) makes the guess a soft prior,
        which holds the pose where the scan alone is degenerate (a corridor's
        length); the returned covariance is the scan's own, without the prior, so
        a graph that also has the odometry factor does not count it twice.
        """
        cfg = self.config
        pose = np.array(guess, dtype=float)
        start = pose.copy()
        prior_info = None if prior_covariance is None else np.linalg.inv(np.asarray(prior_covariance, float))
        n = len(points)
        pw = None if point_weights is None else np.asarray(point_weights, float)
        converged = False
        it = 0
        rough = self.roughness(points) if cfg.noise.needs_roughness else None
        # Coarse-to-fine gates: iterate at a gate until the update is small, then
        # tighten; a good guess needs a few iterations per level, not a fixed count.
        levels = self._levels
        level = 0
        prev = None
        while it < cfg.max_iterations:
            it += 1
            gate = levels[level]
            J, r, w, _ = self._linearize(reference, points, pose, gate, pw)
            if len(r) < cfg.min_inliers or w.sum() <= 1e-9:
                break
            Jw = (J * w[:, None]).T
            H = Jw @ J
            g = Jw @ r
            if prior_info is not None:
                # Scan information in the units of the final covariance, plus the prior.
                info = cfg.noise.variance(max(float((w * r * r).sum() / w.sum()), 1e-6), w.sum(), rough)
                off = pose - start
                off[2] = wrap(off[2])
                H = H / info + prior_info
                g = g / info + prior_info @ off
            try:
                delta = -_solve3(H + _TINY, g)
            except np.linalg.LinAlgError:
                break
            scale = 1.0 if level == len(levels) - 1 else 10.0
            # A point crossing the gate back and forth makes steps that undo each
            # other: stop half way, at the middle of the cycle.
            cycling = prev is not None and np.hypot(*(delta[:2] + prev[:2])) < cfg.tolerance_xy * scale \
                and abs(delta[2] + prev[2]) < cfg.tolerance_theta * scale
            if cycling:
                delta = delta / 2
            pose[:2] += delta[:2]
            pose[2] = wrap(pose[2] + delta[2])
            prev = delta
            if cycling or (np.hypot(delta[0], delta[1]) < cfg.tolerance_xy * scale
                           and abs(delta[2]) < cfg.tolerance_theta * scale):
                prev = None
                if level == len(levels) - 1:
                    converged = True
                    break
                level += 1
        # Out of iterations at the finest gate is a match (a point hopping across the
        # gate keeps the steps from vanishing); not reaching that gate is not.
        converged = converged or (it >= cfg.max_iterations and level == len(levels) - 1)
        J, r, w, ok = self._linearize(reference, points, pose, cfg.min_correspondence, pw)
        m = len(r)
        if m < cfg.min_inliers:
            return failed_match(pose, n, self.name, m, it)
        if cfg.honest_normals:
            J = self._honest_jacobian(J, w, reference.weights[self._last_idx])
        H = (J * w[:, None]).T @ J
        sigma2 = float((w * r * r).sum() / max(w.sum() - 3.0, 1.0))
        cov = tangent_covariance(hessian_covariance(H, sigma2, w.sum(), cfg.noise, rough),
                                 pose[2], cfg.noise.floor)
        rmse = float(np.sqrt((r * r).mean()))
        return MatchResult(pose, cov, m, n, rmse, it, converged, self.name, is_degenerate(cov))

    def _honest_jacobian(self, J: np.ndarray, w: np.ndarray, normal_weights: np.ndarray) -> np.ndarray:
        """J with each row's translation part along the weakest direction removed where the
        reference normal's component there is within its own noise (see honest_normals)."""
        Ht = (J[:, :2] * w[:, None]).T @ J[:, :2]
        _, vec = np.linalg.eigh(0.5 * (Ht + Ht.T))
        u = vec[:, 0]                                   # the weakest translation direction
        c = J[:, :2] @ u                                # each normal's component along it
        k = max(self.normal_neighbours - 2, 1)
        noise = np.sqrt(np.clip(1.0 - normal_weights, 0.0, 1.0) / k)   # rad, the normal's angular sigma
        fake = np.abs(c) <= self.config.normal_noise_sigmas * noise
        J = J.copy()
        J[:, :2] -= np.where(fake, c, 0.0)[:, None] * u[None, :]
        return J

    def roughness(self, points: np.ndarray) -> float:
        """The scan's roughness on the neighbourhoods its normals would be fitted on (kept for
        the last scan: the frontend's retries and the loop verifier match one scan again)."""
        last = self._last_roughness
        if last is not None and last[0] is points:
            return last[1]
        value = scan_roughness(points, self.normal_neighbours, self.normal_radius)
        self._last_roughness = (points, value)
        return value

    def _linearize(self, ref: Reference, points, pose, gate, pw):
        # (the hot loop of every match: one gather of the packed reference, few array calls)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        rot = points @ np.array([[c, s], [-s, c]])            # the points rotated (rows)
        q = rot + pose[:2]
        dist, idx = ref.tree.query(q, k=1, distance_upper_bound=gate)
        ok = dist < np.inf
        idx = idx[ok]
        self._last_idx = idx
        g = ref.packed[idx]
        rot = rot[ok]
        nx, ny = g[:, 2], g[:, 3]
        r = nx * (q[ok, 0] - g[:, 0]) + ny * (q[ok, 1] - g[:, 1])
        J = np.empty((len(idx), 3))
        J[:, 0] = nx
        J[:, 1] = ny
        J[:, 2] = ny * rot[:, 0] - nx * rot[:, 1]
        w = np.minimum(1.0, self.config.huber / np.maximum(np.abs(r), 1e-12))
        w *= g[:, 4]
        if pw is not None:
            w *= pw[ok]
        return J, r, w, ok


def build_reference(placed) -> Reference:
    """Merge (pose, ScanPoints) pairs placed in one frame into one matching reference."""
    pts = np.concatenate([transform_points(p, s.points) for p, s in placed])
    nrm = np.concatenate([rotate_vectors(p[2], s.normals) for p, s in placed])
    w = np.concatenate([s.weights for _, s in placed])
    return Reference.build(pts, nrm, w)
