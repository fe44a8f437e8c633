"""Line segments from a beam-ordered 2D scan: split-and-merge, vectorized.

Instead of a recursion per split, every run is handled at once in a few rounds:
break at range gaps, then per round split every run whose points stray too far
from the chord between its (smoothed) ends, then merge neighbouring runs whose
joint fit stays straight, then fit all runs by total least squares with one
np.add.reduceat. Runs too short or with too few points are not lines
(clutter, corners, people): their points get segment index -1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from proto.se2 import rotate_vectors, transform_points, wrap


class LineConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    abs_gap: float = Field(0.2, gt=0, description="consecutive points farther apart break a run (m)")
    rel_gap: float = Field(0.05, ge=0, description="... or farther than this times the range")
    split_distance: float = Field(0.05, gt=0, description="least max distance from the chord that splits (m)")
    split_sigmas: float = Field(5.0, gt=0, description="... or this many times the scan's range noise")
    end_points: int = Field(3, ge=1, description="points averaged at each end of the chord (noise)")
    max_rounds: int = Field(12, ge=1, description="split rounds; runs still bent after them are dropped")
    merge_rounds: int = Field(3, ge=0)
    min_points: int = Field(8, ge=2)
    min_length: float = Field(0.3, ge=0, description="shortest segment (m)")


@dataclass(frozen=True)
class Lines:
    """M segments fitted to a scan. normal . p = rho on the line; direction angle of p0 -> p1."""

    p0: np.ndarray          # (M, 2) endpoints: the end points of the run projected on the line
    p1: np.ndarray          # (M, 2)
    normal: np.ndarray      # (M, 2) unit
    rho: np.ndarray         # (M,)
    angle: np.ndarray       # (M,) direction of p1 - p0
    length: np.ndarray      # (M,)
    count: np.ndarray       # (M,) points on the segment
    rms: np.ndarray         # (M,) fit quality: rms distance of its points from the line (m)
    centroid: np.ndarray    # (M, 2) mean of its points (where the fitted offset is best known)
    spread: np.ndarray      # (M,) sum of squared along-line offsets from the centroid (m^2)
    point_segment: np.ndarray  # (N,) segment of each scan point, -1 = on none (of the scan it came from)

    def __len__(self) -> int:
        return len(self.rho)

    @property
    def rho_variance(self) -> np.ndarray:
        """Variance of the fitted offset at the centroid (m^2)."""
        return self.rms ** 2 / np.maximum(self.count, 1)

    @property
    def angle_variance(self) -> np.ndarray:
        """Variance of the fitted direction (rad^2)."""
        return self.rms ** 2 / np.maximum(self.spread, 1e-9)


def empty_lines(n: int = 0) -> Lines:
    z2, z1 = np.zeros((0, 2)), np.zeros(0)
    return Lines(z2, z2, z2, z1, z1, z1, np.zeros(0, int), z1, z2, z1, np.full(n, -1))


def line_filter(points: np.ndarray, lines: Lines) -> np.ndarray:
    """Mask of the points that lie on one of the scan's own segments."""
    return lines.point_segment >= 0


def transform_lines(pose, lines: Lines) -> Lines:
    """The segments placed by pose (x, y, theta) into its parent frame (point_segment kept)."""
    if len(lines) == 0:
        return lines
    pose = np.asarray(pose, float)
    p0, p1, c = transform_points(pose, lines.p0), transform_points(pose, lines.p1), transform_points(pose, lines.centroid)
    n = rotate_vectors(pose[2], lines.normal)
    return Lines(p0, p1, n, (n * c).sum(1), wrap(lines.angle + pose[2]), lines.length, lines.count,
                 lines.rms, c, lines.spread, lines.point_segment)


def concat_lines(items) -> Lines:
    """Segments of several Lines as one (point_segment dropped: it has no meaning across scans)."""
    items = [x for x in items if len(x)]
    if not items:
        return empty_lines()
    f = lambda name: np.concatenate([getattr(x, name) for x in items])  # noqa: E731
    return Lines(f("p0"), f("p1"), f("normal"), f("rho"), f("angle"), f("length"), f("count"), f("rms"),
                 f("centroid"), f("spread"), np.zeros(0, int))


