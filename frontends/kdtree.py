"""The 2D matchers' k-d tree: pykdtree, single-threaded.

The matchers query a few hundred points per iteration against a few thousand, thousands of
times per log; pykdtree answers such a query in half the time of scipy's cKDTree (the same
neighbours, the same distances) and builds its tree in a third. Its queries are OpenMP
loops: with more than one thread a query this small costs more, and idle OpenMP threads spin
on a core other robots' workers need, so its own (bundled) OpenMP runtime is started with
one thread. The environment is put back as it was at once.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["KDTree", "kdtree"]

_before = os.environ.get("OMP_NUM_THREADS")
os.environ["OMP_NUM_THREADS"] = "1"      # read by pykdtree's bundled libgomp when it loads
try:
    from pykdtree.kdtree import KDTree
finally:
    if _before is None:
        del os.environ["OMP_NUM_THREADS"]
    else:
        os.environ["OMP_NUM_THREADS"] = _before


class _Empty:
    """The tree of no points (pykdtree refuses one): every query a miss."""

    def query(self, q, k: int = 1, distance_upper_bound=None, **_):
        n = len(q)
        shape = (n,) if k == 1 else (n, k)
        return np.full(shape, np.inf), np.zeros(shape, dtype=np.uint32)


def kdtree(points: np.ndarray):
    """A tree over (N, 2) points; query(q, k=1, distance_upper_bound=d) as scipy's (misses:
    distance inf, index N). ``q`` must be float64 like the points."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    return KDTree(points) if len(points) else _Empty()
