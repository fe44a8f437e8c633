"""Batch optimization of a whole pose graph (2D or 3D): initialization, then Levenberg-Marquardt.

Every connected component (a vertex without edges is one) gets a gauge prior on its lowest
id: with one prior for the whole graph, the chordal initializations are singular for the other
components (InitializePose3: IndeterminateSystemException; LAGO: map::at). LAGO's default
spanning tree, the "odometric path" of consecutive keys, breaks on ids with gaps, a missing
odometry edge or a second component: then it runs per component on renumbered keys (see
chordal_initial). So that plain mode does not end above plain gtsam LM from the file's guess,
LM from that guess runs too when it is cheap or the first result is in doubt, and the lower
error wins (BatchConfig.compare_file); an initialization or LM that raises falls back to the
file's guess, then to the odometry chain, and SolveError says why when none converges.

Robust mode runs GNC with the truncated-least-squares loss (Yang et al., RA-L 2020): the
odometry chain (edges between consecutive vertices in id order) is a known inlier and every loop closure gets a weight that
ends at 0 or 1, so the result says which loops were kept. Huber/Cauchy kernels only shrink
a false loop's pull; TLS drops it, which is what a few percent of wrong closures need.

In 2D a pre-filter runs first (prefilter()): loops that agree with a neighbouring loop
(pairwise cycle consistency, PCM-style but only between loops whose ends are a few poses
apart) give a reference estimate and the files' real noise level; loops far off that
reference (prefilter_gate x GNC's threshold) are not handed to GNC. GNC-TLS stays the arbiter
of every loop that remains, supported ones included, and it starts from the reference with
its threshold at the measured noise: on city10000 with as many false loops as true ones this
takes ~10 s instead of many minutes, and on M3500 at 50 % it no longer drops a true loop.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.stats import chi2

from proto.posegraph import PoseGraphData, yaw
from graph.g2o import from_values, information_gtsam, isotropic_information, to_factor_graph, to_values
from proto.posegraph import odometry_chain
from graph.prefilter import PrefilterResult, _se2, _se2_squared_errors, pairwise_support


class BatchConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    # "information": the file's full matrices (maximum likelihood); "sesync": isotropic weights
    # whose cost is SE-Sync's objective to second order, to compare with its published optima.
    weights: str = Field("information", pattern="^(information|sesync)$")
    # auto = chordal without robust mode; the odometry chain with it (a chordal estimate
    # would already average the false loops in).
    init: str = Field("auto", pattern="^(auto|chordal|file|odometry)$")
    max_iterations: int = Field(100, ge=1)
    relative_error_tol: float = Field(1e-6, ge=0)
    absolute_error_tol: float = Field(0.0, ge=0)
    robust: bool = False
    # A loop stays an inlier while its whitened squared error is below this chi-square
    # quantile (times the measured noise scale, see recalibrate_below).
    inlier_probability: float = Field(0.99, gt=0, lt=1)
    # GNC's mu grows by this factor per step (gtsam's default 1.4); fewer steps, faster, coarser.
    gnc_mu_step: float = Field(2.0, gt=1)
    # After a GNC pass, the kept edges' residuals measure how wide the file's covariances are:
    # if their variance factor is below this, GNC reruns with the threshold scaled by it.
    # (intel, M3500, city10000, w100: 0.002-0.02, i.e. their covariances are 50-500x too wide.)
    # 0 disables.
    recalibrate_below: float = Field(0.5, ge=0, le=1)
    recalibrate_passes: int = Field(3, ge=0)
    # LM tolerance inside each GNC step: the weights converge long before the poses do,
    # and the final pass on the kept edges restores full accuracy.
    gnc_inner_relative_tol: float = Field(1e-3, ge=0)
    gnc_inner_max_iterations: int = Field(10, ge=1)
    # Pre-filter before GNC (2D; see prefilter()): loops pairwise consistent with a neighbouring
    # loop build a reference estimate; loops whose squared error there exceeds prefilter_gate
    # times GNC's (calibrated) threshold never reach GNC. GNC still decides every other loop.
    prefilter: bool = True
    # Two loops are neighbours when both their ends lie within this many poses of each other.
    prefilter_window: int = Field(10, ge=1)
    # A pair is consistent when its cycle's Mahalanobis distance (scaled by the pairs' median)
    # is below this chi-square quantile.
    prefilter_pair_probability: float = Field(0.999, gt=0, lt=1)
    # At the reference, unsupported true loops sat at most ~100x GNC's threshold (M3500) and
    # false loops at >= ~90x (city10000 at 50 %): GNC decides that overlap; 1000 leaves the
    # true side a factor 10 and still stops all but a handful of false loops.
    prefilter_gate: float = Field(1000.0, gt=1)
    # Plain mode: LM also runs from the file's own guess (plain gtsam LM's start; the odometry
    # chain when the file has no vertices) and the lower error wins, when "always"; when "auto"
    # (and init "auto") if the graph is small (edges x dof <= compare_dof) or the first solve is
    # suspicious: its LM took compare_iterations or more (a start far from the minimum it found:
    # the shared graphs take 1-12 from chordal), or the file's guess already starts below
    # file_competitive x the first solve's final error (LM descends: it can only end lower).
    # An explicit init, or "never": the file's guess only as a fallback when that init fails.
    compare_file: str = Field("auto", pattern="^(auto|always|never)$")
    compare_dof: int = Field(1000, ge=0)
    compare_iterations: int = Field(25, ge=1)
    file_competitive: float = Field(10.0, ge=0)


@dataclass
class Attempt:
    """One initialization + LM run of solve(), in the order they were tried."""
    init: str
    error: float | None = None          # gtsam's error of the edges after LM; None: it failed
    start_error: float | None = None    # ... at the initialization
    iterations: int = 0
    failure: str = ""                   # why it failed (the exception, condensed)
    seconds: float = 0.0                # initialization + LM
    init_seconds: float = 0.0           # the initialization alone


@dataclass
class BatchResult:
    rotations: np.ndarray           # (N, d, d), rows as in the input graph
    translations: np.ndarray        # (N, d)
    values: gtsam.Values
    init: str                       # plain mode: the initialization whose result won; robust: GNC's start
    iterations: int                 # LM iterations of the final pass
    error: float                    # gtsam's error (1/2 sum of squared whitened residuals) of the edges
    seconds: dict = field(default_factory=dict)   # init / gnc / optimize / total
    kept: np.ndarray | None = None  # robust mode: per-edge bool, the edges in the final solution
    gnc_weights: np.ndarray | None = None
    noise_scale: float | None = None  # robust mode: the factor the GNC threshold was scaled by
    prefilter: PrefilterResult | None = None  # robust mode with the pre-filter
    attempts: list[Attempt] = field(default_factory=list)   # every initialization tried, in order
    winner: int = 0                 # the attempt whose result this is
    components: int = 1             # connected components (each anchored by a prior on its lowest id)

    def loops_kept(self, g: PoseGraphData) -> np.ndarray:
        """Robust mode: the indices of the loop-closure edges that were kept."""
        return np.flatnonzero(self.kept & ~g.odometry)

    def init_summary(self) -> str:
        """The initialization that won, and what else was tried with its error: ``chordal``,
        ``file (chordal: 385.12)``, ``file (chordal failed: IndexError: map::at)``."""
        if not self.attempts:
            return self.init
        rest = [f"{a.init} failed: {a.failure}" if a.error is None else f"{a.init}: {a.error:.6g}"
                for n, a in enumerate(self.attempts) if n != self.winner]
        won = self.attempts[self.winner].init
        return f"{won} ({'; '.join(rest)})" if rest else won


class SolveError(Exception):
    """No initialization led to a finite optimum; the message says what each attempt hit."""


# What gtsam raises from C++: IndeterminateSystemException and ValuesKeyDoesNotExist as
# RuntimeError, std::out_of_range (LAGO's map::at when its spanning tree misses a vertex) as
# IndexError, std::invalid_argument as ValueError; KeyError from from_values (a missing vertex).
_SOLVE_ERRORS = (RuntimeError, IndexError, ValueError, KeyError, ArithmeticError, np.linalg.LinAlgError)


def _why(exc: BaseException) -> str:
    """An exception in one line: gtsam's IndeterminateSystemException runs to a paragraph."""
    text = " ".join(str(exc).split())
    text = text.split(" Thrown when")[0]
    return f"{type(exc).__name__}: {text[:200]}" if text else type(exc).__name__