def _noise(points: np.ndarray) -> float:
    """Range noise of the scan, robustly, from second differences across the local direction."""
    if len(points) < 5:
        return 0.0
    tx, ty = points[2:, 0] - points[:-2, 0], points[2:, 1] - points[:-2, 1]
    dx = points[:-2, 0] - 2 * points[1:-1, 0] + points[2:, 0]
    dy = points[:-2, 1] - 2 * points[1:-1, 1] + points[2:, 1]
    # A straight wall's second difference across it is noise (var 6 sigma^2); corners are few.
    cross = np.abs(tx * dy - ty * dx) / np.sqrt(tx * tx + ty * ty + 1e-18)
    k = len(cross) // 2
    return float(1.4826 * np.partition(cross, k)[k] / np.sqrt(6.0))


def _chord_distances(points, csum, starts, stops, run_of, k):
    """Distance of every point from its run's chord, the chord between the means of k end points."""
    kk = np.maximum(np.minimum(k, (stops - starts) // 2), 1)[:, None]
    a = (csum[starts + kk[:, 0]] - csum[starts]) / kk
    d = (csum[stops] - csum[stops - kk[:, 0]]) / kk - a
    inv = 1.0 / np.maximum(np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2), 1e-9)
    nx, ny = (-d[:, 1] * inv)[run_of], (d[:, 0] * inv)[run_of]
    a = a[run_of]
    return np.abs((points[:, 0] - a[:, 0]) * nx + (points[:, 1] - a[:, 1]) * ny)


def _fit(points, starts):
    """Total-least-squares line of every run at once; runs are contiguous, starts sorted."""
    x, y = points[:, 0], points[:, 1]
    sums = np.add.reduceat(np.column_stack([np.ones_like(x), x, y, x * x, x * y, y * y]), starts, axis=0)
    n = sums[:, 0]
    mx, my = sums[:, 1] / n, sums[:, 2] / n
    cxx, cxy, cyy = sums[:, 3] / n - mx * mx, sums[:, 4] / n - mx * my, sums[:, 5] / n - my * my
    phi = 0.5 * np.arctan2(2 * cxy, cxx - cyy)               # major axis
    tr, det = cxx + cyy, cxx * cyy - cxy * cxy
    disc = np.sqrt(np.maximum(tr * tr / 4 - det, 0.0))
    lmin, lmax = np.maximum(tr / 2 - disc, 0.0), tr / 2 + disc
    return n, np.column_stack([mx, my]), phi, lmin, lmax


def extract_lines(points: np.ndarray, config: LineConfig | None = None) -> Lines:
    cfg = config or LineConfig()
    points = np.asarray(points, float)
    N = len(points)
    if N < max(cfg.min_points, 3):
        return empty_lines(N)
    # Runs: break where consecutive returns are far apart (a gap, a jump to another object).
    step = np.hypot(*(points[1:] - points[:-1]).T)
    rng = np.hypot(points[:, 0], points[:, 1])
    gap = step > np.maximum(cfg.abs_gap, cfg.rel_gap * np.minimum(rng[1:], rng[:-1]))
    starts = np.concatenate([[0], np.flatnonzero(gap) + 1])
    threshold = max(cfg.split_distance, cfg.split_sigmas * _noise(points))
    csum = np.concatenate([np.zeros((1, 2)), np.cumsum(points, axis=0)])

    # Split rounds: every run still bent is cut at its farthest point from the chord.
    done = np.zeros(len(starts), bool)
    for _ in range(cfg.max_rounds):
        stops = np.append(starts[1:], N)
        done |= (stops - starts) < 2 * cfg.min_points  # too short to hold two segments: fit will decide
        if done.all():
            break
        run_of = np.repeat(np.arange(len(starts)), stops - starts)
        dist = _chord_distances(points, csum, starts, stops, run_of, cfg.end_points)
        dist[done[run_of]] = -1.0
        mx = np.maximum.reduceat(dist, starts)
        split = mx > threshold
        done |= ~split
        if not split.any():
            break
        # First index of each split run's maximum: points sorted by run, so the first hit per run.
        hit = np.flatnonzero((dist == mx[run_of]) & split[run_of])
        first = hit[np.concatenate([[True], run_of[hit[1:]] != run_of[hit[:-1]]])]
        # Cut so the farthest point (the corner) opens the second run; never leave an empty run.
        cut = np.clip(first, starts[run_of[first]] + 1, stops[run_of[first]] - 1)
        cut = cut[cut > starts[run_of[cut]]]
        new_done = np.concatenate([done, np.zeros(len(cut), bool)])
        order = np.argsort(np.concatenate([starts, cut]), kind="stable")
        starts, done = np.concatenate([starts, cut])[order], new_done[order]
        if len(starts) > N // 2:
            break

    # Merge rounds: neighbouring runs (no gap between them) whose union is still straight.
    for _ in range(cfg.merge_rounds):
        if len(starts) < 2:
            break
        stops = np.append(starts[1:], N)
        joint = ~gap[starts[1:] - 1]          # boundary j between run j and j+1 is not a gap
        if not joint.any():
            break
        # Chord of the pair (start of j to end of j+1): distances of both runs' points.
        pair_starts, pair_stops = starts[:-1], stops[1:]
        run_of = np.repeat(np.arange(len(starts)), stops - starts)
        d_left = _chord_distances(points, csum, pair_starts, pair_stops, np.minimum(run_of, len(starts) - 2),
                                  cfg.end_points)
        d_right = _chord_distances(points, csum, pair_starts, pair_stops, np.maximum(run_of - 1, 0),
                                   cfg.end_points)
        m_left = np.maximum.reduceat(d_left, starts)     # run j's points against pair (j, j+1)
        m_right = np.maximum.reduceat(d_right, starts)   # run j's points against pair (j-1, j)
        ok = joint & (np.maximum(m_left[:-1], m_right[1:]) <= threshold)
        if not ok.any():
            break
        # In a chain of mergeable pairs take every other one, so no run merges twice in a round.
        prev = np.concatenate([[False], ok[:-1]])
        chain_start = ok & ~prev
        cid = np.cumsum(chain_start)
        first_in_chain = np.flatnonzero(chain_start)
        pos = np.arange(len(ok)) - first_in_chain[np.maximum(cid - 1, 0)]
        take = ok & (pos % 2 == 0)
        starts = np.delete(starts, np.flatnonzero(take) + 1)

    # Fit all runs, keep the line-like ones.
    stops = np.append(starts[1:], N)
    n, c, phi, lmin, lmax = _fit(points, starts)
    d = np.column_stack([np.cos(phi), np.sin(phi)])
    a = ((points[starts] - c) * d).sum(1)
    b = ((points[stops - 1] - c) * d).sum(1)
    p0, p1 = c + a[:, None] * d, c + b[:, None] * d
    length = np.abs(b - a)
    keep = (n >= cfg.min_points) & (length >= cfg.min_length)
    seg_of_run = np.where(keep, np.cumsum(keep) - 1, -1)
    point_segment = np.repeat(seg_of_run, stops - starts)
    p0, p1, c, n, lmin, lmax = p0[keep], p1[keep], c[keep], n[keep], lmin[keep], lmax[keep]
    e = p1 - p0
    length = np.hypot(e[:, 0], e[:, 1])
    ang = np.arctan2(e[:, 1], e[:, 0])
    nrm = np.column_stack([-np.sin(ang), np.cos(ang)])
    rho = (nrm * c).sum(1)
    # Normal towards the wall, away from the sensor: rho >= 0 in the scan's frame.
    flip = rho < 0
    nrm[flip] *= -1
    rho = np.abs(rho)
    return Lines(p0, p1, nrm, rho, ang, length, n.astype(int), np.sqrt(lmin), c, lmax * n, point_segment)
