"""Batch optimization of a whole pose graph (2D or 3D): initialization, then Levenberg-Marquardt.

Robust mode runs GNC with the truncated-least-squares loss (Yang et al., RA-L 2020): the
odometry chain (consecutive ids) is a known inlier and every loop closure gets a weight that
ends at 0 or 1, so the result says which loops were kept. Huber/Cauchy kernels only shrink
a false loop's pull; TLS drops it, which is what a few percent of wrong closures need.

In 2D a pre-filter runs first (prefilter()): loops that agree with a neighbouring loop
(pairwise cycle consistency, PCM-style but only between loops whose ends are a few poses
apart) give a reference estimate and the files' real noise level; loops far off that
reference (prefilter_gate x GNC's threshold) are not handed to GNC. GNC-TLS stays the arbiter
of every loop that remains, supported ones included, and it starts from the reference with
its threshold at the measured noise: on city10000 with as many false loops as true ones this
takes ~10 s instead of many minutes, and on M3500 at 50 % it no longer drops a true loop.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.stats import chi2

from graph.g2o import (PoseGraphData, from_values, information_gtsam, isotropic_information, odometry_chain,
                       to_factor_graph, to_values, yaw)


class BatchConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    # "information": the file's full matrices (maximum likelihood); "sesync": isotropic weights
    # whose cost is SE-Sync's objective to second order, to compare with its published optima.
    weights: str = Field("information", pattern="^(information|sesync)$")
    # auto = chordal without robust mode; the odometry chain with it (a chordal estimate
    # would already average the false loops in).
    init: str = Field("auto", pattern="^(auto|chordal|file|odometry)$")
    max_iterations: int = Field(100, ge=1)
    relative_error_tol: float = Field(1e-6, ge=0)
    absolute_error_tol: float = Field(0.0, ge=0)
    robust: bool = False
    # A loop stays an inlier while its whitened squared error is below this chi-square
    # quantile (times the measured noise scale, see recalibrate_below).
    inlier_probability: float = Field(0.99, gt=0, lt=1)
    # GNC's mu grows by this factor per step (gtsam's default 1.4); fewer steps, faster, coarser.
    gnc_mu_step: float = Field(2.0, gt=1)
    # After a GNC pass, the kept edges' residuals measure how wide the file's covariances are:
    # if their variance factor is below this, GNC reruns with the threshold scaled by it.
    # (intel, M3500, city10000, w100: 0.002-0.02, i.e. their covariances are 50-500x too wide.)
    # 0 disables.
    recalibrate_below: float = Field(0.5, ge=0, le=1)
    recalibrate_passes: int = Field(3, ge=0)
    # LM tolerance inside each GNC step: the weights converge long before the poses do,
    # and the final pass on the kept edges restores full accuracy.
    gnc_inner_relative_tol: float = Field(1e-3, ge=0)
    gnc_inner_max_iterations: int = Field(10, ge=1)
    # Pre-filter before GNC (2D; see prefilter()): loops pairwise consistent with a neighbouring
    # loop build a reference estimate; loops whose squared error there exceeds prefilter_gate
    # times GNC's (calibrated) threshold never reach GNC. GNC still decides every other loop.
    prefilter: bool = True
    # Two loops are neighbours when both their ends lie within this many poses of each other.
    prefilter_window: int = Field(10, ge=1)
    # A pair is consistent when its cycle's Mahalanobis distance (scaled by the pairs' median)
    # is below this chi-square quantile.
    prefilter_pair_probability: float = Field(0.999, gt=0, lt=1)
    # At the reference, unsupported true loops sat at most ~100x GNC's threshold (M3500) and
    # false loops at >= ~90x (city10000 at 50 %): GNC decides that overlap; 1000 leaves the
    # true side a factor 10 and still stops all but a handful of false loops.
    prefilter_gate: float = Field(1000.0, gt=1)


@dataclass
class BatchResult:
    rotations: np.ndarray           # (N, d, d), rows as in the input graph
    translations: np.ndarray        # (N, d)
    values: gtsam.Values
    init: str                       # the initialization that was used
    iterations: int                 # LM iterations of the final pass
    error: float                    # gtsam's error (1/2 sum of squared whitened residuals) at the result
    seconds: dict = field(default_factory=dict)   # init / gnc / optimize / total
    kept: np.ndarray | None = None  # robust mode: per-edge bool, the edges in the final solution
    gnc_weights: np.ndarray | None = None
    noise_scale: float | None = None  # robust mode: the factor the GNC threshold was scaled by
    prefilter: PrefilterResult | None = None  # robust mode with the pre-filter

    def loops_kept(self, g: PoseGraphData) -> np.ndarray:
        """Robust mode: the indices of the loop-closure edges that were kept."""
        return np.flatnonzero(self.kept & ~g.odometry)


def _prior(g: PoseGraphData, pose=None):
    # Fixes the gauge only: the optimum can always satisfy it exactly, so its weight is moot.
    k = int(g.ids[0])
    if g.dim == 2:
        return gtsam.PriorFactorPose2(k, pose or gtsam.Pose2(), gtsam.noiseModel.Unit.Create(3))
    return gtsam.PriorFactorPose3(k, pose or gtsam.Pose3(), gtsam.noiseModel.Unit.Create(6))


def _lm_params(config: BatchConfig, relative_tol: float | None = None) -> gtsam.LevenbergMarquardtParams:
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(config.max_iterations)
    p.setRelativeErrorTol(config.relative_error_tol if relative_tol is None else relative_tol)
    p.setAbsoluteErrorTol(config.absolute_error_tol)
    return p


def chordal_initial(g: PoseGraphData, graph: gtsam.NonlinearFactorGraph | None = None,
                    diagonal: bool = False) -> gtsam.Values:
    """Rotations first (linear in 2D: LAGO; chordal relaxation in 3D), then translations.

    graph: the problem's factor graph with a prior on row 0, reused when it suits; LAGO reads
    only diagonal noise models and rejects full ones, so in 2D it is reused only if diagonal."""
    if graph is None or (g.dim == 2 and not diagonal):
        graph = to_factor_graph(g, isotropic_information(g))
        graph.add(_prior(g))
    if g.dim == 2:
        return gtsam.lago.initialize(graph)
    return gtsam.InitializePose3.initialize(graph)


def initial_values(g: PoseGraphData, method: str, graph: gtsam.NonlinearFactorGraph | None = None,
                   diagonal: bool = False) -> gtsam.Values:
    """graph, diagonal: see chordal_initial; the other methods ignore them."""
    if method == "chordal":
        return chordal_initial(g, graph, diagonal)
    if method == "odometry":
        return to_values(g, *odometry_chain(g))
    if method == "file":
        return to_values(g)
    raise ValueError(method)


def _file_pose(g: PoseGraphData, row: int):
    if g.dim == 2:
        return gtsam.Pose2(*g.translations[row], float(np.arctan2(g.rotations[row, 1, 0], g.rotations[row, 0, 0])))
    return gtsam.Pose3(gtsam.Rot3(g.rotations[row]), g.translations[row])


# ---------------------------------------------------------------- pre-filter (2D)

def _se2(t: np.ndarray, theta: np.ndarray) -> np.ndarray:
    return np.column_stack([t[:, 0], t[:, 1], theta])


def _compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a * b for (M, 3) arrays of x, y, theta."""
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    return np.column_stack([a[:, 0] + c * b[:, 0] - s * b[:, 1], a[:, 1] + s * b[:, 0] + c * b[:, 1],
                            np.arctan2(np.sin(a[:, 2] + b[:, 2]), np.cos(a[:, 2] + b[:, 2]))])


