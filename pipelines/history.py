"""Recent odometry, for the odometry pose at a scan's stamp and for pose-at-time queries."""

from __future__ import annotations

import bisect
from collections import deque

import numpy as np

from proto.se2 import wrap


class PoseHistory:
    """Bounded time-ordered (stamp, pose[, covariance]) samples with interpolation."""

    def __init__(self, maxlen: int = 20000):
        self.stamps: deque[float] = deque(maxlen=maxlen)
        self.poses: deque[np.ndarray] = deque(maxlen=maxlen)
        self.covs: deque[np.ndarray | None] = deque(maxlen=maxlen)

    def __len__(self) -> int:
        return len(self.stamps)

    def append(self, stamp: float, pose, cov=None) -> None:
        self.stamps.append(float(stamp))
        self.poses.append(np.asarray(pose, float))
        self.covs.append(cov)

    @property
    def latest(self):
        return self.stamps[-1], self.poses[-1], self.covs[-1]

    def at(self, stamp: float):
        """Interpolated (pose, cov) at stamp; None when outside the buffered span."""
        if not self.stamps or stamp < self.stamps[0] or stamp > self.stamps[-1]:
            return None
        i = bisect.bisect_left(self.stamps, stamp)
        if self.stamps[i] == stamp or i == 0:
            return self.poses[i], self.covs[i]
        t0, t1 = self.stamps[i - 1], self.stamps[i]
        a = (stamp - t0) / (t1 - t0) if t1 > t0 else 1.0
        p0, p1 = self.poses[i - 1], self.poses[i]
        pose = p0 + a * (p1 - p0)
        pose[2] = wrap(p0[2] + a * wrap(p1[2] - p0[2]))
        cov = self.covs[i] if a >= 0.5 else self.covs[i - 1]
        return pose, cov