def components(g: PoseGraphData) -> tuple[int, np.ndarray]:
    """(count, per-row label) of the connected components of the edges; a vertex without
    edges is a component of its own. Labels follow the lowest row of each component."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = g.num_poses
    return connected_components(coo_matrix((np.ones(g.num_edges), (g.i, g.j)), shape=(n, n)), directed=False)


def anchor_rows(g: PoseGraphData) -> np.ndarray:
    """The lowest row (id) of each connected component: where solve() puts a gauge prior.

    One prior for the whole graph leaves every other component free: singular for the
    chordal initializations (IndeterminateSystemException in 3D, map::at in LAGO)."""
    _, labels = components(g)
    return np.sort(np.unique(labels, return_index=True)[1])


def _gauge(g: PoseGraphData, init: str, chain=None) -> tuple[np.ndarray, np.ndarray]:
    """Per-row poses (R, t) where the gauge priors hold the anchors, i.e. where the
    initialization puts them: the file's for "file", the chain's for "odometry"; for "chordal"
    the file's moved so that row 0 is at the identity (row 0's component as before; the other
    components keep their place relative to it as in the file's guess)."""
    if init == "file":
        return g.rotations, g.translations
    if init == "odometry":
        return chain if chain is not None else odometry_chain(g)
    R0, t0 = g.rotations[0], g.translations[0]
    return np.einsum("ba,nbc->nac", R0, g.rotations), (g.translations - t0) @ R0


