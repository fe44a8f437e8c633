"""Loop-closure candidates from the current graph estimate."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from frontends.se2 import between, compose, inverse


class LoopSearchConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    min_separation: int = Field(40, ge=1, description="keyframes back before a match counts as a loop")
    radius: float = Field(3.0, gt=0, description="m, plus the drift allowance below")
    drift_per_metre: float = Field(0.03, ge=0, description="allowed drift per metre travelled since the candidate")
    max_radius: float = Field(8.0, gt=0)
    max_candidates: int = Field(2, ge=1)
    spacing: int = Field(10, ge=1, description="candidates at least this many keyframes apart")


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


class ConsistencyConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    small_xy: float = Field(0.15, gt=0, description="a loop moving the graph less than this (m) is accepted alone")
    small_theta: float = Field(0.05, gt=0, description="... and less than this (rad)")
    pair_xy: float = Field(0.10, gt=0, description="two loops agreeing within this (m) confirm each other")
    pair_theta: float = Field(0.035, gt=0)
    window: int = Field(12, ge=1, description="keyframes a large loop waits for confirmation")


class LoopConsistency:
    """Pairwise consistency for loop closures that would move the graph a lot.

    A verified loop that agrees with the current estimate (a small correction) is
    safe on its own. One that would bend the graph by more is held until another
    loop, found from a nearby keyframe, tells the same story: the two loops and
    the graph's local chains around both ends must form a closed cycle. Wrong
    matches (a look-alike corridor) rarely agree with each other.
    """

    def __init__(self, config: ConsistencyConfig | None = None):
        self.config = config or ConsistencyConfig()
        self.pending: list[tuple[int, object]] = []   # (keyframe row at which it was found, factor)
        self.expired = 0

    def offer(self, factor, poses: np.ndarray, current_row: int) -> list:
        """Factors safe to add now (this one, and any pending one it confirms)."""
        cfg = self.config
        j, k = factor.from_key, factor.to_key
        alive = [(r, f) for r, f in self.pending if current_row - r <= cfg.window]
        self.expired += len(self.pending) - len(alive)
        self.pending = alive
        correction = between(between(poses[j], poses[k]), factor.delta)
        if np.hypot(correction[0], correction[1]) < cfg.small_xy and abs(correction[2]) < cfg.small_theta:
            return [factor]
        confirmed = []
        for r, other in self.pending:
            j2, k2 = other.from_key, other.to_key
            # j -> k (loop) -> k2 (recent chain) -> j2 (other loop, reversed) vs j -> j2 (old chain).
            via_loops = compose(compose(factor.delta, between(poses[k], poses[k2])),
                                inverse(other.delta))
            err = between(between(poses[j], poses[j2]), via_loops)
            if np.hypot(err[0], err[1]) < cfg.pair_xy and abs(err[2]) < cfg.pair_theta:
                confirmed.append(other)
        if confirmed:
            ids = {id(f) for f in confirmed}
            self.pending = [(r, f) for r, f in self.pending if id(f) not in ids]
            return confirmed + [factor]
        self.pending.append((current_row, factor))
        return []
