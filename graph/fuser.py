"""The published pose: an EKF at odometry rate, corrected by the graph.

State (x, y, theta) in the map frame. Odometry drives the prediction (filterpy's
predict is linear, so the motion is composed here and only the covariance is
propagated by the filter's F and Q). Graph estimates of scan poses correct it;
a correction whose Mahalanobis distance exceeds the gate is not thrown away:
the pose slides toward it by a bounded step per correction, so a loop closure
moves the published pose over a few scans instead of in one jump.
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from pydantic import BaseModel, ConfigDict, Field

from proto.se2 import between, compose, tangent_to_world, wrap


class FuserConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    gate_chi2: float = Field(11.34, gt=0, description="chi-square(3) at 99 %")
    trans_noise_per_m: float = Field(0.1, gt=0)
    rot_noise_per_rad: float = Field(0.1, gt=0)
    rot_noise_per_m: float = Field(0.02, ge=0)
    floor_sigma: tuple[float, float, float] = (1e-3, 1e-3, 1e-3)
    slide_xy: float = Field(0.05, gt=0, description="largest step of a gated correction (m)")
    slide_theta: float = Field(0.02, gt=0, description="largest step of a gated correction (rad)")


class PoseFuser:
    def __init__(self, config: FuserConfig | None = None):
        self.config = config or FuserConfig()
        self.ekf = ExtendedKalmanFilter(dim_x=3, dim_z=3)
        self.ekf.x = np.zeros(3)
        self.ekf.P = np.diag([1e6, 1e6, 1e2])
        self.initialized = False
        self.stamp: float | None = None
        self.odom: np.ndarray | None = None
        self.softened = 0
        self._since = (0.0, 0.0)   # distance and rotation odometry moved since the last correction

    def state(self) -> tuple:
        """Everything a correction or prediction changes, to put back with ``set_state``."""
        e = self.ekf
        return (e.x.copy(), e.P.copy(), self.initialized, self.stamp, self.odom, self.softened, self._since)

    def set_state(self, state: tuple) -> None:
        x, P, self.initialized, self.stamp, self.odom, self.softened, self._since = state
        self.ekf.x, self.ekf.P = x.copy(), P.copy()

    @property
    def pose(self) -> np.ndarray:
        return self.ekf.x.copy()

    @property
    def covariance(self) -> np.ndarray:
        return self.ekf.P.copy()

    def predict(self, odom_pose, stamp: float) -> None:
        odom_pose = np.asarray(odom_pose, float)
        if self.odom is not None:
            delta = between(self.odom, odom_pose)
            th = float(self.ekf.x[2])
            c, s = np.cos(th), np.sin(th)
            F = np.array([[1, 0, -s * delta[0] - c * delta[1]],
                          [0, 1, c * delta[0] - s * delta[1]],
                          [0, 0, 1]])
            G = tangent_to_world(th)
            cfg = self.config
            d, a = float(np.hypot(delta[0], delta[1])), abs(float(delta[2]))
            # Odometry's error is mostly systematic (a wheel radius, a turn scale): it grows with
            # the motion since the last correction, not with its square root over the messages.
            # Each step adds what makes the total variance (k * motion so far)^2, however
            # finely the motion is sampled (50 Hz odometry between 1.4 s sweeps).
            D, A = self._since
            st2 = cfg.trans_noise_per_m ** 2 * ((D + d) ** 2 - D ** 2)
            sr2 = (cfg.rot_noise_per_rad * (A + a) + cfg.rot_noise_per_m * (D + d)) ** 2 \
                - (cfg.rot_noise_per_rad * A + cfg.rot_noise_per_m * D) ** 2
            self._since = (D + d, A + a)
            Q = G @ np.diag([st2, st2, sr2]) @ G.T + np.diag(np.square(cfg.floor_sigma)) * 1e-2
            self.ekf.F, self.ekf.Q = F, Q
            x_new = compose(self.ekf.x, delta)
            self.ekf.predict()              # P <- F P F^T + Q (x is overwritten below)
            self.ekf.x = x_new
        self.odom, self.stamp = odom_pose, stamp

    def correct(self, pose, cov, odom_at_pose=None) -> bool:
        """Blend a graph pose (taken when odometry read odom_at_pose). False if it was gated."""
        z = np.asarray(pose, float)
        R = np.asarray(cov, float)
        if odom_at_pose is not None and self.odom is not None:
            # Carry the measurement forward to the filter's time along odometry.
            z = compose(z, between(odom_at_pose, self.odom))
        if not self.initialized:
            self.ekf.x = z.copy()
            self.ekf.P = R + np.diag(np.square(self.config.floor_sigma))
            self.initialized = True
            return True
        self._since = (0.0, 0.0)
        y = z - self.ekf.x
        y[2] = wrap(y[2])
        S = self.ekf.P + R
        d2 = float(y @ np.linalg.solve(S, y))
        accepted = d2 <= self.config.gate_chi2
        if not accepted:
            # The graph moved (a loop closed) or the filter is off: slide toward the
            # graph by a bounded step per correction instead of jumping, whatever P is.
            cfg = self.config
            scale = min(1.0, cfg.slide_xy / max(np.hypot(y[0], y[1]), 1e-9),
                        cfg.slide_theta / max(abs(y[2]), 1e-9))
            self.ekf.x = self.ekf.x + scale * y
            self.ekf.x[2] = wrap(self.ekf.x[2])
            self.softened += 1
            return False
        self.ekf.update(z, HJacobian=lambda x: np.eye(3), Hx=lambda x: x, R=R,
                        residual=lambda a, b: np.array([a[0] - b[0], a[1] - b[1], wrap(a[2] - b[2])]))
        self.ekf.x[2] = wrap(self.ekf.x[2])
        return accepted