def _priors(g: PoseGraphData, gauge: tuple[np.ndarray, np.ndarray], rows: np.ndarray | None = None) -> list:
    # They fix the gauge only: the optimum can always satisfy them exactly, so their weight is moot.
    R, t = gauge
    rows = anchor_rows(g) if rows is None else rows
    out = []
    if g.dim == 2:
        unit = gtsam.noiseModel.Unit.Create(3)
        for r in rows.tolist():
            pose = gtsam.Pose2(float(t[r, 0]), float(t[r, 1]), float(np.arctan2(R[r, 1, 0], R[r, 0, 0])))
            out.append(gtsam.PriorFactorPose2(int(g.ids[r]), pose, unit))
    else:
        unit = gtsam.noiseModel.Unit.Create(6)
        for r in rows.tolist():
            out.append(gtsam.PriorFactorPose3(int(g.ids[r]), gtsam.Pose3(gtsam.Rot3(R[r]), t[r]), unit))
    return out


def _anchored(edges: gtsam.NonlinearFactorGraph, priors: list) -> gtsam.NonlinearFactorGraph:
    """A copy of edges (factor n = edge n; the factors are shared) with the priors after them."""
    graph = gtsam.NonlinearFactorGraph(edges)
    for f in priors:
        graph.add(f)
    return graph


def _lm_params(config: BatchConfig, relative_tol: float | None = None) -> gtsam.LevenbergMarquardtParams:
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(config.max_iterations)
    p.setRelativeErrorTol(config.relative_error_tol if relative_tol is None else relative_tol)
    p.setAbsoluteErrorTol(config.absolute_error_tol)
    return p


def _odometric_path_spans(g: PoseGraphData) -> bool:
    """Whether the edges between consecutive ids chain every vertex into one path: what LAGO's
    default spanning tree (its "odometric path") needs, else it fails with map::at."""
    n = g.num_poses
    if n < 2 or g.ids[-1] - g.ids[0] != n - 1:
        return n == 1
    has = np.zeros(n - 1, bool)
    has[np.minimum(g.i, g.j)[g.odometry]] = True
    return bool(has.all())


def chordal_initial(g: PoseGraphData, priors: list | None = None, graph: gtsam.NonlinearFactorGraph | None = None,
                    diagonal: bool = False, information: np.ndarray | None = None) -> gtsam.Values:
    """Rotations first (linear in 2D: LAGO; chordal relaxation in 3D), then translations.

    priors: the gauge priors, one per connected component (default: at the file's poses moved
    so that row 0 is at the identity, see _gauge). graph: the problem's factor graph with those
    priors, reused when it suits; LAGO reads only diagonal noise models and rejects full ones,
    so in 2D it is reused (and `information`, the problem's, gtsam order) only if diagonal.

    LAGO's default spanning tree is its "odometric path", the edges between consecutive keys
    from the one prior's key: with a gap in the ids, a missing odometry edge, a vertex without
    edges or a second component it fails with map::at. That path is used when it spans the
    graph; otherwise LAGO runs per connected component on keys renumbered 0..n-1 by row (the
    odometric path again when consecutive rows are chained, its slower minimum spanning tree
    when not). Raises what gtsam raises (see _SOLVE_ERRORS)."""
    if priors is None:
        priors = _priors(g, _gauge(g, "chordal"))
    if g.dim == 3:
        if graph is None:
            graph = _anchored(to_factor_graph(g, isotropic_information(g)), priors)
        return gtsam.InitializePose3.initialize(graph)
    if len(priors) == 1 and _odometric_path_spans(g):
        if graph is None or not diagonal:
            graph = _anchored(to_factor_graph(g, isotropic_information(g)), priors)
        try:
            return gtsam.lago.initialize(graph, True)
        except IndexError:
            pass
    info = information if diagonal and information is not None else isotropic_information(g)
    return _lago_per_component(g, info, {int(f.keys()[0]): f.prior() for f in priors})


