"""The point-reduction filter of the extended IDC (AMOS, sec 3.3): clouds of scan
points replaced by their centre of gravity, in beam order.

Consecutive beams are grouped by the distance travelled along the scan, so a
group spans about ``size`` metres of surface whatever the range: near the
sensor many beams become one point, far away each beam stays itself. The
result is sparser and evenly spread, and keeps the beam order, so consecutive
reduced points still outline the surface (IDC interpolates between them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import uniform_filter1d


@dataclass(frozen=True)
class ReducedScan:
    """Reduced points (M, 2) in beam order; linked[i]: points i and i+1 outline one surface."""

    points: np.ndarray
    linked: np.ndarray   # (M,) bool, the last is always False
    counts: np.ndarray   # (M,) raw points merged into each

    def __len__(self) -> int:
        return len(self.points)


def reduce_points(points: np.ndarray, size: float = 0.1, max_gap: float = 0.5,
                  smoothing: int = 5) -> ReducedScan:
    """Centres of gravity of runs of consecutive points about ``size`` metres long.

    A jump of more than ``max_gap`` between consecutive points (an occlusion edge,
    dropped beams) starts a new surface. The distance along the scan is measured
    on points smoothed over ``smoothing`` beams: the raw zig-zag of range noise
    would otherwise count as surface near the sensor, where beams are closer
    together than the noise.
    """
    p = np.asarray(points, float).reshape(-1, 2)
    n = len(p)
    if n == 0:
        return ReducedScan(np.zeros((0, 2)), np.zeros(0, bool), np.zeros(0, int))
    if size <= 0 or n == 1:
        linked = np.zeros(n, bool)
        if n > 1:
            linked[:-1] = np.hypot(*np.diff(p, axis=0).T) <= max_gap
        return ReducedScan(p.copy(), linked, np.ones(n, int))
    brk = np.hypot(*np.diff(p, axis=0).T) > max_gap
    run = np.concatenate([[0], np.cumsum(brk)])
    sm = uniform_filter1d(p, size=max(int(smoothing), 1), axis=0, mode="nearest") if smoothing > 1 else p
    inc = np.hypot(*np.diff(sm, axis=0).T)
    inc[brk] = 0.0
    s = np.concatenate([[0.0], np.cumsum(inc)])
    run_start = np.flatnonzero(np.concatenate([[True], brk]))
    key = np.floor((s - s[run_start][run]) / size).astype(np.int64)
    new = np.concatenate([[True], (run[1:] != run[:-1]) | (key[1:] != key[:-1])])
    starts = np.flatnonzero(new)
    counts = np.diff(np.append(starts, n))
    centres = np.add.reduceat(p, starts, axis=0) / counts[:, None]
    crun = run[starts]
    linked = np.zeros(len(starts), bool)
    linked[:-1] = crun[1:] == crun[:-1]
    return ReducedScan(centres, linked, counts)
