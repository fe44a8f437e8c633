"""Drive a pipeline with a recorded log, transport-free (the offline benchmarks and tests):
the same pipeline code the service runs, without zenoh."""

from __future__ import annotations

from typing import Iterator

import numpy as np

from formats.carmen import OdomRecord, ScanRecord
from frontends.scan2d import ranges_to_points

__all__ = ["feed"]


def feed(pipe, records, until: float | None = None) -> Iterator[tuple[ScanRecord, np.ndarray, object]]:
    """Drive a pipeline (LaserMapping, LaserLocalization) with log records, transport-free:
    odometry as it comes, each scan as points; yields (record, points, outcome) per scan.
    ``until``: stop at the first record after this stamp."""
    max_range = pipe.config.laser.max_range
    for r in records:
        if until is not None and r.stamp > until:
            return
        if isinstance(r, OdomRecord):
            pipe.add_odometry(r.stamp, (r.x, r.y, r.theta))
            continue
        pts = ranges_to_points(r.ranges, r.angle_min, r.angle_increment, 0.0, r.range_max, r.mount, max_range)
        yield r, pts, pipe.add_scan(r.stamp, pts, r.odom)