def _lago_per_component(g: PoseGraphData, info: np.ndarray, anchors: dict) -> gtsam.Values:
    """LAGO on each connected component alone, its rows renumbered 0..n-1, the prior on its
    lowest row at anchors[id]; a vertex without edges sits at its anchor pose."""
    count, labels = components(g)
    order = np.argsort(labels, kind="stable")               # rows by component, ascending within
    starts = np.searchsorted(labels[order], np.arange(count + 1))
    edge_order = np.argsort(labels[g.i], kind="stable")
    edge_starts = np.searchsorted(labels[g.i][edge_order], np.arange(count + 1))
    keys, poses = [], []
    unit = gtsam.noiseModel.Unit.Create(3)
    for c in range(count):
        members = order[starts[c]:starts[c + 1]]
        anchor = anchors[int(g.ids[members[0]])]
        if len(members) == 1:
            keys.append(members)
            poses.append(np.array([[anchor.x(), anchor.y(), anchor.theta()]]))
            continue
        e = np.sort(edge_order[edge_starts[c]:edge_starts[c + 1]])     # this component's edges, in order
        local = replace(g, ids=np.arange(len(members)), rotations=g.rotations[members],
                        translations=g.translations[members], has_initial=True, notes=(),
                        i=np.searchsorted(members, g.i[e]), j=np.searchsorted(members, g.j[e]),
                        rel_rotations=g.rel_rotations[e], rel_translations=g.rel_translations[e],
                        information=g.information[e])
        graph = to_factor_graph(local, info[e])
        graph.add(gtsam.PriorFactorPose2(0, anchor, unit))
        values = None
        if _odometric_path_spans(local):
            try:
                values = gtsam.lago.initialize(graph, True)
            except IndexError:
                pass
        if values is None:
            values = gtsam.lago.initialize(graph, False)
        keys.append(members)
        poses.append(gtsam.utilities.extractPose2(values))   # keys 0..n-1 in order
    rows = np.concatenate(keys)
    p = np.concatenate(poses)
    out = gtsam.Values()
    for key, x, y, th in zip(g.ids[rows].tolist(), p[:, 0].tolist(), p[:, 1].tolist(), p[:, 2].tolist()):
        out.insert(key, gtsam.Pose2(x, y, th))
    return out


def initial_values(g: PoseGraphData, method: str, priors: list | None = None,
                   graph: gtsam.NonlinearFactorGraph | None = None, diagonal: bool = False,
                   chain=None, information: np.ndarray | None = None) -> gtsam.Values:
    """priors, graph, diagonal, information: see chordal_initial; the other methods ignore them
    (chain: the odometry chain, if already computed)."""
    if method == "chordal":
        return chordal_initial(g, priors, graph, diagonal, information)
    if method == "odometry":
        return to_values(g, *(chain if chain is not None else odometry_chain(g)))
    if method == "file":
        return to_values(g)
    raise ValueError(method)


