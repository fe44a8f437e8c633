"""A fixed-lag pose graph for localizing on a frozen map: the last N keyframes only.

Nodes are the robot's recent keyframes, chained by the frontend's relative-pose
factors; map matches are unary factors (the map is frozen, so a match is a
measurement of the node's map pose). When the window is full the oldest node is
marginalized: on a chain, its unary factors fused into one Gaussian, carried
along its factor to the next node, are exactly what the linearized problem keeps
of it. So the graph and the work per keyframe stay bounded however long the
robot drives.
"""

from __future__ import annotations

from collections import deque

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from proto.se2 import adjoint, compose, tangent_error, wrap

from graph.pose_graph import bounded_covariance, noise_model


class WindowConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    size: int = Field(20, ge=2, description="keyframes kept")
    map_kernel_width: float = Field(3.0, gt=0, description="Huber width of map-match factors (sigmas)")
    max_iterations: int = Field(10, ge=1)


class SlidingWindow2D:
    def __init__(self, config: WindowConfig | None = None):
        self.config = config or WindowConfig()
        self.keys: deque[int] = deque()
        self.poses: dict[int, np.ndarray] = {}
        self.unary: dict[int, list[tuple[np.ndarray, np.ndarray, bool]]] = {}  # (pose, cov, robust)
        self.chain: dict[int, tuple[np.ndarray, np.ndarray]] = {}              # to_key -> (delta, cov)
        self._marginal: np.ndarray | None = None
        self.marginalized = 0

    def __len__(self) -> int:
        return len(self.keys)

    def reset(self, key: int, pose, covariance) -> None:
        """Start over at one node with a known pose (initial fix, relocalization)."""
        self.keys.clear()
        self.poses.clear()
        self.unary.clear()
        self.chain.clear()
        self.keys.append(key)
        self.poses[key] = np.asarray(pose, float).copy()
        self.unary[key] = [(self.poses[key].copy(), bounded_covariance(covariance), False)]
        self._marginal = bounded_covariance(covariance)

    def add_node(self, key: int, delta, covariance) -> np.ndarray:
        """A new keyframe after the last one; returns its predicted pose."""
        prev = self.keys[-1]
        self.keys.append(key)
        self.chain[key] = (np.asarray(delta, float).copy(), bounded_covariance(covariance))
        self.poses[key] = compose(self.poses[prev], delta)
        self.unary[key] = []
        return self.poses[key].copy()

    def predicted_covariance(self, delta, covariance) -> np.ndarray:
        """Covariance of a node about to be added after the last one (its tangent)."""
        Ainv = np.linalg.inv(adjoint(delta))
        return Ainv @ self.latest_covariance() @ Ainv.T + covariance

    def add_map_match(self, key: int, pose, covariance, robust: bool = True) -> None:
        self.unary[key].append((np.asarray(pose, float).copy(), bounded_covariance(covariance), robust))

    def latest_covariance(self) -> np.ndarray:
        return self._marginal.copy()

    def solve(self) -> None:
        """Optimize the window, then marginalize what no longer fits in it."""
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        w = self.config.map_kernel_width
        for k in self.keys:
            values.insert(k, gtsam.Pose2(*self.poses[k]))
            for pose, cov, robust in self.unary[k]:
                graph.add(gtsam.PriorFactorPose2(k, gtsam.Pose2(*pose), noise_model(cov, "huber" if robust else None, w)))
            if k in self.chain:
                delta, cov = self.chain[k]
                prev = self.keys[self.keys.index(k) - 1]
                graph.add(gtsam.BetweenFactorPose2(prev, k, gtsam.Pose2(*delta), noise_model(cov)))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.config.max_iterations)
        params.setRelativeErrorTol(1e-6)
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        for k in self.keys:
            p = result.atPose2(k)
            self.poses[k] = np.array([p.x(), p.y(), p.theta()])
        try:
            self._marginal = np.asarray(gtsam.Marginals(graph, result).marginalCovariance(self.keys[-1]))
        except RuntimeError:  # indeterminate: keep the previous estimate of it
            pass
        while len(self.keys) > self.config.size:
            self._marginalize_oldest()

    def _marginalize_oldest(self) -> None:
        old = self.keys.popleft()
        nxt = self.keys[0]
        x = self.poses.pop(old)
        # The oldest node's own evidence (its unary factors), fused at its current estimate.
        info = np.zeros((3, 3))
        vec = np.zeros(3)
        for pose, cov, _ in self.unary.pop(old):
            Li = np.linalg.inv(cov)
            info += Li
            vec += Li @ -tangent_error(x, pose)  # from x toward the measurement, in x's tangent
        cov0 = np.linalg.inv(info)
        step = cov0 @ vec
        c, s = np.cos(x[2]), np.sin(x[2])
        mean0 = np.array([x[0] + c * step[0] - s * step[1], x[1] + s * step[0] + c * step[1], wrap(x[2] + step[2])])
        delta, cov_d = self.chain.pop(nxt)
        Ainv = np.linalg.inv(adjoint(delta))
        self.unary[nxt].insert(0, (compose(mean0, delta), bounded_covariance(Ainv @ cov0 @ Ainv.T + cov_d), False))
        self.marginalized += 1
