"""The relation metric of Kümmerle et al. (2009). (TUM/KITTI files: service/trajectory_io.py.)

For every ground-truth relation (t1, t2, dx, dy, dyaw) the estimated relative
pose between the scans at t1 and t2 is compared with it; the absolute
translational (m) and rotational (deg) errors are summarized as mean and std.
Every relation must be evaluated: a missing scan timestamp is an error, not a
skipped relation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from formats.trajectories import read_tum, write_tum  # noqa: F401  (their old home)
from proto.errors import DataError


class MissingPoseError(DataError, KeyError):
    """A relation refers to a timestamp the trajectory has no pose for."""


@dataclass(frozen=True)
class RelationError:
    count: int
    trans_mean: float
    trans_std: float
    rot_mean_deg: float
    rot_std_deg: float
    trans: np.ndarray
    rot_deg: np.ndarray

    def row(self) -> str:
        return (f"{self.trans_mean:.4f} ± {self.trans_std:.4f} m, "
                f"{self.rot_mean_deg:.3f} ± {self.rot_std_deg:.3f} deg ({self.count} relations)")


def load_relations(path: str | Path) -> np.ndarray:
    """Rows of t1, t2, x, y, yaw."""
    data = np.loadtxt(path, ndmin=2)
    if data.shape[1] != 8:
        raise ValueError(f"{path}: expected 8 columns (t1 t2 x y z roll pitch yaw), got {data.shape[1]}")
    return data[:, [0, 1, 2, 3, 7]]


def _lookup(stamps: np.ndarray, order: np.ndarray, queries: np.ndarray, tol: float) -> np.ndarray:
    sorted_stamps = stamps[order]
    idx = np.clip(np.searchsorted(sorted_stamps, queries), 1, len(stamps) - 1)
    left, right = sorted_stamps[idx - 1], sorted_stamps[idx]
    pick = np.where(np.abs(queries - left) <= np.abs(right - queries), idx - 1, idx)
    err = np.abs(sorted_stamps[pick] - queries)
    if np.any(err > tol):
        bad = queries[err > tol]
        raise MissingPoseError(f"{len(bad)} relation timestamps have no pose, first {bad[0]:.6f}")
    return order[pick]


def relation_error(stamps: np.ndarray, poses: np.ndarray, relations: np.ndarray,
                   tol: float = 1e-4) -> RelationError:
    """Evaluate a trajectory (stamps N, poses N x 3) on relations (M x 5)."""
    stamps = np.asarray(stamps, dtype=float)
    poses = np.asarray(poses, dtype=float)
    order = np.argsort(stamps, kind="stable")
    i = _lookup(stamps, order, relations[:, 0], tol)
    j = _lookup(stamps, order, relations[:, 1], tol)
    a, b = poses[i], poses[j]
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    est = np.stack([c * dx + s * dy, -s * dx + c * dy, b[:, 2] - a[:, 2]], axis=1)
    trans = np.hypot(est[:, 0] - relations[:, 2], est[:, 1] - relations[:, 3])
    rot = np.abs((est[:, 2] - relations[:, 4] + math.pi) % (2 * math.pi) - math.pi)
    rot_deg = np.degrees(rot)
    return RelationError(len(relations), float(trans.mean()), float(trans.std()),
                         float(rot_deg.mean()), float(rot_deg.std()), trans, rot_deg)


#: Cartographer's published relation errors (Hess et al. 2016, tables II and V): m and deg, mean ± std
CARTOGRAPHER_PUBLISHED = {
    "intel": {"trans_mean": 0.0229, "trans_std": 0.0239, "rot_mean_deg": 0.453, "rot_std_deg": 1.335},
    "fr079": {"trans_mean": 0.0452, "trans_std": 0.0354, "rot_mean_deg": 0.538, "rot_std_deg": 0.718},
}


def relations_within(relations: np.ndarray, stamps: np.ndarray) -> np.ndarray:
    """Relations whose two stamps both lie within the span of ``stamps``."""
    lo, hi = float(np.min(stamps)), float(np.max(stamps))
    t1, t2 = relations[:, 0], relations[:, 1]
    return relations[(t1 >= lo) & (t1 <= hi) & (t2 >= lo) & (t2 <= hi)]


def evaluate(stamps: np.ndarray, poses: np.ndarray, relations: np.ndarray):
    from evaluation.relations import MissingPoseError, relation_error  # noqa: PLC0415

    if not len(relations):
        raise DataError("no ground-truth relation falls within the trajectory's time span")
    try:
        return relation_error(stamps, poses, relations)
    except MissingPoseError as exc:
        raise DataError(f"trajectory does not cover the relations: {exc.args[0] if exc.args else exc}") from None