def prefilter(g: PoseGraphData, info: np.ndarray, config: BatchConfig, diagonal: bool,
              gauge: tuple[np.ndarray, np.ndarray] | None = None) -> PrefilterResult | None:
    """The loops worth GNC's time: a reference estimate from the odometry and the pairwise
    supported loops (chordal start + LM: those loops are clean), its variance factor as the
    noise scale, then every loop's squared error there against prefilter_gate times GNC's
    scaled threshold. None (no pre-filter) when no loop is supported. gauge: see _gauge
    (default: chordal's); each component of the reference graph gets its own prior."""
    supported, pairs, good, pair_scale = pairwise_support(g, info, config.prefilter_window,
                                                          config.prefilter_pair_probability)
    base = g.odometry | supported
    dof = info.shape[1]
    sub = g.subset(base)
    rows = anchor_rows(sub)
    redundancy = dof * (int(base.sum()) - g.num_poses + len(rows))
    if not supported.any() or redundancy <= 0:
        return None
    priors = _priors(sub, gauge if gauge is not None else _gauge(g, "chordal"), rows)
    graph = _anchored(to_factor_graph(sub, info[base]), priors)
    lm = gtsam.LevenbergMarquardtOptimizer(graph, initial_values(sub, "chordal", priors, graph, diagonal,
                                                                 information=info[base]), _lm_params(config))
    values = lm.optimize()
    R, t = from_values(g, values)
    X = _se2(t, yaw(R))
    err = _se2_squared_errors(g, X, np.arange(g.num_edges), info)
    noise = float(err[base].sum() / redundancy)
    gate = config.prefilter_gate * chi2.ppf(config.inlier_probability, dof) * min(noise, 1.0)
    passed = g.odometry | supported | (err <= gate)
    return PrefilterResult(supported, passed, values, noise, pairs, good, pair_scale)


def solve(g: PoseGraphData, config: BatchConfig | None = None) -> BatchResult:
    """Optimize g: see BatchConfig. Every connected component gets a gauge prior on its lowest
    id. Plain mode runs LM from config.init (auto: chordal) and, per config.compare_file, from
    the file's guess too, keeping the lower error; an initialization or LM that raises falls
    back to the file's guess, then to the odometry chain. SolveError when none converges."""
    config = config or BatchConfig()
    t0 = time.perf_counter()
    init = config.init if config.init != "auto" else ("odometry" if config.robust else "chordal")
    info = isotropic_information(g) if config.weights == "sesync" else information_gtsam(g)
    dof = info.shape[1]
    diagonal = not np.any(info * (1 - np.eye(dof)))
    if g.num_edges == 0:                                    # nothing to optimize: the file's poses
        none = np.zeros(0, bool)
        return BatchResult(g.rotations, g.translations, to_values(g), "file", 0, 0.0,
                           {"init": 0.0, "optimize": 0.0, "total": time.perf_counter() - t0},
                           none if config.robust else None, np.zeros(0) if config.robust else None,
                           attempts=[Attempt("file", 0.0, 0.0)], components=g.num_poses)
    edges = to_factor_graph(g, info)                        # factor n = edge n, no priors
    rows = anchor_rows(g)
    if config.robust:
        return _solve_robust(g, config, info, dof, diagonal, init, edges, rows, t0)
    return _solve_plain(g, config, info, dof, diagonal, init, edges, rows, t0)


def _attempt(g: PoseGraphData, method: str, config: BatchConfig, edges, info: np.ndarray, rows: np.ndarray,
             diagonal: bool):
    """Initialization `method`, then LM, on edges + the gauge priors: (Attempt, values, (R, t))
    or (failed Attempt, None, None) when gtsam raised or the result is not finite."""
    t = time.perf_counter()
    try:
        chain = odometry_chain(g) if method == "odometry" else None
        priors = _priors(g, _gauge(g, method, chain), rows)
        graph = _anchored(edges, priors)
        start = initial_values(g, method, priors, graph, diagonal, chain, info)
        t_init = time.perf_counter() - t
        lm = gtsam.LevenbergMarquardtOptimizer(graph, start, _lm_params(config))   # a missing key raises
        f0 = lm.error() - sum(f.error(start) for f in priors)
        if not np.isfinite(f0):
            raise ArithmeticError(f"the {method} initialization is not finite")
        values = lm.optimize()
        f = lm.error() - sum(f.error(values) for f in priors)
        if not np.isfinite(f):
            raise ArithmeticError("LM ended at a non-finite error")
        poses = from_values(g, values)                      # every vertex there (else KeyError)
    except _SOLVE_ERRORS as exc:
        return Attempt(method, failure=_why(exc), seconds=time.perf_counter() - t), None, None
    return Attempt(method, float(f), float(f0), lm.iterations(), seconds=time.perf_counter() - t,
                   init_seconds=t_init), values, poses


