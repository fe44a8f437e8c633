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
