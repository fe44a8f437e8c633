"""A robot's pose graph: keyframes as GTSAM Pose2 nodes, optimized by iSAM2.

Every scan gets a pose: non-keyframe scans are stored as a pose relative to
their keyframe, so the trajectory (one row per scan) follows the optimized
keyframes without adding a graph node per scan.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from proto.factors import RelativePoseFactor
from proto.se2 import adjoint, between, compose, inverse

log = logging.getLogger("zenloc.graph")


class GraphConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    # Below this a variable keeps its linearization point. 0.01 left the full Intel
    # graph 3.3 mm / 0.026 deg from its batch optimum, 0.0002 leaves 0.012 mm / 0.0002 deg
    # for 8 % more time per scan (benchmarks/offline_pipeline.py intel --batch-check).
    # With loops batched (LaserMapping.loop_batch) the update after each batch relinearizes
    # what the loops moved: the backend's p99 on full Intel is 48-55 ms from 2e-4, 51 ms
    # from 5e-4, 40-44 ms from 1e-3 (benchmarks/bench_backend.py). poses(fresh=True)
    # settles the estimate; from 1e-3 it is then 0.09 mm / 0.0014 deg from the batch
    # optimum on Intel, 1.2 mm / 0.008 deg on FR079 (5e-4: 0.07 mm, 0.44 mm).
    relinearize_threshold: float = Field(1e-3, gt=0)
    relinearize_skip: int = Field(1, ge=1)
    loop_kernel: str = Field("huber", pattern="^(cauchy|huber)$")
    loop_kernel_width: float = Field(3.0, gt=0, description="in standard deviations")
    prior_sigma: tuple[float, float, float] = (1e-3, 1e-3, 1e-4)
    # extra iSAM2 iterations after a loop closure: one update is a single GN step. Loops
    # come nearly every keyframe (batched: LaserMapping's loop_batch), so the next updates
    # iterate anyway: on full Intel 0 leaves the graph 0.3 mm / 0.002 deg from its batch
    # optimum (1: 0.014 mm) and takes the backend's p99 from 69 to 52 ms.
    loop_extra_updates: int = Field(0, ge=0)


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
        #: iSAM2's factorization: Cholesky (fast) until a long chain without loops makes the
        #: information matrix too poorly conditioned for it (gtsam's IndeterminateSystem on
        #: the Freiburg clinic log after 2,471 keyframes: marginal sigmas 0.1 rad, 14 m, 77 m
        #: against 2 mm links); then QR, which works on the square root and holds.
        self.factorization = "CHOLESKY"
        self._empty()

    def _empty(self) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.relinearize_threshold)
        params.relinearizeSkip = self.config.relinearize_skip
        params.setFactorization(self.factorization)
        self.isam = gtsam.ISAM2(params)
        self.keys: list[int] = []
        self.stamps: dict[int, float] = {}
        self.scans = ScanTable()
        self.factors: list[RelativePoseFactor] = []
        self._poses = np.zeros((0, 3))      # cached estimate, row i = keys[i]
        self._row: dict[int, int] = {}
        self._stale = False
        self.loop_closures = 0
        self._index: dict[int, int] = {}   # id(factor) -> iSAM2 factor index (remove_factors)
        self.removed: list[RelativePoseFactor] = []   # factors taken out again (still in self.factors)
        self._removed: set[int] = set()
        self._unsettled = False   # loops added since the estimate last converged (settle)

    def __len__(self) -> int:
        return len(self.keys)

    def add_keyframe(self, key: int, stamp: float, initial, factors: list[RelativePoseFactor] = ()) -> None:
        """Insert a keyframe with an initial guess and the factors that reach it."""
        mark = self.checkpoint()
        try:
            self._add_keyframe(key, stamp, initial, factors)
        except RuntimeError as exc:
            if self.factorization == "QR" or "ndetermina" not in str(exc):
                raise
            # Too poorly conditioned for Cholesky: the same graph, factorized by QR, and again.
            log.warning("pose graph: %s near key %d with Cholesky; rebuilding %d keyframes with QR",
                        type(exc).__name__, key, mark[0])
            self.factorization = "QR"
            self.rollback(mark, force=True)
            self._add_keyframe(key, stamp, initial, factors)

    def _add_keyframe(self, key: int, stamp: float, initial, factors) -> None:
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        values.insert(key, gtsam.Pose2(*initial))
        if not self.keys:
            graph.add(gtsam.PriorFactorPose2(key, gtsam.Pose2(*initial),
                                             noise_model(np.diag(np.square(self.config.prior_sigma)))))
        for f in factors:
            self._add_factor(graph, f)
        self._track(self.isam.update(graph, values), graph.size() - len(factors), factors)
        # Loop factors may come with the keyframe (one update instead of two): they move
        # the graph, so a few more iterations, and every cached pose is refreshed.
        loops = any(f.kind == "loop" for f in factors)
        for _ in range(self.config.loop_extra_updates if loops else 0):
            self.isam.update()
        self._unsettled = self._unsettled or loops or any(f.robust for f in factors)
        self._row[key] = len(self.keys)
        self.keys.append(key)
        self.stamps[key] = stamp
        if loops:
            self._refresh()
            return
        new = self.isam.calculateEstimatePose2(key)
        self._poses = np.vstack([self._poses, [new.x(), new.y(), new.theta()]])
        self._stale = True

    def add_factors(self, factors: list[RelativePoseFactor]) -> None:
        graph = gtsam.NonlinearFactorGraph()
        for f in factors:
            self._add_factor(graph, f)
        self._track(self.isam.update(graph, gtsam.Values()), 0, factors)
        if any(f.kind == "loop" for f in factors):
            for _ in range(self.config.loop_extra_updates):
                self.isam.update()
            self._unsettled = True
        self._refresh()

    def _track(self, result, offset: int, factors) -> None:
        """Remember iSAM2's index of each factor (the graph's first ``offset`` are not ours)."""
        idx = result.getNewFactorsIndices()
        for i, f in enumerate(factors):
            self._index[id(f)] = int(idx[offset + i])

    def remove_factors(self, factors: list[RelativePoseFactor], iterations: int = 2) -> int:
        """Take factors out of the graph (a rejected loop closure); returns how many were.
        ``iterations``: extra iSAM2 updates (the graph may spring back a long way; later
        updates iterate too)."""
        ids = {id(f) for f in factors if id(f) in self._index}
        if not ids:
            return 0
        self.isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [self._index.pop(i) for i in ids])
        for _ in range(iterations):
            self.isam.update()
        gone = [f for f in self.factors if id(f) in ids]
        self.loop_closures -= sum(1 for f in gone if f.kind == "loop")
        # self.factors stays append-only (the durable store journals its tail): the
        # removed ones are listed beside it.
        self.removed.extend(gone)
        self._removed.update(ids)
        self._unsettled = True
        self._refresh()
        return len(ids)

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
        """All keyframe poses, row i for keys[i]. fresh: the converged estimate (after loops,
        the iterations the per-keyframe updates leave to later are run now: reading the
        whole estimate is O(N) anyway, and rarer than keyframes)."""
        if fresh and self._unsettled:
            self.settle()
        if fresh and self._stale:
            self._refresh()
        return self._poses

    def loop_segments(self) -> np.ndarray:
        """(K, 4) [x_from, y_from, x_to, y_to] of every loop factor in the graph (not taken out
        again) at the current estimate: what a viewer draws as loop-closure links."""
        chosen = [f for f in self.factors if f.kind == "loop" and id(f) not in self._removed]
        if not chosen:
            return np.zeros((0, 4))
        poses = self.poses(fresh=True)
        rows = [(self._row.get(f.from_key), self._row.get(f.to_key)) for f in chosen]
        rows = np.array([r for r in rows if r[0] is not None and r[1] is not None], dtype=np.int64).reshape(-1, 2)
        return np.hstack([poses[rows[:, 0], :2], poses[rows[:, 1], :2]])

    def settle(self, max_updates: int = 5, tol: float = 1e-6) -> int:
        """Iterate iSAM2 (updates without new factors) until the estimate moves less than
        ``tol`` (m or rad); returns the updates run."""
        before = gtsam.utilities.extractPose2(self.isam.calculateEstimate()) if self.keys else None
        n = 0
        while before is not None and n < max_updates:
            self.isam.update()
            n += 1
            after = gtsam.utilities.extractPose2(self.isam.calculateEstimate())
            step = np.abs(after - before)
            step[:, 2] = np.abs((step[:, 2] + np.pi) % (2 * np.pi) - np.pi)
            before = after
            if step.max() < tol:
                break
        if before is not None:
            self._poses = before
        self._stale = False
        self._unsettled = False
        return n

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

    def relative_covariance(self, key_j: int, key_k: int) -> np.ndarray:
        """Covariance of the pose of k relative to j (in k's tangent), from iSAM2's joint
        marginal of the two: what the graph knows of where k is seen from j. A few ms on
        a few thousand keyframes (the Bayes tree's shortcuts are cached)."""
        kv = gtsam.KeyVector()
        kv.append(key_j)
        kv.append(key_k)
        joint = np.asarray(self.isam.jointMarginalCovariance(kv).fullMatrix())   # blocks j, k
        rel = between(self._poses[self._row[key_j]], self._poses[self._row[key_k]])
        # xi_rel = -Ad(rel^-1) xi_j + xi_k (right tangents)
        J = np.hstack([-adjoint(inverse(rel)), np.eye(3)])
        cov = J @ joint @ J.T
        return 0.5 * (cov + cov.T)

    def residuals(self, kind: str = "loop") -> tuple[np.ndarray, list[RelativePoseFactor]]:
        """between(measurement, estimate) of every factor of ``kind`` (rows x, y, theta: the
        factor's error in its tangent, to first order) at the current estimate."""
        chosen = [f for f in self.factors if f.kind == kind and id(f) not in self._removed]
        if not chosen:
            return np.zeros((0, 3)), chosen
        if self._stale:
            self._refresh()
        poses = self._poses
        a = poses[[self._row[f.from_key] for f in chosen]]
        b = poses[[self._row[f.to_key] for f in chosen]]
        return between(np.array([f.delta for f in chosen]), between(a, b)), chosen

    def violations(self, kind: str = "loop") -> tuple[np.ndarray, np.ndarray, list[RelativePoseFactor]]:
        """How far the current estimate is from each factor of ``kind``: translation (m)
        and |rotation| (rad)."""
        err, chosen = self.residuals(kind)
        return np.hypot(err[:, 0], err[:, 1]), np.abs(err[:, 2]), chosen

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """One pose per scan: its keyframe's optimized pose composed with its offset."""
        if not len(self.scans):
            return np.zeros(0), np.zeros((0, 3))
        poses = self.poses()
        rows = np.fromiter((self._row[a] for a in self.scans.anchors), dtype=np.int64, count=len(self.scans))
        return np.asarray(self.scans.stamps), compose(poses[rows], np.asarray(self.scans.relative))

    # -- transactions: a failed update leaves the graph as it was --------------------------------
    def checkpoint(self) -> tuple:
        """A mark to roll back to (cheap: the graph's lists only grow between two marks)."""
        return (len(self.keys), len(self.scans), len(self.factors), len(self.removed))

    def rollback(self, mark: tuple, force: bool = False) -> bool:
        """Back to ``mark``: what was added since is forgotten, and iSAM2 is rebuilt from the
        factors it had then (one batch solve from their estimates: iSAM2 cannot take back a
        failed update). False if nothing had changed (``force``: rebuild anyway)."""
        n_keys, n_scans, n_factors, n_removed = mark
        if self.checkpoint() == mark and not force:
            return False
        keys = self.keys[:n_keys]
        stamps = [self.stamps[k] for k in keys]
        poses = np.array(self._poses[:n_keys], float).reshape(-1, 3)
        factors = self.factors[:n_factors]
        gone = {id(f) for f in self.removed[:n_removed]}
        removed = {i for i, f in enumerate(factors) if id(f) in gone}
        scans = ScanTable(self.scans.stamps[:n_scans], self.scans.anchors[:n_scans], self.scans.relative[:n_scans])
        self._empty()
        self.restore(keys, stamps, poses, factors, removed)
        self.scans = scans
        return True

    # -- restoring a stored graph, and the covariances queries report ----------------------------
    def restore(self, keys, stamps, initial: np.ndarray, factors: list[RelativePoseFactor],
                removed: set[int] = frozenset()) -> None:
        """Load a whole stored graph into an empty one: batch LM from ``initial`` (the stored
        estimates), then one iSAM2 update at the optimum, so later keyframes continue
        incrementally from the same solution as before the restart. ``removed``: positions
        in ``factors`` that had been taken out again (listed, not optimized)."""
        if self.keys:
            raise ValueError("restore() needs an empty graph")
        if not len(keys):
            return
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        for k, p in zip(keys, np.asarray(initial, float)):
            values.insert(int(k), gtsam.Pose2(*p))
        graph.add(gtsam.PriorFactorPose2(int(keys[0]), gtsam.Pose2(*initial[0]),
                                         noise_model(np.diag(np.square(self.config.prior_sigma)))))
        kept = []
        for i, f in enumerate(factors):
            if i in removed:
                self.factors.append(f)  # the list stays append-only, aligned with the store
                self.removed.append(f)
                self._removed.add(id(f))
            else:
                self._add_factor(graph, f)
                kept.append(f)
        params = gtsam.LevenbergMarquardtParams()
        params.setRelativeErrorTol(1e-10)
        params.setMaxIterations(100)
        if self.factorization == "QR":
            params.setLinearSolverType("MULTIFRONTAL_QR")
        optimum = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        self._track(self.isam.update(graph, optimum), 1, kept)  # 1: the prior comes first
        self.keys = [int(k) for k in keys]
        self._row = {k: i for i, k in enumerate(self.keys)}
        self.stamps = {int(k): float(t) for k, t in zip(keys, stamps)}
        self._refresh()

    def joint_marginals(self, pairs) -> list[np.ndarray]:
        """6x6 joint covariances of keyframe pairs (tangent of a, then of b), one factorization."""
        m = gtsam.Marginals(self.isam.getFactorsUnsafe(), self.isam.calculateEstimate())
        out = []
        for a, b in pairs:
            if a == b:
                c = np.asarray(m.marginalCovariance(a))
                out.append(np.block([[c, c], [c, c]]))
                continue
            kv = gtsam.KeyVector()
            kv.append(int(a))
            kv.append(int(b))
            j = m.jointMarginalCovariance(kv)
            out.append(np.block([[j.at(a, a), j.at(a, b)], [j.at(b, a), j.at(b, b)]]))
        return out
