"""The unit of work a frontend hands to the graph: a relative pose with covariance."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np


@dataclass(frozen=True)
class RelativePoseFactor:
    """Pose of ``to_key`` in the frame of ``from_key``; covariance in to_key's tangent."""

    from_key: int
    to_key: int
    delta: np.ndarray        # (x, y, theta)
    covariance: np.ndarray   # 3x3
    kind: Literal["scan", "odometry", "loop"] = "scan"
    robust: bool = False     # loop closures get a robust kernel
    source: str = ""         # which matcher produced it
