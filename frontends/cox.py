"""Extended Cox matcher (Gutmann et al., AMOS, sec 3.1): scan points against line segments.

The reference is the line segments of the placed scans, not an a-priori map. The
current scan is line-filtered (points off its own segments are clutter for a
polygonal model), each point is assigned to the nearest reference SEGMENT (the
finite one: a point beyond a wall's end must not snap to its extension), far
assignments (> d_max) are dropped and only the best keep_fraction of the rest
is used, then one Gauss-Newton step of point-to-line least squares on
(x, y, theta); repeated to convergence.

Covariance: sigma^2 H^-1 of the point-to-line residuals (shared hessian_covariance)
plus what the reference segments' own fit noise adds: a segment's offset and
direction error moves all its residuals together, which no count of points
averages away.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.special import ndtri

from frontends.lines import LineConfig, Lines, concat_lines, extract_lines, line_filter, transform_lines
from frontends.matching import MatchNoise, MatchResult, failed_match, hessian_covariance, is_degenerate, tangent_covariance
from proto.se2 import wrap


class CoxConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    d_max: float = Field(2.0, gt=0, description="assignments farther than this are dropped (m)")
    min_distance: float = Field(0.25, gt=0, description="final assignment gate, reached by shrinking from d_max (m)")
    gate_shrink: float = Field(0.25, gt=0, lt=1, description="gate factor per iteration")
    keep_fraction: float = Field(0.8, gt=0, le=1, description="best share of assignments used")
    max_iterations: int = Field(30, ge=1)
    tolerance_xy: float = Field(1e-4, gt=0)
    tolerance_theta: float = Field(2e-5, gt=0)
    min_points: int = Field(20, ge=3, description="fewer used assignments: failed match")
    min_segments: int = Field(2, ge=1, description="fewer reference segments: failed match")
    # The residual model: Cox's own roughness (its segments' line-fit noise) carries the fit on
    # Intel to FR079 worse (NEES mean 12.4 there against 7.1). effective_points fitted on
    # Intel's relation pairs (benchmarks/bench_covariance.py --calibrate intel).
    noise: MatchNoise = MatchNoise(model="residual", effective_points=2.75)
    free_sigma: float = Field(0.05, gt=0, description="a direction the residuals pin down worse than this "
                              "(bare 1-sigma, m; heading times the scan's radius) keeps the guess")
    reference_noise: bool = Field(True, description="add the reference segments' fit noise to the covariance")
    lines: LineConfig = LineConfig()


@dataclass(frozen=True)
class SegmentModel:
    """Reference segments in one frame, as flat arrays for the N x M distance."""

    lines: Lines
    d: np.ndarray        # (M, 2) p1 - p0
    inv_len2: np.ndarray  # (M,)

    @classmethod
    def build(cls, lines: Lines) -> "SegmentModel":
        d = lines.p1 - lines.p0
        return cls(lines, d, 1.0 / np.maximum((d * d).sum(1), 1e-12))

    def __len__(self) -> int:
        return len(self.lines)


def _trim_consistency(keep: float) -> float:
    """Factor that makes the variance of the best `keep` share of Gaussian residuals unbiased."""
    if keep >= 1.0:
        return 1.0
    q = float(ndtri(0.5 + keep / 2))
    return keep / (keep - 2 * q * np.exp(-0.5 * q * q) / np.sqrt(2 * np.pi))


class ExtendedCox:
    name = "cox"

    def __init__(self, config: CoxConfig | None = None):
        self.config = config or CoxConfig()
        self._consistency = _trim_consistency(self.config.keep_fraction)

    def describe(self, points: np.ndarray) -> Lines:
        return extract_lines(points, self.config.lines)

    def build_reference(self, placed) -> SegmentModel:
        return SegmentModel.build(concat_lines([transform_lines(p, f) for p, f in placed]))

    def _system(self, ref: SegmentModel, q_local, pose, gate: float):
        """Point-to-line residuals and Jacobian of the kept assignments at pose.

        Each point goes to its nearest finite segment (N x M at once); residual and
        Jacobian are those of the segment's infinite line.
        """
        L = ref.lines
        c, s = np.cos(pose[2]), np.sin(pose[2])
        px = c * q_local[:, 0] - s * q_local[:, 1]
        py = s * q_local[:, 0] + c * q_local[:, 1]
        qx, qy = px + pose[0], py + pose[1]
        wx = qx[:, None] - L.p0[:, 0]
        wy = qy[:, None] - L.p0[:, 1]
        t = (wx * ref.d[:, 0] + wy * ref.d[:, 1]) * ref.inv_len2
        np.clip(t, 0.0, 1.0, out=t)
        wx -= t * ref.d[:, 0]
        wy -= t * ref.d[:, 1]
        d2 = wx * wx + wy * wy
        seg = np.argmin(d2, axis=1)
        dist = d2[np.arange(len(seg)), seg]
        # Within d_max, then the best keep_fraction by distance (the rest are outliers).
        sel = np.flatnonzero(dist <= gate * gate)
        k = int(np.ceil(self.config.keep_fraction * len(sel)))
        if 0 < k < len(sel):
            sel = sel[np.argpartition(dist[sel], k - 1)[:k]]
        seg, px, py, qx, qy = seg[sel], px[sel], py[sel], qx[sel], qy[sel]
        nx, ny = L.normal[seg, 0], L.normal[seg, 1]
        r = nx * qx + ny * qy - L.rho[seg]
        J = np.empty((len(sel), 3))
        J[:, 0], J[:, 1], J[:, 2] = nx, ny, ny * px - nx * py
        return J, r, seg, np.column_stack([qx, qy])

    def match(self, reference: SegmentModel, points: np.ndarray, guess, prior_covariance=None, *,
              own_lines: Lines | None = None) -> MatchResult:
        """Place beam-ordered points (scan frame) on the reference segments, from guess.

        prior_covariance (world-additive) makes the guess a soft prior, as in
        PointToLineICP; the returned covariance is the scan's own, without it.
        own_lines: the scan's lines when the caller has them already (the combined matcher).
        """
        cfg = self.config
        points = np.asarray(points, float)
        n = len(points)
        pose = np.array(guess, dtype=float)
        if len(reference) < cfg.min_segments or n < cfg.min_points:
            return failed_match(pose, n, self.name)
        own = extract_lines(points, cfg.lines) if own_lines is None else own_lines
        q_local = points[line_filter(points, own)]
        if len(q_local) < cfg.min_points:
            return failed_match(pose, n, self.name)
        # Whether a direction is open is judged at the noise level: the residuals also
        # hold the misalignment still to be removed (every direction looks open at
        # first), so the scan's own line-fit noise bounds them.
        noise2 = max(float(np.sum(own.rms ** 2 * own.count) / max(own.count.sum(), 1)), 1e-8)
        start = pose.copy()
        prior_info = None if prior_covariance is None else np.linalg.inv(np.asarray(prior_covariance, float))
        converged = False
        it = 0
        system = None
        # d_max at first, shrunk every iteration down to min_distance: assignments
        # two metres off place a scan roughly, and would hold a wrong pose at the end.
        gate = cfg.d_max
        while it < cfg.max_iterations:
            it += 1
            system = self._system(reference, q_local, pose, gate)
            J, r = system[0], system[1]
            if len(r) < cfg.min_points:
                break
            H, g = J.T @ J, J.T @ r
            if prior_info is not None:
                # Scan information in the units of the final covariance, plus the prior.
                m = len(r)
                info = cfg.noise.variance(max(float(r @ r) / m * self._consistency, 1e-6), m, noise2)
                off = pose - start
                off[2] = wrap(off[2])
                H = H / info + prior_info
                g = g / info + prior_info @ off
            try:
                # The residuals once aligned, the line fits' noise while still misaligned.
                level = min(noise2, float(r @ r) / len(r) * self._consistency)
                delta = -self._step(H, g, level, noise2, q_local, prior_info is None)
            except np.linalg.LinAlgError:
                break
            # A trust region: no step longer than half the gate, so a few far
            # assignments cannot throw the pose past the walls that would correct it.
            delta *= min(1.0, 0.5 * gate / max(float(np.hypot(delta[0], delta[1])), 1e-12))
            pose[:2] += delta[:2]
            pose[2] = wrap(pose[2] + delta[2])
            small = np.hypot(delta[0], delta[1]) < cfg.tolerance_xy and abs(delta[2]) < cfg.tolerance_theta
            if small and gate <= cfg.min_distance:
                converged = True
                break
            gate = max(cfg.min_distance, gate * cfg.gate_shrink)
        # Converged: the last linearization is at the pose to within the tolerance, reuse it.
        J, r, seg, q = system if converged else self._system(reference, q_local, pose, gate)
        m = len(r)
        if m < cfg.min_points:
            return failed_match(pose, n, self.name, m, it)
        H = J.T @ J
        # The kept residuals are the smaller ones: scale their variance back to the whole.
        sigma2 = float(r @ r) / max(m - 3.0, 1.0) * self._consistency
        # The scan's roughness: its own line fits' noise.
        cov = hessian_covariance(H, sigma2, m, cfg.noise, noise2)
        if cfg.reference_noise and np.all(np.abs(cov) < 1e2):
            cov = cov + self._reference_term(reference, H, J, seg, q)
        cov = tangent_covariance(cov, pose[2], cfg.noise.floor)
        rmse = float(np.sqrt((r * r).mean()))
        return MatchResult(pose, cov, m, n, rmse, it, converged, self.name, is_degenerate(cov))

    def _step(self, H, g, noise2: float, roughness2: float, q_local, truncate: bool):
        """Gauss-Newton step, none along a translation the scan leaves open (a corridor's length).

        There the assignments at the segments' ends decide the step, so the pose
        would wander with the noise; it stays at the guess and the covariance says
        so. Only translation is held: the heading is what walls measure best.
        """
        if not truncate:
            return np.linalg.solve(H + 1e-12 * np.eye(3), g)
        # Translation information once the heading is solved for (Schur complement).
        Htt = H[:2, :2] - np.outer(H[:2, 2], H[2, :2]) / max(H[2, 2], 1e-12)
        # In the units of the reported covariance, so "open" means what the covariance says.
        sigma2 = self.config.noise.variance(noise2, len(q_local), roughness2)
        # The weaker eigenvalue in closed form first: most scans have no open direction.
        half = 0.5 * (Htt[0, 0] + Htt[1, 1])
        weakest = half - np.hypot(0.5 * (Htt[0, 0] - Htt[1, 1]), Htt[0, 1])
        if sigma2 / max(weakest, 1e-300) < self.config.free_sigma ** 2:
            return np.linalg.solve(H + 1e-12 * np.eye(3), g)
        lam, vec = np.linalg.eigh(Htt)
        open_ = sigma2 / np.maximum(lam, 1e-300) >= self.config.free_sigma ** 2
        # Steps only in the closed translation directions and the heading.
        cols = [np.array([*vec[:, i], 0.0]) for i in range(2) if not open_[i]] + [np.array([0.0, 0.0, 1.0])]
        B = np.column_stack(cols)
        z = np.linalg.solve(B.T @ H @ B + 1e-12 * np.eye(B.shape[1]), B.T @ g)
        return B @ z

    @staticmethod
    def _reference_term(ref: SegmentModel, H, J, seg, q):
        """H^-1 (sum over segments of its offset and direction noise, shared by its residuals) H^-1."""
        L = ref.lines
        M = len(L)
        # Residual error from segment k: d_rho + s * d_phi, s the along-line offset from its centroid.
        tang = np.column_stack([-L.normal[:, 1], L.normal[:, 0]])
        s = ((q - L.centroid[seg]) * tang[seg]).sum(1)
        G = np.zeros((M, 3))
        S = np.zeros((M, 3))
        np.add.at(G, seg, J)
        np.add.at(S, seg, J * s[:, None])
        B = (G * L.rho_variance[:, None]).T @ G + (S * L.angle_variance[:, None]).T @ S
        try:
            Hi = np.linalg.inv(H)
        except np.linalg.LinAlgError:
            return np.zeros((3, 3))
        out = Hi @ B @ Hi
        return 0.5 * (out + out.T)
