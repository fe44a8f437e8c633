"""Pose graphs (proto.posegraph.PoseGraphData) as GTSAM factor graphs and values, and back."""

from __future__ import annotations

import gtsam
import numpy as np

from proto.posegraph import PoseGraphData, _unique_rows, quat_to_rot, rot2, rot_to_quat, sesync_weights, yaw  # noqa: F401



# ---------------------------------------------------------------- gtsam

def information_gtsam(g: PoseGraphData) -> np.ndarray:
    """The information matrices in gtsam's tangent order: Pose2 (x, y, theta) is the file's;
    Pose3 is (rotation, translation), the file's blocks swapped (as gtsam.readG2o does)."""
    if g.dim == 2:
        return g.information
    p = [3, 4, 5, 0, 1, 2]
    return g.information[:, p][:, :, p]


def isotropic_information(g: PoseGraphData) -> np.ndarray:
    """Information matrices whose quadratic cost matches the SE-Sync objective to second order.

    ||R(w) - I||_F^2 = 2 w^2 + O(w^4), so the rotation weight is 2 kappa (tangent order as gtsam)."""
    kappa, tau = sesync_weights(g)
    d, r = g.dim, (1 if g.dim == 2 else 3)
    k = d + r
    info = np.zeros((g.num_edges, k, k))
    rot = slice(d, k) if d == 2 else slice(0, r)
    tr = slice(0, d) if d == 2 else slice(r, k)
    info[:, tr, tr] = tau[:, None, None] * np.eye(d)
    info[:, rot, rot] = 2 * kappa[:, None, None] * np.eye(r)
    return info


def _noise_models(info: np.ndarray) -> list:
    # Most files use a handful of distinct matrices: one noise model (one Cholesky) each.
    M, k = info.shape[:2]
    flat = np.ascontiguousarray(info).reshape(M, k * k)
    off = np.flatnonzero(~np.eye(k, dtype=bool).ravel())
    if not np.any(flat[:, off]):                          # all diagonal: unique rows of k numbers
        D = flat[:, ::k + 1]
        first, inverse = _unique_rows(D)
        Precisions = gtsam.noiseModel.Diagonal.Precisions
        models = [Precisions(d) for d in D[first]]
        return [models[n] for n in inverse.tolist()]
    first, inverse = _unique_rows(flat)
    U = info[first]
    D = np.diagonal(U, axis1=1, axis2=2).copy()
    diagonal = np.all(U == D[:, :, None] * np.eye(k), axis=(1, 2)).tolist()
    Precisions, Information = gtsam.noiseModel.Diagonal.Precisions, gtsam.noiseModel.Gaussian.Information
    models = [Precisions(dm) if isd else Information(m) for dm, isd, m in zip(D, diagonal, U)]
    return [models[n] for n in inverse.tolist()]


def to_values(g: PoseGraphData, rotations=None, translations=None) -> gtsam.Values:
    R = g.rotations if rotations is None else rotations
    t = g.translations if translations is None else translations
    values = gtsam.Values()
    insert = values.insert
    if g.dim == 2:
        for key, x, y, a in zip(g.ids.tolist(), t[:, 0].tolist(), t[:, 1].tolist(), yaw(R).tolist()):
            insert(key, gtsam.Pose2(x, y, a))
    else:
        Q, P = gtsam.Rot3.Quaternion, gtsam.Pose3
        for key, (w, x, y, z), tk in zip(g.ids.tolist(), rot_to_quat(R).tolist(), np.asarray(t, float)):
            insert(key, P(Q(w, x, y, z), tk))
    return values


def _rows_of(keys: np.ndarray, ids: np.ndarray) -> np.ndarray:
    rows = np.searchsorted(keys, ids)
    ok = rows < len(keys)
    ok[ok] = keys[rows[ok]] == ids[ok]
    if not ok.all():
        raise KeyError(f"the values lack {int((~ok).sum())} of the graph's vertices (first: id {ids[~ok][0]})")
    return rows


def from_values(g: PoseGraphData, values: gtsam.Values) -> tuple[np.ndarray, np.ndarray]:
    """(rotations, translations) of the graph's vertices, rows as in g; KeyError if one is missing."""
    keys = np.asarray(values.keys(), np.int64)           # sorted, as extractPose2/3 return them
    if g.dim == 2:
        p = gtsam.utilities.extractPose2(values)
        if len(p) != len(keys):                          # other kinds of values in there too
            keys = np.array(sorted(gtsam.utilities.allPose2s(values).keys()), np.int64)
        rows = _rows_of(keys, g.ids)
        return rot2(p[rows, 2]), p[rows, :2].copy()
    p = gtsam.utilities.extractPose3(values)
    if len(p) != len(keys):
        keys = np.array(sorted(gtsam.utilities.allPose3s(values).keys()), np.int64)
    rows = _rows_of(keys, g.ids)
    return p[rows, :9].reshape(-1, 3, 3), p[rows, 9:].copy()


def to_factor_graph(g: PoseGraphData, information: np.ndarray | None = None) -> gtsam.NonlinearFactorGraph:
    """One BetweenFactor per edge, in edge order (factor index = edge index).

    The fewest Python-level gtsam calls per edge (2D: Pose2, factor, add; 3D: + Rot3.Quaternion),
    from plain floats where gtsam takes them: each numpy argument costs a conversion (3D:
    Rot3.Quaternion(w, x, y, z) is ~3x cheaper than Rot3(matrix)); one noise model per
    distinct information matrix."""
    info = information_gtsam(g) if information is None else information
    models = _noise_models(info)
    graph = gtsam.NonlinearFactorGraph()
    add = graph.add
    ki, kj = g.ids[g.i].tolist(), g.ids[g.j].tolist()
    if g.dim == 2:
        B, P = gtsam.BetweenFactorPose2, gtsam.Pose2
        th = yaw(g.rel_rotations).tolist()
        xs, ys = g.rel_translations[:, 0].tolist(), g.rel_translations[:, 1].tolist()
        for a, b, x, y, t, m in zip(ki, kj, xs, ys, th, models):
            add(B(a, b, P(x, y, t), m))
    else:
        B, P, Q = gtsam.BetweenFactorPose3, gtsam.Pose3, gtsam.Rot3.Quaternion
        q = rot_to_quat(g.rel_rotations).tolist()
        for a, b, (w, x, y, z), tm, m in zip(ki, kj, q, np.asarray(g.rel_translations, float), models):
            add(B(a, b, P(Q(w, x, y, z), tm), m))
    return graph
