"""Batch optimization of a whole pose graph (2D or 3D): initialization, then Levenberg-Marquardt.

Robust mode runs GNC with the truncated-least-squares loss (Yang et al., RA-L 2020): the
odometry chain (consecutive ids) is a known inlier and every loop closure gets a weight that
ends at 0 or 1, so the result says which loops were kept. Huber/Cauchy kernels only shrink
a false loop's pull; TLS drops it, which is what a few percent of wrong closures need.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.stats import chi2

from graph.g2o import (PoseGraphData, from_values, information_gtsam, isotropic_information, odometry_chain,
                       to_factor_graph, to_values)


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
    kept = weights = total_scale = None
    if config.robust:
        t1 = time.perf_counter()
        inner = _lm_params(config, config.gnc_inner_relative_tol)
        inner.setMaxIterations(config.gnc_inner_max_iterations)
        params = gtsam.GncLMParams(inner)
        params.setLossType(gtsam.GncLossType.TLS)
        params.setLambdaStep(config.gnc_mu_step)
        params.setKnownInliers(np.flatnonzero(g.odometry).tolist() + [g.num_edges])   # + the gauge prior
        threshold = 0.5 * chi2.ppf(config.inlier_probability, dof)   # on gtsam's error, 1/2 r^2
        values, w = _gnc(graph, values, params, threshold)
        total_scale = 1.0
        for _ in range(config.recalibrate_passes):
            # The file's covariances can be far wider than the residuals (intel, w100): then a
            # false loop can bend the graph within every edge's threshold. Tighten the
            # threshold to the measured noise and rerun from the weights found, until it holds.
            scale = _noise_scale(graph, values, w, g.num_poses, dof) / total_scale
            if scale >= config.recalibrate_below:
                break
            total_scale *= scale
            values, w = _gnc(graph, values, params, threshold * total_scale, w)
        weights = w[: g.num_edges]
        kept = weights > 0.5
        seconds["gnc"] = time.perf_counter() - t1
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
    return BatchResult(R, t, values, init, lm.iterations(), graph.error(values), seconds, kept, weights, total_scale)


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
