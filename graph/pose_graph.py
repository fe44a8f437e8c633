"""A robot's pose graph: keyframes as GTSAM Pose2 nodes, optimized by iSAM2.

Every scan gets a pose: non-keyframe scans are stored as a pose relative to
their keyframe, so the trajectory (one row per scan) follows the optimized
keyframes without adding a graph node per scan.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from frontends.factors import RelativePoseFactor
from frontends.se2 import compose


class GraphConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    # Below this a variable keeps its linearization point. 0.01 left the full Intel
    # graph 3.3 mm / 0.026 deg from its batch optimum, 0.0002 leaves 0.012 mm / 0.0002 deg
    # for 8 % more time per scan (benchmarks/offline_pipeline.py intel --batch-check).
    relinearize_threshold: float = Field(2e-4, gt=0)
    relinearize_skip: int = Field(1, ge=1)
    loop_kernel: str = Field("huber", pattern="^(cauchy|huber)$")
    loop_kernel_width: float = Field(3.0, gt=0, description="in standard deviations")
    prior_sigma: tuple[float, float, float] = (1e-3, 1e-3, 1e-4)
    # extra iSAM2 iterations after a loop closure: one update is a single GN step
    loop_extra_updates: int = Field(2, ge=0)


# Variances a factor may carry: below, a matcher claims more than any laser gives;
# above, the factor says nothing and would only make the linear system indeterminate.
VARIANCE_RANGE = (1e-10, 1e4)


def bounded_covariance(cov) -> np.ndarray:
    """cov made symmetric with eigenvalues in VARIANCE_RANGE (NaN: the top of the range)."""
    cov = np.asarray(cov, float)
    if not np.all(np.isfinite(cov)):
        return np.eye(len(cov)) * VARIANCE_RANGE[1]
    lam, vec = np.linalg.eigh(0.5 * (cov + cov.T))
    return (vec * np.clip(lam, *VARIANCE_RANGE)) @ vec.T


def noise_model(cov: np.ndarray, robust: str | None = None, width: float = 1.0):
    gauss = gtsam.noiseModel.Gaussian.Covariance(bounded_covariance(cov))
    if robust is None:
        return gauss
    kernel = (gtsam.noiseModel.mEstimator.Cauchy if robust == "cauchy"
              else gtsam.noiseModel.mEstimator.Huber)(width)
    return gtsam.noiseModel.Robust.Create(kernel, gauss)


@dataclass
class ScanTable:
    """Per-scan rows: stamp, anchor keyframe and pose relative to it (growable arrays)."""

    stamps: list = field(default_factory=list)
    anchors: list = field(default_factory=list)
    relative: list = field(default_factory=list)

    def append(self, stamp: float, anchor: int, rel) -> None:
        self.stamps.append(stamp)
        self.anchors.append(anchor)
        self.relative.append(np.asarray(rel, float))

    def __len__(self) -> int:
        return len(self.stamps)


class PoseGraph2D:
    def __init__(self, config: GraphConfig | None = None):
        self.config = config or GraphConfig()
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.relinearize_threshold)
        params.relinearizeSkip = self.config.relinearize_skip
        self.isam = gtsam.ISAM2(params)
        self.keys: list[int] = []
        self.stamps: dict[int, float] = {}
        self.scans = ScanTable()
        self.factors: list[RelativePoseFactor] = []
        self._poses = np.zeros((0, 3))      # cached estimate, row i = keys[i]
        self._row: dict[int, int] = {}
        self._stale = False
        self.loop_closures = 0

    def __len__(self) -> int:
        return len(self.keys)

    def add_keyframe(self, key: int, stamp: float, initial, factors: list[RelativePoseFactor] = ()) -> None:
        """Insert a keyframe with an initial guess and the factors that reach it."""
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        values.insert(key, gtsam.Pose2(*initial))
        if not self.keys:
            graph.add(gtsam.PriorFactorPose2(key, gtsam.Pose2(*initial),
                                             noise_model(np.diag(np.square(self.config.prior_sigma)))))
        for f in factors:
            self._add_factor(graph, f)
        self.isam.update(graph, values)
        self._row[key] = len(self.keys)
        self.keys.append(key)
        self.stamps[key] = stamp
        new = self.isam.calculateEstimatePose2(key)
        self._poses = np.vstack([self._poses, [new.x(), new.y(), new.theta()]])
        self._stale = True

    def add_factors(self, factors: list[RelativePoseFactor]) -> None:
        graph = gtsam.NonlinearFactorGraph()
        for f in factors:
            self._add_factor(graph, f)
        self.isam.update(graph, gtsam.Values())
        if any(f.kind == "loop" for f in factors):
            for _ in range(self.config.loop_extra_updates):
                self.isam.update()
        self._refresh()

    def _add_factor(self, graph, f: RelativePoseFactor) -> None:
        robust = self.config.loop_kernel if f.robust else None
        graph.add(gtsam.BetweenFactorPose2(f.from_key, f.to_key, gtsam.Pose2(*f.delta),
                                           noise_model(f.covariance, robust, self.config.loop_kernel_width)))
        self.factors.append(f)
        if f.kind == "loop":
            self.loop_closures += 1

    def _refresh(self) -> None:
        # extractPose2 returns rows in key order, and keys are inserted increasing.
        self._poses = gtsam.utilities.extractPose2(self.isam.calculateEstimate())
        self._stale = False

    def add_scan(self, stamp: float, anchor: int, relative) -> None:
        self.scans.append(stamp, anchor, relative)

    def pose(self, key: int, fresh: bool = False) -> np.ndarray:
        if fresh:
            p = self.isam.calculateEstimatePose2(key)
            return np.array([p.x(), p.y(), p.theta()])
        return self._poses[self._row[key]].copy()

    def poses(self, fresh: bool = True) -> np.ndarray:
        """All keyframe poses, row i for keys[i]."""
        if fresh and self._stale:
            self._refresh()
        return self._poses

    def batch_poses(self) -> np.ndarray:
        """The same graph (every factor iSAM2 holds) optimized in one batch by
        Levenberg-Marquardt from the current estimate: the check that the incremental
        solution is the global one. Rows as in poses()."""
        params = gtsam.LevenbergMarquardtParams()
        params.setRelativeErrorTol(1e-12)
        params.setAbsoluteErrorTol(1e-12)
        params.setMaxIterations(100)
        result = gtsam.LevenbergMarquardtOptimizer(self.isam.getFactorsUnsafe(), self.isam.calculateEstimate(),
                                                   params).optimize()
        return gtsam.utilities.extractPose2(result)

    def marginal_covariance(self, key: int) -> np.ndarray:
        return np.asarray(self.isam.marginalCovariance(key))

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """One pose per scan: its keyframe's optimized pose composed with its offset."""
        if not len(self.scans):
            return np.zeros(0), np.zeros((0, 3))
        poses = self.poses()
        rows = np.fromiter((self._row[a] for a in self.scans.anchors), dtype=np.int64, count=len(self.scans))
        return np.asarray(self.scans.stamps), compose(poses[rows], np.asarray(self.scans.relative))
