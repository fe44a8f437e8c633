"""Continuous-time trajectory scan matching of two sweeps (Achim section 3, after Bosse & Zlot).

The trajectory spanning sweeps A and B is sampled at K times; every sample carries a
small correction c_k = (w_k, u_k) (rotation vector, translation) applied on the left,
in a local world frame, to the pose odometry (or the previous match) gives at that
time. A scanline's correction is interpolated linearly between its two samples, so a
sweep distorted by odometry's rotation error is straightened as its pose is found.

Each iteration voxelizes both sweeps at their current poses, split by sample interval
(so a surfel has one time), and pairs planar surfels of different intervals that lie
close with agreeing normals. A pair (a, b) must satisfy n^T (mu_a - mu_b) = 0, n the
least eigenvector of S_a + S_b; with rotation linearized (sin d = d, cos d = 1) that is
linear in the corrections at the two surfels' mean times. Smoothness terms tie
consecutive corrections with the odometry's own error growth, which is also what
keeps the problem solvable where the surfels do not constrain it (a corridor's axis),
and what makes the covariance say so.

Ground robots lock height, roll and pitch (``ground=True``: unknowns w_z, u_x, u_y per
sample); ``ground=False`` estimates all six (the nodding-laser scans).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from frontends.voxel_features import voxel_features

__all__ = ["CTMatchConfig", "CTMatchResult", "TimedCloud", "match_sweeps", "se2_to_matrix", "matrix_to_se2",
           "transform_lines"]


class CTMatchConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    # coarse voxels first: the odometry's rotation error displaces far points by tens of cm
    schedule: tuple[tuple[float, float], ...] = Field(
        ((0.6, 0.9), (0.3, 0.45), (0.3, 0.3), (0.3, 0.2)),
        description="(voxel size m, correspondence radius m) per outer iteration; the seed uses 0.3 m voxels")
    gn_steps: int = Field(2, ge=1, description="Gauss-Newton steps per correspondence set")
    samples_per_sweep: int = Field(4, ge=1, description="trajectory samples per sweep")
    min_points: int = Field(6, ge=4, description="points for a surfel")
    horizontal_deg: float = Field(15.0, gt=0, lt=90, description="ground: pairs with normals this close to "
                                  "vertical (floors, ceilings, table tops) are left out")
    min_pairs: int = Field(20, ge=1, description="fewer surfel pairs than this: no match")
    normal_agreement_deg: float = Field(20.0, gt=0, lt=90)
    residual_floor: float = Field(0.01, gt=0, description="m: surfel pair noise floor (voxel discretization)")
    cauchy: float = Field(2.0, gt=0, description="Cauchy kernel width in sigmas (moved objects, wrong pairs)")
    # odometry's error growth between samples: fraction of the motion plus a random walk
    rot_frac: float = Field(0.10, ge=0, description="rotation error per rad turned (the seed's odometry over-estimates turns)")
    rot_walk: float = Field(0.004, gt=0, description="rad per sqrt(s)")
    trans_frac: float = Field(0.03, ge=0, description="translation error per m driven")
    trans_walk: float = Field(0.006, gt=0, description="m per sqrt(s)")
    prior_sigma: tuple[float, float] = Field((0.01, 0.004), description="(m, rad) on sweep A's samples when A was matched before")
    max_points: int = Field(45000, ge=1000, description="points used per sweep (strided subsample beyond)")
    ground: bool = True
    # A direction is degenerate when the surfels shrink its variance by less than this factor
    degenerate_ratio: float = Field(0.3, gt=0, lt=1)
    degenerate_sigma: float = Field(0.01, gt=0, description="m (or rad at 1 m) left along such a direction to flag it")
    # The pairs' noise model ignores that neighbouring pairs share errors (voxel
    # discretization, the interpolation model): this factor, measured on the simulator
    # (benchmarks/bench_sweeps.py, NEES), makes the covariance match the spread of the errors.
    covariance_scale: float = Field(1.0, gt=0)


@dataclass(frozen=True)
class TimedCloud:
    """A sweep's points in the sensor-carrying base frame at each point's own time."""

    points: np.ndarray        # (N, 3)
    line: np.ndarray          # (N,) scanline index of each point
    line_stamps: np.ndarray   # (L,)

    @classmethod
    def of(cls, sweep) -> "TimedCloud":
        """From anything with points / line / line_stamps (frontends.spin_geometry.SweepPoints)."""
        return cls(np.asarray(sweep.points, float), np.asarray(sweep.line, np.int64),
                   np.asarray(sweep.line_stamps, float))

    @property
    def stamp(self) -> float:
        return float(self.line_stamps[-1])


@dataclass
class CTMatchResult:
    relative: np.ndarray          # 4x4 pose of B at its last line in A's frame at its last line
    relative_se2: np.ndarray      # (x, y, theta) of the same (ground robots)
    covariance: np.ndarray        # 3x3 (ground) or 6x6 (w, u) in B's tangent (gtsam's between convention)
    a_lines: np.ndarray           # (La, 4, 4) corrected line poses of A (input frame)
    b_lines: np.ndarray           # (Lb, 4, 4) corrected line poses of B (input frame)
    pairs: int                    # surfel pairs in the last iteration
    rms: float                    # m, RMS of the pairs' n^T(mu_a - mu_b) (inliers by the kernel)
    degenerate: bool
    degenerate_directions: np.ndarray   # (k, dof) unit directions in the relative tangent
    seconds: float
    iterations: int
    diagnostics: dict = field(default_factory=dict)


def se2_to_matrix(pose) -> np.ndarray:
    """(x, y, theta) or (n, 3) -> 4x4 (or (n, 4, 4)) on the floor (z = 0)."""
    p = np.asarray(pose, float)
    single = p.ndim == 1
    p = p.reshape(-1, 3)
    T = np.zeros((p.shape[0], 4, 4))
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, 2, 2] = T[:, 3, 3] = 1.0
    T[:, 0, 3], T[:, 1, 3] = p[:, 0], p[:, 1]
    return T[0] if single else T


def matrix_to_se2(T) -> np.ndarray:
    T = np.asarray(T, float)
    return np.stack([T[..., 0, 3], T[..., 1, 3], np.arctan2(T[..., 1, 0], T[..., 0, 0])], axis=-1)


def transform_lines(cloud: TimedCloud, lines: np.ndarray, max_points: int | None = None):
    """World points of a sweep under per-line poses (every point of a line shares its time)."""
    idx = slice(None)
    if max_points is not None and cloud.points.shape[0] > max_points:
        idx = slice(None, None, int(np.ceil(cloud.points.shape[0] / max_points)))
    pts, line = cloud.points[idx], cloud.line[idx]
    R, t = lines[line, :3, :3], lines[line, :3, 3]
    return np.einsum("nij,nj->ni", R, pts) + t, line


def _interp(times: np.ndarray, knots: np.ndarray):
    """Sample interval and weight of each time: value = (1 - a) x[k] + a x[k + 1]."""
    k = np.clip(np.searchsorted(knots, times, side="right") - 1, 0, knots.size - 2)
    span = knots[k + 1] - knots[k]
    a = np.clip((times - knots[k]) / np.where(span > 0, span, 1.0), 0.0, 1.0)
    return k, a


def _corrections_at(w: np.ndarray, u: np.ndarray, k: np.ndarray, a: np.ndarray) -> np.ndarray:
    """4x4 left corrections at interpolated times."""
    wi = (1 - a)[:, None] * w[k] + a[:, None] * w[k + 1]
    ui = (1 - a)[:, None] * u[k] + a[:, None] * u[k + 1]
    C = np.zeros((k.size, 4, 4))
    C[:, :3, :3] = Rotation.from_rotvec(wi).as_matrix()
    C[:, :3, 3] = ui
    C[:, 3, 3] = 1.0
    return C


class _Problem:
    """The pair of sweeps in a local frame (A's first line at the origin: small lever arms)."""

    def __init__(self, a: TimedCloud, a_lines: np.ndarray, b: TimedCloud, b_lines: np.ndarray,
                 cfg: CTMatchConfig, a_prior: bool):
        self.cfg = cfg
        self.a, self.b = a, b
        self.origin = a_lines[0].copy()
        inv = np.linalg.inv(self.origin)
        self.base = np.concatenate([inv @ a_lines, inv @ b_lines])                 # (La + Lb, 4, 4)
        self.stamps = np.concatenate([a.line_stamps, b.line_stamps])
        m = cfg.samples_per_sweep
        self.knots = np.concatenate([np.linspace(a.line_stamps[0], a.stamp, m + 1),
                                     np.linspace(b.line_stamps[0], b.stamp, m + 1)[1:]])
        self.knots = np.maximum.accumulate(self.knots + np.arange(self.knots.size) * 1e-9)
        self.K = self.knots.size
        self.w = np.zeros((self.K, 3))
        self.u = np.zeros((self.K, 3))
        self.dofs = np.array([2, 3, 4]) if cfg.ground else np.arange(6)   # of (w_x, w_y, w_z, u_x, u_y, u_z)
        self.a_prior = a_prior
        self.n_a_knots = m + 1
        self.line_k, self.line_a = _interp(self.stamps, self.knots)
        self._smooth_sigmas()

    def _smooth_sigmas(self) -> None:
        cfg = self.cfg
        # the odometry motion between consecutive samples sets how far their corrections may differ
        k, a = _interp(self.knots, self.stamps)
        T = self.base[k] + a[:, None, None] * (self.base[k + 1] - self.base[k])
        dpos = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
        yaw = np.unwrap(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
        dyaw = np.abs(np.diff(yaw))
        dt = np.diff(self.knots)
        self.sig_rot = cfg.rot_frac * dyaw + cfg.rot_walk * np.sqrt(dt)
        self.sig_trans = cfg.trans_frac * dpos + cfg.trans_walk * np.sqrt(dt)

    def lines(self) -> np.ndarray:
        return _corrections_at(self.w, self.u, self.line_k, self.line_a) @ self.base

    def world(self, max_points: int):
        L = self.lines()
        La = self.a.line_stamps.size
        pa, la = transform_lines(self.a, L[:La], max_points)
        pb, lb = transform_lines(self.b, L[La:], max_points)
        t = np.concatenate([self.a.line_stamps[la], self.b.line_stamps[lb]])
        return np.concatenate([pa, pb]), t

    # -- one linear system ------------------------------------------------------------------
    def pairs(self, voxel: float, radius: float):
        pts, t = self.world(self.cfg.max_points)
        groups = np.clip(np.searchsorted(self.knots, t, side="right") - 1, 0, self.K - 2)
        f = voxel_features(pts, voxel, min_points=self.cfg.min_points, times=t, groups=groups)
        f = f.select(f.planar)
        if len(f) < 2:
            return None
        tree = cKDTree(f.mean)
        kq = min(8, len(f))
        d, j = tree.query(f.mean, k=kq, distance_upper_bound=radius)
        i = np.repeat(np.arange(len(f)), kq).reshape(len(f), kq)
        ok = np.isfinite(d) & (j < len(f))
        jj = np.where(ok, j, 0)
        ok &= f.groups[jj] != f.groups[i]
        cos = np.abs(np.einsum("nkc,nc->nk", f.normal[jj], f.normal))
        ok &= cos >= np.cos(np.radians(self.cfg.normal_agreement_deg))
        # each surfel's nearest acceptable partner in another interval; each unordered pair once
        first = np.where(ok.any(axis=1), ok.argmax(axis=1), -1)
        has = first >= 0
        ia = np.flatnonzero(has)
        ib = jj[ia, first[has]]
        lo, hi = np.minimum(ia, ib), np.maximum(ia, ib)
        key = np.unique(lo * len(f) + hi)
        if key.size < self.cfg.min_pairs:
            return None
        # each surfel moves rigidly with the correction at its mean time as the steps go on
        k, a = _interp(f.mean_time, self.knots)
        self._surfel_at = (k, a, np.linalg.inv(_corrections_at(self.w, self.u, k, a)))
        return f, key // len(f), key % len(f)

    def _surfels_now(self, f):
        k, a, C0inv = self._surfel_at
        D = _corrections_at(self.w, self.u, k, a) @ C0inv
        R = D[:, :3, :3]
        mean = np.einsum("nij,nj->ni", R, f.mean) + D[:, :3, 3]
        scatter = R @ f.scatter @ np.transpose(R, (0, 2, 1))
        return mean, scatter

    def linear_system(self, f, ia, ib):
        cfg = self.cfg
        mean, scatter = self._surfels_now(f)
        S = scatter[ia] + scatter[ib]
        _, V = np.linalg.eigh(S)
        n = V[:, :, 0]
        mu_a, mu_b = mean[ia], mean[ib]
        r = np.einsum("nc,nc->n", n, mu_a - mu_b)
        var = (np.einsum("nc,ncd,nd->n", n, scatter[ia] / f.count[ia, None, None], n)
               + np.einsum("nc,ncd,nd->n", n, scatter[ib] / f.count[ib, None, None], n)
               + cfg.residual_floor ** 2)
        sig = np.sqrt(var)
        z = r / sig
        wrob = 1.0 / (1.0 + (z / cfg.cauchy) ** 2)           # Cauchy IRLS weight
        if cfg.ground:
            # Floors and ceilings say nothing about (x, y, yaw); their normals' noise would
            # still pose as information (a tilted normal's x part) and hide a degeneracy.
            wrob = np.where(np.abs(n[:, 2]) > np.cos(np.radians(cfg.horizontal_deg)), 0.0, wrob)
        P = r.size
        J = np.zeros((P, self.K, 6))
        for mu, t, sign in ((mu_a, f.mean_time[ia], 1.0), (mu_b, f.mean_time[ib], -1.0)):
            k, a = _interp(t, self.knots)
            row = sign * np.concatenate([np.cross(mu, n), n], axis=1)      # d r / d (w, u) at that time
            np.add.at(J, (np.arange(P), k), (1 - a)[:, None] * row)
            np.add.at(J, (np.arange(P), k + 1), a[:, None] * row)
        J = J[:, :, self.dofs].reshape(P, -1)
        W = wrob / var
        H = J.T @ (J * W[:, None])
        g = J.T @ (W * r)
        Hd = H.copy()
        H, g = self._priors(H, g)
        return H, g, Hd, r, sig, wrob

    def _priors(self, H, g):
        cfg = self.cfg
        d = self.dofs.size
        state = np.concatenate([self.w, self.u], axis=1)[:, self.dofs]     # (K, d)
        rot = self.dofs < 3
        for k in range(self.K - 1):                                          # K - 1 small blocks
            s = np.where(rot, self.sig_rot[k], self.sig_trans[k])
            info = 1.0 / s ** 2
            diff = state[k + 1] - state[k]
            i0, i1 = slice(k * d, (k + 1) * d), slice((k + 1) * d, (k + 2) * d)
            H[i0, i0] += np.diag(info)
            H[i1, i1] += np.diag(info)
            H[i0, i1] -= np.diag(info)
            H[i1, i0] -= np.diag(info)
            g[i0] -= info * diff
            g[i1] += info * diff
        # the gauge: sample 0 (A's first line) stays where it is
        H[:d, :d] += np.eye(d) * 1e12
        if self.a_prior:
            sa = np.where(rot, cfg.prior_sigma[1], cfg.prior_sigma[0])
            for k in range(1, self.n_a_knots):
                i0 = slice(k * d, (k + 1) * d)
                H[i0, i0] += np.diag(1.0 / sa ** 2)
                g[i0] += state[k] / sa ** 2
        return H, g

    def apply(self, dx: np.ndarray) -> None:
        d = self.dofs.size
        step = np.zeros((self.K, 6))
        step[:, self.dofs] = dx.reshape(self.K, d)
        dw, du = step[:, :3], step[:, 3:]
        R = Rotation.from_rotvec(dw)
        self.w = (R * Rotation.from_rotvec(self.w)).as_rotvec()
        self.u = R.apply(self.u) + du

    # -- the answer ------------------------------------------------------------------------------
    def relative(self):
        L = self.lines()
        La = self.a.line_stamps.size
        A, B = L[La - 1], L[-1]
        return np.linalg.inv(A) @ B, A, B

    def relative_jacobian(self, B: np.ndarray) -> np.ndarray:
        """d (B's right tangent relative to A) / d unknowns, from the left corrections at both stamps."""
        d = self.dofs.size
        G = np.zeros((6, self.K * d))
        R, t = B[:3, :3], B[:3, 3]
        # xi = Ad(B^-1) (delta_B - delta_A): w' = R^T w, u' = R^T (u + w x t)
        Ad = np.zeros((6, 6))
        Ad[:3, :3] = R.T
        Ad[3:, 3:] = R.T
        Ad[3:, :3] = R.T @ -np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        for stamp, sign in ((self.a.stamp, -1.0), (self.b.stamp, 1.0)):
            k, a = _interp(np.array([stamp]), self.knots)
            for kk, wt in ((int(k[0]), 1 - float(a[0])), (int(k[0]) + 1, float(a[0]))):
                G[:, kk * d:(kk + 1) * d] += sign * wt * Ad[:, self.dofs]
        # ground: gtsam Pose2's tangent order (x, y, theta)
        return G[[3, 4, 2]] if self.cfg.ground else G


def match_sweeps(a: TimedCloud, a_lines: np.ndarray, b: TimedCloud, b_lines: np.ndarray,
                 config: CTMatchConfig | None = None, *, a_matched: bool = False) -> CTMatchResult:
    """Corrects the trajectory across sweeps A and B; returns B relative to A and both corrected.

    a_lines, b_lines: (L, 4, 4) initial pose of each scanline (any common frame): odometry,
    or for A the previous match's result (then a_matched=True holds A near it).
    """
    cfg = config or CTMatchConfig()
    t0 = time.perf_counter()
    prob = _Problem(a, np.asarray(a_lines, float), b, np.asarray(b_lines, float), cfg, a_matched)
    it = 0
    last = None
    for voxel, radius in cfg.schedule:
        found = prob.pairs(voxel, radius)
        if found is None:
            break
        f, ia, ib = found
        for _ in range(cfg.gn_steps):
            it += 1
            H, g, Hd, r, sig, wrob = prob.linear_system(f, ia, ib)
            dx = -np.linalg.solve(H, g)
            prob.apply(dx)
            last = (H, Hd, r, sig, wrob, f, ia, ib)
    rel, A, B = prob.relative()
    dof = 3 if cfg.ground else 6
    if last is None:
        cov = np.diag([0.25, 0.25, 0.1] if cfg.ground else [0.1] * 3 + [0.25] * 3)
        return CTMatchResult(rel, matrix_to_se2(rel), cov, prob.origin @ prob.lines()[:a.line_stamps.size],
                             prob.origin @ prob.lines()[a.line_stamps.size:], 0, float("nan"), True,
                             np.eye(dof), time.perf_counter() - t0, it, {"reason": "no planar surfels"})
    H, Hd, r, sig, wrob, f, ia, ib = last
    G = prob.relative_jacobian(B)
    cov_full = np.linalg.inv(H)
    cov = cfg.covariance_scale * (G @ cov_full @ G.T)
    # the same system without the surfels: what odometry alone would say
    Hp, _ = prob._priors(np.zeros_like(H), np.zeros(H.shape[0]))
    cov_prior = cfg.covariance_scale * (G @ np.linalg.inv(Hp) @ G.T)
    # generalized eigen-directions: variance ratio data/prior near 1 = the surfels add nothing
    Lp = np.linalg.cholesky(cov_prior + 1e-15 * np.eye(dof))
    Li = np.linalg.inv(Lp)
    ratio, vec = np.linalg.eigh(Li @ cov @ Li.T)
    dirs = (Lp @ vec).T
    # degenerate: the surfels barely shrink the variance there, and what is left is not small
    # (turning in place, odometry's translation is already tight: not a degeneracy)
    unit = dirs / np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-12)
    left = np.sqrt(np.einsum("ki,ij,kj->k", unit, cov, unit))
    bad = (ratio > cfg.degenerate_ratio) & (left > cfg.degenerate_sigma)
    dirs = dirs[bad]
    dirs = dirs / np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-12)
    inl = wrob > 0.5
    rms = float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else float("nan")
    lines = prob.origin @ prob.lines()
    La = a.line_stamps.size
    cov = 0.5 * (cov + cov.T)
    return CTMatchResult(rel, matrix_to_se2(rel), cov, lines[:La], lines[La:], int(r.size), rms,
                         bool(bad.any()), dirs, time.perf_counter() - t0, it,
                         {"variance_ratio": ratio, "surfels": len(f), "inliers": int(inl.sum())})
