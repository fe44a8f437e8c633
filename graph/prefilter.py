"""The pairwise loop support behind the batch solver's 2D pre-filter (graph/batch.py: prefilter):
loops that agree with a neighbouring loop, their covariances carried along the odometry
chain; SE(2) in numpy, vectorized over edges."""

from __future__ import annotations

from dataclasses import dataclass
import gtsam
import numpy as np
from scipy.stats import chi2

from graph.g2o import from_values
from proto.posegraph import PoseGraphData, odometry_chain, yaw

__all__ = ["PrefilterResult", "pairwise_support"]



def _se2(t: np.ndarray, theta: np.ndarray) -> np.ndarray:
    return np.column_stack([t[:, 0], t[:, 1], theta])


def _compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a * b for (M, 3) arrays of x, y, theta."""
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    return np.column_stack([a[:, 0] + c * b[:, 0] - s * b[:, 1], a[:, 1] + s * b[:, 0] + c * b[:, 1],
                            np.arctan2(np.sin(a[:, 2] + b[:, 2]), np.cos(a[:, 2] + b[:, 2]))])


def _inverse(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    return np.column_stack([-c * a[:, 0] - s * a[:, 1], s * a[:, 0] - c * a[:, 1], -a[:, 2]])


def _adjoint(p: np.ndarray) -> np.ndarray:
    """gtsam's Pose2::AdjointMap: X Exp(d) = Exp(Ad(X) d) X."""
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    A = np.zeros((len(p), 3, 3))
    A[:, 0, 0], A[:, 0, 1], A[:, 1, 0], A[:, 1, 1] = c, -s, s, c
    A[:, 0, 2], A[:, 1, 2], A[:, 2, 2] = p[:, 1], -p[:, 0], 1.0
    return A


def _sandwich(A: np.ndarray, S: np.ndarray) -> np.ndarray:
    return A @ S @ np.swapaxes(A, 1, 2)


