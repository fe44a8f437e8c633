"""Loop-closure candidates from the current graph estimate."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from proto.se2 import between, compose, inverse


class LoopSearchConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    min_separation: int = Field(40, ge=1, description="keyframes back before a match counts as a loop")
    radius: float = Field(3.0, gt=0, description="m, plus the drift allowance below")
    drift_per_metre: float = Field(0.03, ge=0, description="allowed drift per metre travelled since the candidate")
    max_radius: float = Field(8.0, gt=0)
    max_candidates: int = Field(2, ge=1)
    spacing: int = Field(10, ge=1, description="candidates at least this many keyframes apart")
    # Beside the radius: candidates the graph's own uncertainty allows. The relative pose
    # of an older keyframe j seen from the current k has a covariance (iSAM2's joint
    # marginal); j is a candidate when k's position relative to j could be within
    # ``overlap`` of j's at the Mahalanobis gate.
    gate: bool = True
    gate_chi2: float = Field(13.8, gt=0, description="chi2 gate, 2 dof (13.8: 99.9 %)")
    overlap: float = Field(2.0, gt=0, description="m apart two keyframes still see the same place")
    gate_radius: float = Field(15.0, gt=0, description="m: older keyframes beyond are not considered")
    gated_candidates: int = Field(2, ge=0, description="nearest keyframes outside the radius that are gated")
    # A global search: after ``global_after`` m without an accepted loop, or when the gate
    # is wider than the verifier's window, the best gated candidate is verified by a
    # branch-and-bound search over a window as wide as the gate (within these bounds).
    # With place recognition on, the blind global search (the nearest gated candidate, whatever
    # its view, searched over the whole fixed window) is off: place hypotheses say where to
    # search. Full logs before place recognition: Intel 53 global searches, FR079 6, none accepted.
    global_search: bool = Field(True, description="the global search after global_after m (only without place)")
    global_after: float = Field(20.0, gt=0, description="m travelled without an accepted loop")
    global_every: int = Field(10, ge=1, description="keyframes between global searches")
    global_window_xy: float = Field(4.0, gt=0)
    global_window_theta: float = Field(np.radians(45.0), gt=0)
    local_window_xy: float = Field(1.0, gt=0, description="what the verifier's default search covers (m)")
    local_window_theta: float = Field(np.radians(20.0), gt=0)
    # Place recognition (the pipeline's descriptors): older keyframes anywhere in the map
    # whose place looks like the new one's, each with a heading hypothesis. One the graph
    # already puts near the new keyframe is left to the candidates above; one it does not is
    # verified by a search around the place's hypothesis (the query within place_window_xy
    # of the older keyframe, at the hypothesis' heading) when the joint marginal of the two
    # keyframes allows it (place_chi2, 3 dof), and, with place_beyond_gate, also when the
    # marginal excludes it (a drift its covariances do not know of): such a loop is taken
    # only with another agreeing loop from a keyframe at least place_confirm_path m away.
    place: bool = True
    place_verify: int = Field(1, ge=0, description="place hypotheses verified per keyframe")
    place_window_xy: float = Field(2.0, gt=0, description="m from an alike keyframe the query may be")
    place_chi2: float = Field(16.3, gt=0, description="chi2 gate, 3 dof (16.3: 99.9 %)")
    place_beyond_gate: bool = True
    # Place recognition is asked only when lost: after this many metres without an accepted
    # loop (a graph that keeps closing loops where it is agrees with itself, and its gate is
    # tight: hypotheses against it are look-alikes, and cost a verification each).
    place_after: float = Field(5.0, ge=0, description="m travelled without an accepted loop")
    place_confirm_path: float = Field(1.0, ge=0, description="m of path between two loops confirming each other")
    place_sequence: int = Field(3, ge=1, description="keyframes back a hypothesis beyond the gate must be agreed with")
    place_strict_similarity: float = Field(0.9, ge=0, le=1, description="descriptor similarity a hypothesis beyond the gate needs")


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


def gate_distance(rel, cov) -> float:
    """Squared Mahalanobis distance of k's position relative to j from j's (rel: pose of
    k in j's frame; cov: its covariance in k's tangent)."""
    c, s = np.cos(rel[2]), np.sin(rel[2])
    R = np.array([[c, -s], [s, c]])
    P = R @ np.asarray(cov)[:2, :2] @ R.T + 1e-9 * np.eye(2)
    t = np.asarray(rel[:2], float)
    return float(t @ np.linalg.solve(P, t))


def overlap_gate(rel, cov, overlap: float) -> float:
    """gate_distance to the nearest position that still overlaps j (within ``overlap``)."""
    t = np.asarray(rel[:2], float)
    n = float(np.hypot(*t))
    shrunk = t * max(0.0, 1.0 - overlap / n) if n > 0 else t
    return gate_distance([shrunk[0], shrunk[1], rel[2]], cov)


def search_window(cov, chi2: float) -> tuple[float, float]:
    """Half-widths (m, rad) of the region the gate allows: where a match must be searched."""
    cov = np.asarray(cov)
    xy = float(np.sqrt(chi2 * max(np.linalg.eigvalsh(cov[:2, :2])[-1], 0.0)))
    return xy, float(np.sqrt(chi2 * max(cov[2, 2], 0.0)))


def place_gate(guess, heading: float, heading_window: float, cov, radius: float) -> float:
    """Squared Mahalanobis distance (3 dof) from the graph's guess (pose of k in j's frame;
    ``cov`` its covariance in k's tangent) to the nearest pose a place hypothesis allows: k
    within ``radius`` of j, its heading within ``heading_window`` of ``heading``."""
    g = np.asarray(guess, float)
    t = g[:2]
    n = float(np.hypot(*t))
    shrunk = t * max(0.0, 1.0 - radius / n) if n > 0 else t
    dth = float((g[2] - heading + np.pi) % (2 * np.pi) - np.pi)
    dth = np.sign(dth) * max(0.0, abs(dth) - heading_window)
    c, s = np.cos(g[2]), np.sin(g[2])
    T = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])   # k's tangent -> j's axes
    P = T @ np.asarray(cov, float) @ T.T + 1e-9 * np.eye(3)
    e = np.array([shrunk[0], shrunk[1], dth])
    return float(e @ np.linalg.solve(P, e))


def nearest_rows(poses: np.ndarray, current: int, end: int, radius: float, count: int, spacing: int,
                 exclude=()) -> list[int]:
    """Up to ``count`` rows below ``end`` within ``radius`` of row ``current``, nearest first,
    ``spacing`` apart from each other and from ``exclude``."""
    if end <= 0 or count <= 0:
        return []
    d = np.hypot(*(poses[:end, :2] - poses[current, :2]).T)
    near = np.flatnonzero(d < radius)
    out: list[int] = []
    taken = list(exclude)
    for row in near[np.argsort(d[near], kind="stable")]:
        if all(abs(int(row) - o) >= spacing for o in taken):
            out.append(int(row))
            taken.append(int(row))
            if len(out) == count:
                break
    return out


@dataclass
class LoopBook:
    """What a robot's loop search did (LaserMapping.loop_report) and what it took."""

    verified: int = 0
    gated: int = 0               # candidates the covariance gate added beside the radius
    gated_out: int = 0           # radius candidates the gate said the graph excludes
    global_searches: int = 0
    global_accepted: int = 0
    places: int = 0              # place-recognition hypotheses returned
    place_agreed: int = 0        # ... that the graph's estimate already agreed with
    place_excluded: int = 0      # ... that the joint marginal excluded (not verified)
    place_verified: int = 0      # ... verified around their hypothesis
    place_beyond: int = 0        # ... of those, beyond the marginal's gate
    place_unconfirmed: int = 0   # beyond the gate, not verified: no recent hypothesis agreed
    place_accepted: int = 0      # ... verified (before the consistency check)
    last_loop_path: float = 0.0  # path length at the last accepted loop
    last_global_row: int = -10**9
    neighbour_factors: int = 0   # Lu-Milios factors added
    marginals: list = field(default_factory=list)      # per keyframe: its marginal when inserted (an upper bound)
    queued: list = field(default_factory=list)         # accepted loops waiting for the next batched update
    removed: int = 0             # loop factors the periodic TLS check took out
    neighbour_ms: list = field(default_factory=list)   # per keyframe: neighbour matching
    loop_ms: list = field(default_factory=list)        # per search done: loop search + verification (+ place query)
    place_ms: list = field(default_factory=list)       # per keyframe: place descriptor
    verify_ms: dict = field(default_factory=lambda: {"near": 0.0, "wide": 0.0, "place": 0.0})  # totals by kind
    backend_ms: list = field(default_factory=list)     # per keyframe: iSAM2 updates + estimate
    backend_cpu_ms: list = field(default_factory=list)  # the same in CPU time (a loaded machine's wall clock is not)


class ConsistencyConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    small_xy: float = Field(0.15, gt=0, description="a loop moving the graph less than this (m) is accepted alone")
    small_theta: float = Field(0.05, gt=0, description="... and less than this (rad)")
    pair_xy: float = Field(0.10, gt=0, description="two loops agreeing within this (m) confirm each other")
    pair_theta: float = Field(0.035, gt=0)
    window: int = Field(12, ge=1, description="keyframes a large loop waits for confirmation")
    # A truncated-least-squares step at the current solution, every audit_every keyframes:
    # a loop factor the optimum disagrees with by more than audit_chi2 (its own covariance)
    # is an outlier the Huber kernel only down-weighted, and is taken out.
    audit_every: int = Field(100, ge=0, description="keyframes between checks (0: never)")
    audit_chi2: float = Field(16.3, gt=0, description="chi2 gate, 3 dof (16.3: 99.9 %)")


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

    def offer(self, factor, poses: np.ndarray, current_row: int, path: float = 0.0, separation: float = 0.0) -> list:
        """Factors safe to add now (this one, and any pending one it confirms). ``path``: the
        path length at the new keyframe; ``separation``: this loop (and any it confirms)
        needs its confirming loop from a keyframe at least this far along the path (a loop
        the graph's covariance excluded: two views of one look-alike place agree too)."""
        cfg = self.config
        j, k = factor.from_key, factor.to_key
        alive = [p for p in self.pending if current_row - p[0] <= cfg.window]
        self.expired += len(self.pending) - len(alive)
        self.pending = alive
        correction = between(between(poses[j], poses[k]), factor.delta)
        if separation <= 0 and np.hypot(correction[0], correction[1]) < cfg.small_xy \
                and abs(correction[2]) < cfg.small_theta:
            return [factor]
        confirmed = []
        for r, other, other_path, other_sep in self.pending:
            if abs(path - other_path) < max(separation, other_sep):
                continue
            j2, k2 = other.from_key, other.to_key
            # j -> k (loop) -> k2 (recent chain) -> j2 (other loop, reversed) vs j -> j2 (old chain).
            via_loops = compose(compose(factor.delta, between(poses[k], poses[k2])),
                                inverse(other.delta))
            err = between(between(poses[j], poses[j2]), via_loops)
            if np.hypot(err[0], err[1]) < cfg.pair_xy and abs(err[2]) < cfg.pair_theta:
                confirmed.append(other)
        if confirmed:
            ids = {id(f) for f in confirmed}
            self.pending = [p for p in self.pending if id(p[1]) not in ids]
            return confirmed + [factor]
        self.pending.append((current_row, factor, path, separation))
        return []


def tls_outliers(residuals: np.ndarray, factors: list, chi2: float) -> list:
    """The factors whose residual (rows x, y, theta in their tangent) exceeds the chi2 gate
    under their own covariance: the ones truncated least squares gives zero weight."""
    if not len(factors):
        return []
    cov = np.array([f.covariance for f in factors])
    d2 = np.einsum("ni,ni->n", residuals, np.linalg.solve(cov, residuals[..., None])[..., 0])
    return [f for f, d in zip(factors, d2) if d > chi2]
