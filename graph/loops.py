"""Loop-closure candidates from the current graph estimate."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class LoopSearchConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    min_separation: int = Field(40, ge=1, description="keyframes back before a match counts as a loop")
    radius: float = Field(3.0, gt=0, description="m, plus the drift allowance below")
    drift_per_metre: float = Field(0.03, ge=0, description="allowed drift per metre travelled since the candidate")
    max_radius: float = Field(8.0, gt=0)
    max_candidates: int = Field(2, ge=1)
    spacing: int = Field(10, ge=1, description="candidates at least this many keyframes apart")
    # The verifier's prior: drift of the estimate between two visits (sigma, m and rad).
    drift_sigma_base: float = Field(0.1, gt=0)
    drift_sigma_per_m: float = Field(0.01, ge=0)
    drift_sigma_theta_base: float = Field(0.03, gt=0)
    drift_sigma_theta_per_m: float = Field(0.001, ge=0)


def loop_candidates(poses: np.ndarray, path_length: np.ndarray, current: int,
                    config: LoopSearchConfig) -> list[int]:
    """Rows of older keyframes near row ``current``, nearest first.

    The search radius grows with the path travelled since the candidate (drift
    accumulates with distance), capped so a candidate is still within the
    verifier's search window.
    """
    end = current - config.min_separation
    if end <= 0:
        return []
    d = np.hypot(*(poses[:end, :2] - poses[current, :2]).T)
    travelled = path_length[current] - path_length[:end]
    allowed = np.minimum(config.radius + config.drift_per_metre * travelled, config.max_radius)
    near = np.flatnonzero(d < allowed)
    if not len(near):
        return []
    out: list[int] = []
    for row in near[np.argsort(d[near])]:
        if all(abs(int(row) - o) >= config.spacing for o in out):
            out.append(int(row))
            if len(out) == config.max_candidates:
                break
    return out
