"""A pose graph as arrays (vertices, edges, information matrices): what g2o / TORO files hold
(formats/g2o.py reads and writes them), what the batch solver takes (graph/batch.py) and
what a saved map exports. numpy only."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

__all__ = ["PoseGraphData", "rot2", "quat_to_rot", "rot_to_quat", "yaw", "sesync_weights", "odometry_chain"]


@dataclass(frozen=True)
class PoseGraphData:
    """A pose graph as arrays. Row k of the vertex arrays is vertex ids[k]; edges index rows."""

    dim: int                    # 2 or 3
    ids: np.ndarray             # (N,) int64, increasing: the vertex ids (= gtsam keys)
    rotations: np.ndarray       # (N, d, d) initial estimate (odometry chain if the file has none)
    translations: np.ndarray    # (N, d)
    has_initial: bool           # False when the file had no vertices (manhattan, kitti_00)
    i: np.ndarray               # (M,) rows of the edge tails
    j: np.ndarray               # (M,) rows of the edge heads
    rel_rotations: np.ndarray   # (M, d, d) measured T_i^-1 T_j
    rel_translations: np.ndarray  # (M, d)
    information: np.ndarray     # (M, k, k), k = 3 or 6, file order (translation first)
    name: str = ""
    # What the reader had to decide about the file (repeated vertices, vertices no VERTEX line
    # declares, iSAM's EDGE2 convention), one sentence each, for the user to see.
    notes: tuple[str, ...] = ()

    @property
    def num_poses(self) -> int:
        return len(self.ids)

    @property
    def num_edges(self) -> int:
        return len(self.i)

    @property
    def odometry(self) -> np.ndarray:
        """Edges between consecutive vertices (rows: ids in increasing order, so with contiguous
        ids, ids k and k+1): the odometry chain; the rest are loop closures. Rows, not ids, so
        that a file whose ids have gaps (other kinds of vertex removed, e.g. gtsam's
        victoriaPark_reduced_1k.g2o) keeps its chain."""
        return np.abs(self.j - self.i) == 1

    def with_poses(self, rotations: np.ndarray, translations: np.ndarray) -> PoseGraphData:
        return replace(self, rotations=np.asarray(rotations, float), translations=np.asarray(translations, float),
                       has_initial=True)

    def subset(self, mask: np.ndarray) -> PoseGraphData:
        """The same vertices with only the edges where mask is true."""
        m = np.asarray(mask, bool)
        return replace(self, i=self.i[m], j=self.j[m], rel_rotations=self.rel_rotations[m],
                       rel_translations=self.rel_translations[m], information=self.information[m])


# ---------------------------------------------------------------- rotations

def rot2(theta) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """(…, 4) quaternions as qx qy qz qw (g2o order) to rotation matrices; normalizes first."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """(…, 3, 3) rotation matrices to unit quaternions (…, 4) as qw qx qy qz (gtsam's order);
    per matrix from its largest of 1 + trace, 1 + 2 R_kk - trace (Shepperd), so never ill-conditioned."""
    R = np.asarray(R, float)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack([1 + tr, 1 + 2 * m00 - tr, 1 + 2 * m11 - tr, 1 + 2 * m22 - tr], -1)
    k = cand.argmax(-1)
    s = np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], 1e-300))   # = 2 |q_k|
    a, b, c = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    p, q, r = R[..., 1, 0] + R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 2, 1] + R[..., 1, 2]
    rows = [np.stack([s * s, a, b, c], -1),          # k = 0: w largest
            np.stack([a, s * s, p, q], -1),          # k = 1: x largest
            np.stack([b, p, s * s, r], -1),          # k = 2: y
            np.stack([c, q, r, s * s], -1)]          # k = 3: z
    out = np.choose(k[..., None], rows) / (2 * s[..., None])
    return out * np.where(out[..., :1] < 0, -1.0, 1.0)


def yaw(R: np.ndarray) -> np.ndarray:
    return np.arctan2(R[..., 1, 0], R[..., 0, 0])


# ---------------------------------------------------------------- weights and shared helpers

def sesync_weights(g: PoseGraphData) -> tuple[np.ndarray, np.ndarray]:
    """(kappa, tau) per edge, as SE-Sync's read_g2o_file computes them (SESync_utils.cpp).

    From the diagonal *blocks* of the information matrix, each inverted on its own:
    tau = d / trace(inv(I_t)), kappa = I_33 in 2D and 3 / (2 trace(inv(I_R))) in 3D, with I_t,
    I_R the translation and rotation blocks. This is not the marginal covariance
    inv(I)[t, t]: the two differ when I couples translation and rotation (intel: every edge;
    the marginal version gives intel's optimum as 49.02 instead of SE-Sync's 52.35)."""
    d = g.dim
    info = g.information
    tau = d / _trace_of_inverse(info[:, :d, :d])
    if d == 2:
        kappa = info[:, 2, 2].copy()
    else:
        kappa = 3.0 / (2.0 * _trace_of_inverse(info[:, 3:, 3:]))
    return kappa, tau


def _trace_of_inverse(A: np.ndarray) -> np.ndarray:
    """trace(inv(A)) of (M, 2, 2) or (M, 3, 3) symmetric matrices, in closed form: the sum of
    the principal minors of order n-1 over the determinant (as np.linalg.inv would give it)."""
    if A.shape[1] == 2:
        return (A[:, 0, 0] + A[:, 1, 1]) / (A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0])
    a, b, c = A[:, 0, 0], A[:, 1, 1], A[:, 2, 2]
    x, y, z = A[:, 0, 1], A[:, 0, 2], A[:, 1, 2]
    minors = (b * c - z * z) + (a * c - y * y) + (a * b - x * x)
    det = a * (b * c - z * z) - x * (x * c - z * y) + y * (x * z - b * y)
    return minors / det


def _unique_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(first, inverse): a[first] are the distinct rows of a (M, n) and a[first][inverse] == a.

    Sorts one random projection of the rows instead of the rows themselves (np.unique(axis=0)
    is ~50x slower), then checks the grouping exactly; a collision falls back to bytes."""
    a = np.ascontiguousarray(a, float).reshape(len(a), -1)
    h = a @ np.random.default_rng(12345).uniform(1, 2, a.shape[1])
    _, first, inverse = np.unique(h, return_index=True, return_inverse=True)
    if np.array_equal(a[first][inverse], a):
        return first, inverse.ravel()
    seen: dict[bytes, int] = {}
    inverse = np.array([seen.setdefault(row.tobytes(), n) for n, row in enumerate(a)])
    first, inverse = np.unique(inverse, return_inverse=True)
    return first, inverse.ravel()


# ---------------------------------------------------------------- the odometry chain

def odometry_chain(g: PoseGraphData, mask: np.ndarray | None = None,
                   known: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Compose the measurements along a spanning tree from row 0 (at the identity).

    The tree is a minimum spanning tree over the edges in mask (default: all) where odometry
    edges are cheap and loops dear: with an unbroken odometry chain this is dead reckoning,
    and gaps are bridged by as few loop closures as possible. Each connected component starts
    from its lowest row at the identity; vertices that no edge reaches stay at the identity.

    known: per-row mask of poses g already has (the file's vertices): they keep them, and the
    tree grows from them (each is a root), so that every other vertex is composed from the
    nearest known one; only components without a known vertex start at the identity.
    """
    # scipy: the service side has it; a robot program never builds initial guesses
    from scipy.sparse import coo_matrix  # noqa: PLC0415
    from scipy.sparse.csgraph import breadth_first_order, minimum_spanning_tree  # noqa: PLC0415

    mask = np.ones(g.num_edges, bool) if mask is None else np.asarray(mask, bool)
    idx = np.flatnonzero(mask & (g.i != g.j))
    cost = np.where(g.odometry[idx], 1.0, 1e3)
    lo, hi = np.minimum(g.i[idx], g.j[idx]), np.maximum(g.i[idx], g.j[idx])
    order = np.lexsort((cost, hi, lo))                    # per vertex pair, the cheapest edge first
    lo, hi, cost, idx = lo[order], hi[order], cost[order], idx[order]
    first = np.ones(len(idx), bool)
    first[1:] = (lo[1:] != lo[:-1]) | (hi[1:] != hi[:-1])
    lo, hi, cost, idx = lo[first], hi[first], cost[first], idx[first]
    n = g.num_poses
    edge_of = dict(zip(zip(lo.tolist(), hi.tolist()), idx.tolist()))
    d = g.dim
    R = np.broadcast_to(np.eye(d), (n, d, d)).copy()
    t = np.zeros((n, d))
    seeds = np.flatnonzero(known) if known is not None else np.zeros(0, np.int64)
    # Known rows hang from a virtual root n by edges cheaper than any real one.
    rows_, cols_ = np.concatenate([lo, seeds]), np.concatenate([hi, np.full(len(seeds), n)])
    cost = np.concatenate([cost, np.full(len(seeds), 1e-6)])
    tree = minimum_spanning_tree(coo_matrix((cost, (rows_, cols_)), shape=(n + 1, n + 1)).tocsr())
    R[seeds], t[seeds] = g.rotations[seeds], g.translations[seeds]
    seen = np.zeros(n + 1, bool)
    sym = tree + tree.T
    for root in ([n] if len(seeds) else []) + list(range(n)):   # one tree per connected component
        if seen[root]:
            continue
        nodes, pred = breadth_first_order(sym, root, directed=False, return_predecessors=True)
        seen[nodes] = True
        for b in nodes[1:].tolist():
            a = int(pred[b])
            if a == n:                                    # a known row: keeps its pose
                continue
            e = edge_of[(min(a, b), max(a, b))]
            Rm, tm = g.rel_rotations[e], g.rel_translations[e]
            if g.i[e] == a:                               # T_b = T_a T_ab
                R[b], t[b] = R[a] @ Rm, t[a] + R[a] @ tm
            else:                                         # T_b = T_a T_ba^-1
                R[b] = R[a] @ Rm.T
                t[b] = t[a] - R[b] @ tm
    return R, t