def _guess_error(g: PoseGraphData, info: np.ndarray) -> float:
    """gtsam's error of the edges at g's own poses (the file's guess), each edge's error pose
    taken to first order (rotation angle-axis, translation as is): in numpy, since to_values +
    error() cost a Values insert per vertex (57 ms on city10000); enough to compare starts."""
    if g.dim == 2:
        X = _se2(g.translations, yaw(g.rotations))
        return 0.5 * float(_se2_squared_errors(g, X, np.arange(g.num_edges), info).sum())
    Ri, Rj, ti, tj = g.rotations[g.i], g.rotations[g.j], g.translations[g.i], g.translations[g.j]
    Rz = g.rel_rotations
    E = np.swapaxes(Rz, 1, 2) @ np.swapaxes(Ri, 1, 2) @ Rj                  # Z^-1 Xi^-1 Xj, rotation
    dt = np.einsum("mba,mb->ma", Rz, np.einsum("mba,mb->ma", Ri, tj - ti) - g.rel_translations)
    w = 0.5 * np.stack([E[:, 2, 1] - E[:, 1, 2], E[:, 0, 2] - E[:, 2, 0], E[:, 1, 0] - E[:, 0, 1]], -1)
    s = np.linalg.norm(w, axis=1)                                           # sin(angle)
    angle = np.arctan2(s, (np.trace(E, axis1=1, axis2=2) - 1) / 2)
    e = np.concatenate([w * np.where(s > 1e-12, angle / np.maximum(s, 1e-12), 1.0)[:, None], dt], 1)
    return 0.5 * float(np.einsum("ma,mab,mb->", e, info, e))


def _solve_plain(g, config, info, dof, diagonal, init, edges, rows, t0) -> BatchResult:
    attempts, results = [], {}

    def run(method):
        a, values, poses = _attempt(g, method, config, edges, info, rows, diagonal)
        attempts.append(a)
        if values is not None:
            results[method] = (a, values, poses)

    run(init)
    first = attempts[0]
    if first.error is None:                 # fallbacks: the file's guess, then the odometry chain
        for method in ("file", "odometry"):
            if method != init and not results:
                run(method)
    elif init != "file" and (config.compare_file == "always" or
                             config.compare_file == "auto" and config.init == "auto"):
        # The file's guess is plain gtsam LM's start: LM from it too when that is cheap, or when
        # the first result is in doubt (a start below its error can only end lower; a far worse
        # start rarely does, and costs many LM iterations).
        compare = (config.compare_file == "always" or g.num_edges * dof <= config.compare_dof
                   or first.iterations >= min(config.compare_iterations, config.max_iterations))
        if not compare:
            compare = _guess_error(g, info) < config.file_competitive * first.error
        if compare:
            run("file")
    if not results:
        raise SolveError("no initialization converged (" +
                         "; ".join(f"{a.init}: {a.failure}" for a in attempts) + ")")
    a, values, (R, t) = min(results.values(), key=lambda r: r[0].error)     # ties: the first tried
    seconds = {"init": first.init_seconds, "optimize": first.seconds - first.init_seconds,
               "others": sum(x.seconds for x in attempts[1:]), "total": time.perf_counter() - t0}
    return BatchResult(R, t, values, a.init, a.iterations, a.error, seconds, attempts=attempts,
                       winner=attempts.index(a), components=len(rows))


