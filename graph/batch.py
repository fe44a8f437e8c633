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
    # A loop stays an inlier while its whitened squared error is below this chi-square quantile.
    inlier_probability: float = Field(0.99, gt=0, lt=1)
    gnc_max_iterations: int = Field(100, ge=1)
    # LM tolerance inside each GNC step: the weights converge long before the poses do,
    # and the final pass on the kept edges restores full accuracy.
    gnc_inner_relative_tol: float = Field(1e-4, ge=0)


@dataclass
class BatchResult:
    rotations: np.ndarray           # (N, d, d), rows as in the input graph
    translations: np.ndarray        # (N, d)
    values: gtsam.Values
    init: str                       # the initialization that was used
    iterations: int                 # LM iterations of the final pass
    error: float                    # gtsam's error (1/2 sum of squared whitened residuals) at the result
    seconds: dict = field(default_factory=dict)   # init / optimize / gnc / total
    kept: np.ndarray | None = None  # robust mode: per-edge bool, the edges in the final solution
    gnc_weights: np.ndarray | None = None

    def loops_kept(self, g: PoseGraphData) -> np.ndarray:
        """Robust mode: the indices of the loop-closure edges that were kept."""
        return np.flatnonzero(self.kept & ~g.odometry)


def _prior(g: PoseGraphData, values: gtsam.Values):
    # Fixes the gauge only: the optimum can always satisfy it exactly, so its weight is moot.
    k = int(g.ids[0])
    if g.dim == 2:
        return gtsam.PriorFactorPose2(k, values.atPose2(k), gtsam.noiseModel.Unit.Create(3))
    return gtsam.PriorFactorPose3(k, values.atPose3(k), gtsam.noiseModel.Unit.Create(6))


def _lm_params(config: BatchConfig, relative_tol: float | None = None) -> gtsam.LevenbergMarquardtParams:
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(config.max_iterations)
    p.setRelativeErrorTol(config.relative_error_tol if relative_tol is None else relative_tol)
    p.setAbsoluteErrorTol(config.absolute_error_tol)
    return p


def chordal_initial(g: PoseGraphData) -> gtsam.Values:
    """Rotations first (linear in 2D: LAGO; chordal relaxation in 3D), then translations.

    Both gtsam routines read only the noise model's diagonal (LAGO rejects full ones), so
    they get the isotropic weights."""
    graph = to_factor_graph(g, isotropic_information(g))
    k = int(g.ids[0])
    if g.dim == 2:
        graph.add(gtsam.PriorFactorPose2(k, gtsam.Pose2(), gtsam.noiseModel.Unit.Create(3)))
        return gtsam.lago.initialize(graph)
    graph.add(gtsam.PriorFactorPose3(k, gtsam.Pose3(), gtsam.noiseModel.Unit.Create(6)))
    return gtsam.InitializePose3.initialize(graph)


def initial_values(g: PoseGraphData, method: str) -> gtsam.Values:
    if method == "chordal":
        return chordal_initial(g)
    if method == "odometry":
        return to_values(g, *odometry_chain(g))
    if method == "file":
        return to_values(g)
    raise ValueError(method)


def solve(g: PoseGraphData, config: BatchConfig | None = None) -> BatchResult:
    config = config or BatchConfig()
    t0 = time.perf_counter()
    init = config.init if config.init != "auto" else ("odometry" if config.robust else "chordal")
    values = initial_values(g, init)
    t_init = time.perf_counter() - t0
    info = isotropic_information(g) if config.weights == "sesync" else information_gtsam(g)
    graph = to_factor_graph(g, info)
    graph.add(_prior(g, values))
    seconds = {"init": t_init}
    kept = weights = None
    if config.robust:
        t1 = time.perf_counter()
        params = gtsam.GncLMParams(_lm_params(config, config.gnc_inner_relative_tol))
        params.setLossType(gtsam.GncLossType.TLS)
        params.setMaxIterations(config.gnc_max_iterations)
        known = np.flatnonzero(g.odometry).tolist() + [g.num_edges]     # + the gauge prior
        params.setKnownInliers(known)
        gnc = gtsam.GncLMOptimizer(graph, values, params)
        gnc.setInlierCostThresholdsAtProbability(config.inlier_probability)
        values = gnc.optimize()
        weights = np.asarray(gnc.getWeights())[: g.num_edges]
        kept = weights > 0.5
        seconds["gnc"] = time.perf_counter() - t1
        graph = to_factor_graph(g.subset(kept), info[kept])
        graph.add(_prior(g, values))
    t2 = time.perf_counter()
    lm = gtsam.LevenbergMarquardtOptimizer(graph, values, _lm_params(config))
    values = lm.optimize()
    seconds["optimize"] = time.perf_counter() - t2
    seconds["total"] = time.perf_counter() - t0
    R, t = from_values(g, values)
    return BatchResult(R, t, values, init, lm.iterations(), graph.error(values), seconds, kept, weights)


def ate_rmse(reference: np.ndarray, estimate: np.ndarray) -> float:
    """RMS position error after the rigid (no scale) alignment of estimate onto reference."""
    a, b = np.asarray(estimate, float), np.asarray(reference, float)
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    s = np.eye(a.shape[1])
    s[-1, -1] = np.sign(np.linalg.det(u @ vt))
    R = (u @ s @ vt).T                       # Kabsch: R (a - ca) ~ b - cb
    return float(np.sqrt(np.mean(np.sum(((a - ca) @ R.T - (b - cb)) ** 2, axis=1))))