def _inverse(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    return np.column_stack([-c * a[:, 0] - s * a[:, 1], s * a[:, 0] - c * a[:, 1], -a[:, 2]])


def _adjoint(p: np.ndarray) -> np.ndarray:
    """gtsam's Pose2::AdjointMap: X Exp(d) = Exp(Ad(X) d) X."""
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    A = np.zeros((len(p), 3, 3))
    A[:, 0, 0], A[:, 0, 1], A[:, 1, 0], A[:, 1, 1] = c, -s, s, c
    A[:, 0, 2], A[:, 1, 2], A[:, 2, 2] = p[:, 1], -p[:, 0], 1.0
    return A


def _sandwich(A: np.ndarray, S: np.ndarray) -> np.ndarray:
    return A @ S @ np.swapaxes(A, 1, 2)


def _se2_squared_errors(g: PoseGraphData, values, edges: np.ndarray, info: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis error of each edge at values (gtsam.Values or (N, 3) x, y, theta),
    with the BetweenFactor error (Z^-1 Xi^-1 Xj) taken as (x, y, theta) (first order)."""
    if not isinstance(values, np.ndarray):
        R, t = from_values(g, values)
        values = _se2(t, yaw(R))
    Z = _se2(g.rel_translations[edges], yaw(g.rel_rotations[edges]))
    E = _compose(_inverse(Z), _compose(_inverse(values[g.i[edges]]), values[g.j[edges]]))
    return np.einsum("ma,mab,mb->m", E, info[edges], E)


@dataclass
class PrefilterResult:
    supported: np.ndarray        # per edge: a loop with a consistent neighbouring loop
    passed: np.ndarray           # per edge: odometry, or a loop that goes on to GNC
    values: gtsam.Values         # the reference estimate (odometry + supported loops)
    noise_scale: float           # the reference's variance factor (file covariances x this)
    pairs: int                   # neighbouring loop pairs tested
    consistent_pairs: int
    pair_scale: float            # the pairs' median Mahalanobis distance / chi-square's median
    readmitted: int = 0          # loops the gate turned away that GNC's solution agreed with


def pairwise_support(g: PoseGraphData, info: np.ndarray, window: int = 10,
                     probability: float = 0.999) -> tuple[np.ndarray, int, int, float]:
    """Loops that agree with a neighbouring loop (PCM-style pairwise consistency, local pairs).

    Loops a = (i, j) and b = (k, l) are neighbours when |i - k| <= window and |j - l| <= window.
    Their cycle i -a-> j -odometry-> l -b^-1-> k -odometry-> i is the identity up to noise; its
    error is tested with the first-order covariance of the two loops and the two short
    odometry segments (the segments' world-frame covariances are prefix sums along the
    dead-reckoning chain), scaled by the median over all pairs, since the files' covariances
    are 50-500x too wide. Random false loops have no neighbours, or disagree with them; true
    loops come in runs (intel, M3500, city10000: 95, 90, 98 % of them are supported).

    Returns (per-edge supported mask, pairs tested, consistent pairs, pair scale).
    """
    n = g.num_poses
    supported = np.zeros(g.num_edges, bool)
    R, t = odometry_chain(g, g.odometry)
    D = _se2(t, yaw(R))
    cov = np.linalg.inv(info)
    odo = np.flatnonzero(g.odometry & (g.i != g.j))
    low = np.minimum(g.i[odo], g.j[odo])
    # S[r]: world-frame covariance of the odometry step r -> r+1; P[r] = sum of S over steps < r.
    # An edge's noise (at its head j) moves everything after it by Ad(D_j) delta.
    S = np.zeros((n, 3, 3))
    has = np.zeros(n, bool)
    np.add.at(S, low, _sandwich(_adjoint(D[g.j[odo]]), cov[odo]))
    has[low] = True
    P = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(S[:-1], 0)])
    gaps = np.concatenate([[0], np.cumsum(~has[:-1])])          # missing odometry steps before row r
    L = np.flatnonzero(~g.odometry & (g.i != g.j))
    if len(L) < 2:
        return supported, 0, 0, 1.0
    i, j = g.i[L].copy(), g.j[L].copy()
    Z = _se2(g.rel_translations[L], yaw(g.rel_rotations[L]))
    C = cov[L].copy()
    flip = i > j                                                # orient every loop from the older pose
    C[flip] = _sandwich(_adjoint(Z[flip]), C[flip])             # noise of Z^-1 at its new head
    Z[flip] = _inverse(Z[flip])
    i[flip], j[flip] = j[flip], i[flip]
    # Neighbour candidates from a grid of window x window cells over (i, j).
    key = (i // window) * (n // window + 2) + j // window
    order = np.argsort(key, kind="stable")
    ks = key[order]
    A, B = [], []
    for di in (0, 1):
        for dj in (-1, 0, 1):
            if di == 0 and dj == -1:
                continue
            k2 = key + di * (n // window + 2) + dj
            lo, hi = np.searchsorted(ks, k2, "left"), np.searchsorted(ks, k2, "right")
            cnt = hi - lo
            a = np.repeat(np.arange(len(L)), cnt)
            off = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            A.append(a)
            B.append(order[np.repeat(lo, cnt) + off])
    a, b = np.concatenate(A), np.concatenate(B)
    m = (a != b) & (np.abs(i[a] - i[b]) <= window) & (np.abs(j[a] - j[b]) <= window)
    a, b = a[m], b[m]
    u = np.unique(np.minimum(a, b) * len(L) + np.maximum(a, b))
    a, b = u // len(L), u % len(L)
    ia, ja, ib, jb = i[a], j[a], i[b], j[b]
    same_run = (gaps[np.maximum(ja, jb)] == gaps[np.minimum(ja, jb)]) & \
               (gaps[np.maximum(ia, ib)] == gaps[np.minimum(ia, ib)])
    a, b, ia, ja, ib, jb = a[same_run], b[same_run], ia[same_run], ja[same_run], ib[same_run], jb[same_run]
    if not len(a):
        return supported, 0, 0, 1.0
    # World-frame (left) errors add up to first order: each factor's noise enters through the
    # adjoint of the pose where it acts.
    Pj = _compose(D[ia], Z[a])
    G1 = _compose(Pj, _inverse(D[ja]))                          # odometry ja -> jb, moved to Pj
    Pl = _compose(G1, D[jb])
    Pk = _compose(Pl, _inverse(Z[b]))
    G2 = _compose(Pk, _inverse(D[ib]))                          # odometry ib -> ia, moved to Pk
    E = _compose(_compose(G2, D[ia]), _inverse(D[ia]))
    seg1 = np.where((jb >= ja)[:, None, None], P[jb] - P[ja], P[ja] - P[jb])
    seg2 = np.where((ia >= ib)[:, None, None], P[ia] - P[ib], P[ib] - P[ia])
    cov_e = (_sandwich(_adjoint(Pj), C[a]) + _sandwich(_adjoint(G1), seg1) +
             _sandwich(_adjoint(Pl), C[b]) + _sandwich(_adjoint(G2), seg2))
    d2 = np.einsum("ma,mab,mb->m", E, np.linalg.inv(cov_e), E)
    scale = float(np.median(d2) / chi2.ppf(0.5, 3))
    ok = d2 <= scale * chi2.ppf(probability, 3)
    supported[L[a[ok]]] = True
    supported[L[b[ok]]] = True
    return supported, int(len(a)), int(ok.sum()), scale


def prefilter(g: PoseGraphData, info: np.ndarray, config: BatchConfig, diagonal: bool,
              prior=None) -> PrefilterResult | None:
    """The loops worth GNC's time: a reference estimate from the odometry and the pairwise
    supported loops (chordal start + LM: those loops are clean), its variance factor as the
    noise scale, then every loop's squared error there against prefilter_gate times GNC's
    scaled threshold. None (no pre-filter) when no loop is supported."""
    supported, pairs, good, pair_scale = pairwise_support(g, info, config.prefilter_window,
                                                          config.prefilter_pair_probability)
    base = g.odometry | supported
    dof = info.shape[1]
    redundancy = dof * (int(base.sum()) - g.num_poses + 1)
    if not supported.any() or redundancy <= 0:
        return None
    sub = g.subset(base)
    graph = to_factor_graph(sub, info[base])
    graph.add(prior if prior is not None else _prior(g))
    lm = gtsam.LevenbergMarquardtOptimizer(graph, initial_values(sub, "chordal", graph, diagonal), _lm_params(config))
    values = lm.optimize()
    R, t = from_values(g, values)
    X = _se2(t, yaw(R))
    err = _se2_squared_errors(g, X, np.arange(g.num_edges), info)
    noise = float(err[base].sum() / redundancy)
    gate = config.prefilter_gate * chi2.ppf(config.inlier_probability, dof) * min(noise, 1.0)
    passed = g.odometry | supported | (err <= gate)
    return PrefilterResult(supported, passed, values, noise, pairs, good, pair_scale)


def solve(g: PoseGraphData, config: BatchConfig | None = None) -> BatchResult:
    config = config or BatchConfig()
    t0 = time.perf_counter()
    init = config.init if config.init != "auto" else ("odometry" if config.robust else "chordal")
    info = isotropic_information(g) if config.weights == "sesync" else information_gtsam(g)
    graph = to_factor_graph(g, info)
    # The prior holds row 0 where the initialization puts it: the identity, except for the file's.
    graph.add(_prior(g, _file_pose(g, 0) if init == "file" else None))
    dof = info.shape[1]
    diagonal = not np.any(info * (1 - np.eye(dof)))
    values = initial_values(g, init, graph, diagonal)
    t_init = time.perf_counter() - t0
    seconds = {"init": t_init}
    kept = weights = total_scale = pre = None
    if config.robust:
        t1 = time.perf_counter()
        threshold = 0.5 * chi2.ppf(config.inlier_probability, dof)   # on gtsam's error, 1/2 r^2
        candidates = np.ones(g.num_edges, bool)
        total_scale = 1.0
        gnc_graph = graph
        if config.prefilter and g.dim == 2:
            pre = prefilter(g, info, config, diagonal, _prior(g, _file_pose(g, 0) if init == "file" else None))
            seconds["prefilter"] = time.perf_counter() - t1
        if pre is not None:
            # GNC sees the odometry and the loops that passed, from the reference estimate, with
            # the threshold already at the measured noise (the recalibration below still runs).
            candidates = pre.passed
            values = pre.values
            if pre.noise_scale < config.recalibrate_below:
                total_scale = pre.noise_scale
            gnc_graph = to_factor_graph(g.subset(candidates), info[candidates])
            gnc_graph.add(_prior(g, _file_pose(g, 0) if init == "file" else None))
        rows = np.flatnonzero(candidates)                   # GNC factor n is edge rows[n]
        values, w, total_scale = _robust_gnc(gnc_graph, values, g.odometry[rows], g.num_poses, dof,
                                             threshold, total_scale, config)
        if pre is not None:
            # A loop the gate stopped but the solution agrees with (within GNC's threshold) comes
            # back, and GNC reruns from the weights found: the reference estimate may be off
            # where no consistent pair constrained it.
            stopped = np.flatnonzero(~candidates)
            err = _se2_squared_errors(g, values, stopped, info)
            back = stopped[err <= 2 * threshold * total_scale]
            pre.readmitted = int(len(back))
            if len(back):
                kept_rows = rows[w[:-1] > 0.5]
                candidates = candidates.copy()
                candidates[back] = True
                rows = np.flatnonzero(candidates)
                w = np.append(np.isin(rows, kept_rows) | np.isin(rows, back), True).astype(float)
                gnc_graph = to_factor_graph(g.subset(candidates), info[candidates])
                gnc_graph.add(_prior(g, _file_pose(g, 0) if init == "file" else None))
                values, w, total_scale = _robust_gnc(gnc_graph, values, g.odometry[rows], g.num_poses, dof,
                                                     threshold, total_scale, config, w)
        weights = np.zeros(g.num_edges)
        weights[rows] = w[:-1]
        kept = weights > 0.5
        seconds["gnc"] = time.perf_counter() - t1 - seconds.get("prefilter", 0.0)
        graph = to_factor_graph(g.subset(kept), info[kept])
        graph.add(_prior(g, _file_pose(g, 0) if init == "file" else None))
    t2 = time.perf_counter()
    lm = gtsam.LevenbergMarquardtOptimizer(graph, values, _lm_params(config))
    values = lm.optimize()
    if config.robust:
        # GNC's path through the outliers can end in a local minimum of the kept edges (M3500
        # at 50 %: 25 cm off with every true loop kept); now that they are clean, a chordal
        # start is safe: keep whichever converges lower.
        sub = g.subset(kept)
        lm2 = gtsam.LevenbergMarquardtOptimizer(
            graph, initial_values(sub, "chordal", graph, diagonal), _lm_params(config))
        values2 = lm2.optimize()
        if graph.error(values2) < graph.error(values):
            lm, values = lm2, values2
    seconds["optimize"] = time.perf_counter() - t2
    seconds["total"] = time.perf_counter() - t0
    R, t = from_values(g, values)
    return BatchResult(R, t, values, init, lm.iterations(), lm.error(), seconds, kept, weights, total_scale, pre)


def _robust_gnc(graph, values, odometry: np.ndarray, num_poses: int, dof: int, threshold: float,
                scale: float, config: BatchConfig, weights: np.ndarray | None = None):
    """GNC-TLS on graph (its factors: edges whose odometry flags are given, then the gauge prior)
    with the threshold scaled by `scale`, then rescaled by the kept edges' variance factor while
    it is below config.recalibrate_below. Returns (values, weights per factor, total scale)."""
    inner = _lm_params(config, config.gnc_inner_relative_tol)
    inner.setMaxIterations(config.gnc_inner_max_iterations)
    params = gtsam.GncLMParams(inner)
    params.setLossType(gtsam.GncLossType.TLS)
    params.setLambdaStep(config.gnc_mu_step)
    params.setKnownInliers(np.flatnonzero(odometry).tolist() + [len(odometry)])   # + the gauge prior
    values, w = _gnc(graph, values, params, threshold * scale, weights)
    for _ in range(config.recalibrate_passes):
        # The file's covariances can be far wider than the residuals (intel, w100): then a
        # false loop can bend the graph within every edge's threshold. Tighten the
        # threshold to the measured noise and rerun from the weights found, until it holds.
        step = _noise_scale(graph, values, w, num_poses, dof) / scale
        if step >= config.recalibrate_below:
            break
        scale *= step
        values, w = _gnc(graph, values, params, threshold * scale, w)
    return values, w, scale


def _gnc(graph, values, params, threshold: float, weights: np.ndarray | None = None):
    gnc = gtsam.GncLMOptimizer(graph, values, params)
    gnc.setInlierCostThresholds(float(threshold))
    if weights is not None:
        gnc.setWeights(weights)
    result = gnc.optimize()
    return result, np.asarray(gnc.getWeights(), float)


def _noise_scale(graph, values, weights: np.ndarray, num_poses: int, dof: int) -> float:
    """The a-posteriori variance factor of the kept edges: sum r^2 / redundancy.

    Unbiased for the edges it sums (a median would not be: odometry edges off the loops have
    zero residual), and a false loop left in only inflates it, i.e. loosens the threshold."""
    kept = np.flatnonzero(weights[:-1] > 0.5)            # the last factor is the gauge prior
    r2 = sum(2 * graph.at(int(n)).error(values) for n in kept)
    redundancy = dof * (len(kept) - num_poses + 1)
    return float(r2 / redundancy) if redundancy > 0 else 1.0


def aligned_errors(reference: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    """Per-pose position error after the rigid (no scale) alignment of estimate onto reference."""
    a, b = np.asarray(estimate, float), np.asarray(reference, float)
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    s = np.eye(a.shape[1])
    s[-1, -1] = np.sign(np.linalg.det(u @ vt))
    R = (u @ s @ vt).T                       # Kabsch: R (a - ca) ~ b - cb
    return np.linalg.norm((a - ca) @ R.T - (b - cb), axis=1)


def ate_rmse(reference: np.ndarray, estimate: np.ndarray) -> float:
    """Absolute trajectory error: RMS of aligned_errors."""
    return float(np.sqrt(np.mean(aligned_errors(reference, estimate) ** 2)))