def _solve_robust(g, config, info, dof, diagonal, init, edges, rows, t0) -> BatchResult:
    attempts = []
    chain = odometry_chain(g) if init == "odometry" else None
    gauge = _gauge(g, init, chain)
    try:
        priors = _priors(g, gauge, rows)
        graph = _anchored(edges, priors)
        values = initial_values(g, init, priors, graph, diagonal, chain, info)
    except _SOLVE_ERRORS as exc:
        if init == "odometry":
            raise SolveError(f"robust mode: the odometry initialization failed ({_why(exc)})") from None
        attempts.append(Attempt(init, failure=_why(exc)))
        init = "odometry"                                   # robust mode's own default
        chain = odometry_chain(g)
        gauge = chain
        priors = _priors(g, gauge, rows)
        graph = _anchored(edges, priors)
        values = initial_values(g, init, priors, graph, diagonal, chain, info)
    seconds = {"init": time.perf_counter() - t0}
    t1 = time.perf_counter()
    try:
        values, w, rows_gnc, total_scale, pre = _robust_stage(g, config, info, dof, diagonal, gauge, edges, priors,
                                                              values, config.prefilter and g.dim == 2, seconds)
    except _SOLVE_ERRORS as exc:
        if not (config.prefilter and g.dim == 2):
            raise SolveError(f"robust mode: GNC failed ({_why(exc)})") from None
        attempts.append(Attempt("prefilter", failure=_why(exc)))
        try:
            values, w, rows_gnc, total_scale, pre = _robust_stage(
                g, config, info, dof, diagonal, gauge, edges, priors,
                initial_values(g, init, priors, graph, diagonal, chain, info), False, seconds)
        except _SOLVE_ERRORS as exc2:
            raise SolveError(f"robust mode: GNC failed ({_why(exc2)})") from None
    weights = np.zeros(g.num_edges)
    weights[rows_gnc] = w[:len(rows_gnc)]
    kept = weights > 0.5
    seconds["gnc"] = time.perf_counter() - t1 - seconds.get("prefilter", 0.0)
    sub = g.subset(kept)
    sub_priors = _priors(sub, gauge)
    graph = _anchored(to_factor_graph(sub, info[kept]), sub_priors)
    t2 = time.perf_counter()
    best, iterations = values, 0
    try:
        lm = gtsam.LevenbergMarquardtOptimizer(graph, values, _lm_params(config))
        best, iterations = lm.optimize(), lm.iterations()
    except _SOLVE_ERRORS as exc:                            # GNC's own estimate stands
        attempts.append(Attempt("final LM", failure=_why(exc)))
    error = _edges_error(graph, len(sub_priors), best)
    attempts.append(Attempt(f"{init} + GNC", error, iterations=iterations))
    winner = len(attempts) - 1
    # GNC's path through the outliers can end in a local minimum of the kept edges (M3500
    # at 50 %: 25 cm off with every true loop kept); now that they are clean, a chordal
    # start is safe: keep whichever converges lower.
    try:
        start = initial_values(sub, "chordal", sub_priors, graph, diagonal, information=info[kept])
        lm2 = gtsam.LevenbergMarquardtOptimizer(graph, start, _lm_params(config))
        values2 = lm2.optimize()
        error2 = _edges_error(graph, len(sub_priors), values2)
        attempts.append(Attempt("chordal on the kept edges", error2, iterations=lm2.iterations()))
        if error2 < error:
            best, iterations, error, winner = values2, lm2.iterations(), error2, len(attempts) - 1
    except _SOLVE_ERRORS as exc:
        attempts.append(Attempt("chordal on the kept edges", failure=_why(exc)))
    seconds["optimize"] = time.perf_counter() - t2
    seconds["total"] = time.perf_counter() - t0
    R, t = from_values(g, best)
    return BatchResult(R, t, best, init, iterations, float(error), seconds, kept, weights, total_scale, pre,
                       attempts=attempts, winner=winner, components=len(rows))


def _edges_error(graph, n_priors: int, values) -> float:
    """graph's error without its last n_priors factors (the gauge priors)."""
    n = graph.size()
    return float(graph.error(values) - sum(graph.at(k).error(values) for k in range(n - n_priors, n)))


def _robust_stage(g, config, info, dof, diagonal, gauge, edges, priors, values, use_prefilter: bool, seconds: dict):
    """Pre-filter (if use_prefilter), GNC-TLS and the re-admission pass: (values, GNC weights
    per factor, rows of g the GNC factors are, total noise scale, PrefilterResult or None)."""
    t1 = time.perf_counter()
    threshold = 0.5 * chi2.ppf(config.inlier_probability, dof)   # on gtsam's error, 1/2 r^2
    candidates = np.ones(g.num_edges, bool)
    total_scale = 1.0
    gnc_graph, n_priors = _anchored(edges, priors), len(priors)
    pre = prefilter(g, info, config, diagonal, gauge) if use_prefilter else None
    if use_prefilter:
        seconds["prefilter"] = time.perf_counter() - t1
    if pre is not None:
        # GNC sees the odometry and the loops that passed, from the reference estimate, with
        # the threshold already at the measured noise (the recalibration below still runs).
        candidates = pre.passed
        values = pre.values
        if pre.noise_scale < config.recalibrate_below:
            total_scale = pre.noise_scale
        sub = g.subset(candidates)
        sub_priors = _priors(sub, gauge)
        gnc_graph, n_priors = _anchored(to_factor_graph(sub, info[candidates]), sub_priors), len(sub_priors)
    rows = np.flatnonzero(candidates)                   # GNC factor n is edge rows[n]
    values, w, total_scale = _robust_gnc(gnc_graph, values, g.odometry[rows], g.num_poses, dof,
                                         threshold, total_scale, config, n_priors=n_priors)
    if pre is not None:
        # A loop the gate stopped but the solution agrees with (within GNC's threshold) comes
        # back, and GNC reruns from the weights found: the reference estimate may be off
        # where no consistent pair constrained it.
        stopped = np.flatnonzero(~candidates)
        err = _se2_squared_errors(g, values, stopped, info)
        back = stopped[err <= 2 * threshold * total_scale]
        pre.readmitted = int(len(back))
        if len(back):
            kept_rows = rows[w[:len(rows)] > 0.5]
            candidates = candidates.copy()
            candidates[back] = True
            rows = np.flatnonzero(candidates)
            sub = g.subset(candidates)
            sub_priors = _priors(sub, gauge)
            w = np.concatenate([np.isin(rows, kept_rows) | np.isin(rows, back), np.ones(len(sub_priors))]).astype(float)
            gnc_graph = _anchored(to_factor_graph(sub, info[candidates]), sub_priors)
            values, w, total_scale = _robust_gnc(gnc_graph, values, g.odometry[rows], g.num_poses, dof,
                                                 threshold, total_scale, config, w, n_priors=len(sub_priors))
    return values, w, rows, total_scale, pre