def _se2_squared_errors(g: PoseGraphData, values, edges: np.ndarray, info: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis error of each edge at values (gtsam.Values or (N, 3) x, y, theta),
    with the BetweenFactor error (Z^-1 Xi^-1 Xj) taken as (x, y, theta) (first order)."""
    if not isinstance(values, np.ndarray):
        R, t = from_values(g, values)
        values = _se2(t, yaw(R))
    Z = _se2(g.rel_translations[edges], yaw(g.rel_rotations[edges]))
    E = _compose(_inverse(Z), _compose(_inverse(values[g.i[edges]]), values[g.j[edges]]))
    return np.einsum("ma,mab,mb->m", E, info[edges], E)


@dataclass
class PrefilterResult:
    supported: np.ndarray        # per edge: a loop with a consistent neighbouring loop
    passed: np.ndarray           # per edge: odometry, or a loop that goes on to GNC
    values: gtsam.Values         # the reference estimate (odometry + supported loops)
    noise_scale: float           # the reference's variance factor (file covariances x this)
    pairs: int                   # neighbouring loop pairs tested
    consistent_pairs: int
    pair_scale: float            # the pairs' median Mahalanobis distance / chi-square's median
    readmitted: int = 0          # loops the gate turned away that GNC's solution agreed with


def pairwise_support(g: PoseGraphData, info: np.ndarray, window: int = 10,
                     probability: float = 0.999) -> tuple[np.ndarray, int, int, float]:
    """Loops that agree with a neighbouring loop (PCM-style pairwise consistency, local pairs).

    Loops a = (i, j) and b = (k, l) are neighbours when |i - k| <= window and |j - l| <= window.
    Their cycle i -a-> j -odometry-> l -b^-1-> k -odometry-> i is the identity up to noise; its
    error is tested with the first-order covariance of the two loops and the two short
    odometry segments (the segments' world-frame covariances are prefix sums along the
    dead-reckoning chain), scaled by the median over all pairs, since the files' covariances
    are 50-500x too wide. Random false loops have no neighbours, or disagree with them; true
    loops come in runs (intel, M3500, city10000: 95, 90, 98 % of them are supported).

    Returns (per-edge supported mask, pairs tested, consistent pairs, pair scale).
    """
    n = g.num_poses
    supported = np.zeros(g.num_edges, bool)
    R, t = odometry_chain(g, g.odometry)
    D = _se2(t, yaw(R))
    cov = np.linalg.inv(info)
    odo = np.flatnonzero(g.odometry & (g.i != g.j))
    low = np.minimum(g.i[odo], g.j[odo])
    # S[r]: world-frame covariance of the odometry step r -> r+1; P[r] = sum of S over steps < r.
    # An edge's noise (at its head j) moves everything after it by Ad(D_j) delta.
    S = np.zeros((n, 3, 3))
    has = np.zeros(n, bool)
    np.add.at(S, low, _sandwich(_adjoint(D[g.j[odo]]), cov[odo]))
    has[low] = True
    P = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(S[:-1], 0)])
    gaps = np.concatenate([[0], np.cumsum(~has[:-1])])          # missing odometry steps before row r
    L = np.flatnonzero(~g.odometry & (g.i != g.j))
    if len(L) < 2:
        return supported, 0, 0, 1.0
    i, j = g.i[L].copy(), g.j[L].copy()
    Z = _se2(g.rel_translations[L], yaw(g.rel_rotations[L]))
    C = cov[L].copy()
    flip = i > j                                                # orient every loop from the older pose
    C[flip] = _sandwich(_adjoint(Z[flip]), C[flip])             # noise of Z^-1 at its new head
    Z[flip] = _inverse(Z[flip])
    i[flip], j[flip] = j[flip], i[flip]
    # Neighbour candidates from a grid of window x window cells over (i, j).
    key = (i // window) * (n // window + 2) + j // window
    order = np.argsort(key, kind="stable")
    ks = key[order]
    A, B = [], []
    for di in (0, 1):
        for dj in (-1, 0, 1):
            if di == 0 and dj == -1:
                continue
            k2 = key + di * (n // window + 2) + dj
            lo, hi = np.searchsorted(ks, k2, "left"), np.searchsorted(ks, k2, "right")
            cnt = hi - lo
            a = np.repeat(np.arange(len(L)), cnt)
            off = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            A.append(a)
            B.append(order[np.repeat(lo, cnt) + off])
    a, b = np.concatenate(A), np.concatenate(B)
    m = (a != b) & (np.abs(i[a] - i[b]) <= window) & (np.abs(j[a] - j[b]) <= window)
    a, b = a[m], b[m]
    u = np.unique(np.minimum(a, b) * len(L) + np.maximum(a, b))
    a, b = u // len(L), u % len(L)
    ia, ja, ib, jb = i[a], j[a], i[b], j[b]
    same_run = (gaps[np.maximum(ja, jb)] == gaps[np.minimum(ja, jb)]) & \
               (gaps[np.maximum(ia, ib)] == gaps[np.minimum(ia, ib)])
    a, b, ia, ja, ib, jb = a[same_run], b[same_run], ia[same_run], ja[same_run], ib[same_run], jb[same_run]
    if not len(a):
        return supported, 0, 0, 1.0
    # World-frame (left) errors add up to first order: each factor's noise enters through the
    # adjoint of the pose where it acts.
    Pj = _compose(D[ia], Z[a])
    G1 = _compose(Pj, _inverse(D[ja]))                          # odometry ja -> jb, moved to Pj
    Pl = _compose(G1, D[jb])
    Pk = _compose(Pl, _inverse(Z[b]))
    G2 = _compose(Pk, _inverse(D[ib]))                          # odometry ib -> ia, moved to Pk
    E = _compose(_compose(G2, D[ia]), _inverse(D[ia]))
    seg1 = np.where((jb >= ja)[:, None, None], P[jb] - P[ja], P[ja] - P[jb])
    seg2 = np.where((ia >= ib)[:, None, None], P[ia] - P[ib], P[ib] - P[ia])
    cov_e = (_sandwich(_adjoint(Pj), C[a]) + _sandwich(_adjoint(G1), seg1) +
             _sandwich(_adjoint(Pl), C[b]) + _sandwich(_adjoint(G2), seg2))
    d2 = np.einsum("ma,mab,mb->m", E, np.linalg.inv(cov_e), E)
    scale = float(np.median(d2) / chi2.ppf(0.5, 3))
    ok = d2 <= scale * chi2.ppf(probability, 3)
    supported[L[a[ok]]] = True
    supported[L[b[ok]]] = True
    return supported, int(len(a)), int(ok.sum()), scale
