"""A 2D laser simulator with ground truth: rays cast against wall segments (vectorized)."""

from __future__ import annotations

import numpy as np


def box_room(width: float, height: float) -> np.ndarray:
    """Wall segments (M, 4) as x0 y0 x1 y1 of an axis-aligned room with a corner at the origin."""
    c = [(0, 0), (width, 0), (width, height), (0, height)]
    return np.array([[*c[i], *c[(i + 1) % 4]] for i in range(4)], dtype=float)


def corridor(length: float, width: float) -> np.ndarray:
    """Two long parallel walls: the classic degenerate case for scan matching."""
    return np.array([[-length / 2, 0, length / 2, 0], [-length / 2, width, length / 2, width]], float)


def cast(walls: np.ndarray, pose, angles: np.ndarray, max_range: float, sigma: float = 0.0,
         rng: np.random.Generator | None = None) -> np.ndarray:
    """Ranges from pose (x, y, theta) along beam angles; max_range + 1 where nothing is hit."""
    x, y, th = pose
    d = np.stack([np.cos(angles + th), np.sin(angles + th)], axis=1)          # (B, 2)
    p0, p1 = walls[:, :2], walls[:, 2:]
    e = p1 - p0                                                                # (M, 2)
    w = p0 - np.array([x, y])                                                  # (M, 2)
    denom = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]      # (B, M)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[None, :, 0] * e[None, :, 1] - w[None, :, 1] * e[None, :, 0]) / denom
        u = (w[None, :, 0] * d[:, None, 1] - w[None, :, 1] * d[:, None, 0]) / denom
    hit = (np.abs(denom) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
    r = np.where(hit, t, np.inf).min(axis=1)
    if sigma > 0:
        rng = rng or np.random.default_rng(0)
        r = r + rng.normal(0.0, sigma, size=r.shape)
    return np.where(np.isfinite(r) & (r <= max_range), r, max_range + 1.0)


# The AMOS paper's section 4.1 experiment: a 10 m x 10 m room, a 360-deg laser at
# 0.5 deg with 25 mm range noise, the current scan displaced by (282 mm, 282 mm, 4 deg).
AMOS_ANGLES = -np.pi + np.radians(0.5) * np.arange(720)
AMOS_REFERENCE = np.array([2.0, 2.0, 0.0])
AMOS_TRUTH = np.array([0.282, 0.282, np.radians(4.0)])
AMOS_SIGMA = 0.025
AMOS_MAX_RANGE = 30.0


def scan_points(walls: np.ndarray, pose, angles: np.ndarray, max_range: float, sigma: float,
                rng: np.random.Generator) -> np.ndarray:
    """Beam-ordered points (N, 2) in the sensor frame of one simulated scan (no-return beams dropped)."""
    r = cast(walls, pose, angles, max_range, sigma, rng)
    ok = r < max_range
    return np.column_stack([r[ok] * np.cos(angles[ok]), r[ok] * np.sin(angles[ok])])


def sim_scan(walls: np.ndarray, pose, rng: np.random.Generator, sigma: float = AMOS_SIGMA,
             angles: np.ndarray = AMOS_ANGLES) -> np.ndarray:
    """One scan of the paper's simulated range finder (30 m) at pose."""
    return scan_points(walls, pose, angles, AMOS_MAX_RANGE, sigma, rng)


def amos_pair(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(reference points, current points) of one noisy scan pair of the paper's room experiment."""
    walls = box_room(10.0, 10.0)
    c, s = np.cos(AMOS_REFERENCE[2]), np.sin(AMOS_REFERENCE[2])
    cur = AMOS_REFERENCE + np.array([c * AMOS_TRUTH[0] - s * AMOS_TRUTH[1],
                                     s * AMOS_TRUTH[0] + c * AMOS_TRUTH[1], AMOS_TRUTH[2]])
    return (scan_points(walls, AMOS_REFERENCE, AMOS_ANGLES, AMOS_MAX_RANGE, AMOS_SIGMA, rng),
            scan_points(walls, cur, AMOS_ANGLES, AMOS_MAX_RANGE, AMOS_SIGMA, rng))