def _robust_gnc(graph, values, odometry: np.ndarray, num_poses: int, dof: int, threshold: float,
                scale: float, config: BatchConfig, weights: np.ndarray | None = None, n_priors: int = 1):
    """GNC-TLS on graph (its factors: edges whose odometry flags are given, then n_priors gauge
    priors) with the threshold scaled by `scale`, then rescaled by the kept edges' variance
    factor while it is below config.recalibrate_below. Returns (values, weights per factor,
    total scale)."""
    inner = _lm_params(config, config.gnc_inner_relative_tol)
    inner.setMaxIterations(config.gnc_inner_max_iterations)
    params = gtsam.GncLMParams(inner)
    params.setLossType(gtsam.GncLossType.TLS)
    params.setLambdaStep(config.gnc_mu_step)
    m = len(odometry)
    params.setKnownInliers(np.flatnonzero(odometry).tolist() + list(range(m, m + n_priors)))   # + the priors
    values, w = _gnc(graph, values, params, threshold * scale, weights)
    for _ in range(config.recalibrate_passes):
        # The file's covariances can be far wider than the residuals (intel, w100): then a
        # false loop can bend the graph within every edge's threshold. Tighten the
        # threshold to the measured noise and rerun from the weights found, until it holds.
        step = _noise_scale(graph, values, w, num_poses, dof, m, n_priors) / scale
        if step >= config.recalibrate_below:
            break
        scale *= step
        values, w = _gnc(graph, values, params, threshold * scale, w)
    return values, w, scale


def _gnc(graph, values, params, threshold: float, weights: np.ndarray | None = None):
    gnc = gtsam.GncLMOptimizer(graph, values, params)
    gnc.setInlierCostThresholds(float(threshold))
    if weights is not None:
        gnc.setWeights(weights)
    result = gnc.optimize()
    return result, np.asarray(gnc.getWeights(), float)


def _noise_scale(graph, values, weights: np.ndarray, num_poses: int, dof: int, num_edges: int,
                 n_priors: int = 1) -> float:
    """The a-posteriori variance factor of the kept edges: sum r^2 / redundancy.

    Unbiased for the edges it sums (a median would not be: odometry edges off the loops have
    zero residual), and a false loop left in only inflates it, i.e. loosens the threshold."""
    kept = np.flatnonzero(weights[:num_edges] > 0.5)     # after the edges: the gauge priors
    r2 = sum(2 * graph.at(int(n)).error(values) for n in kept)
    redundancy = dof * (len(kept) - num_poses + n_priors)
    return float(r2 / redundancy) if redundancy > 0 else 1.0


def aligned_errors(reference: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    """Per-pose position error after the rigid (no scale) alignment of estimate onto reference."""
    a, b = np.asarray(estimate, float), np.asarray(reference, float)
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    s = np.eye(a.shape[1])
    s[-1, -1] = np.sign(np.linalg.det(u @ vt))
    R = (u @ s @ vt).T                       # Kabsch: R (a - ca) ~ b - cb
    return np.linalg.norm((a - ca) @ R.T - (b - cb), axis=1)


def ate_rmse(reference: np.ndarray, estimate: np.ndarray) -> float:
    """Absolute trajectory error: RMS of aligned_errors."""
    return float(np.sqrt(np.mean(aligned_errors(reference, estimate) ** 2)))
