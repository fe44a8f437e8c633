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


# -- a building with one long loop through featureless corridors (the drift benchmark) ----------
RING_WIDTHS = (2.4, 2.0, 2.8, 2.2)   # corridor widths: bottom, right, top, left


def ring_building(width: float = 50.0, height: float = 30.0, widths: tuple = RING_WIDTHS,
                  hall: tuple[float, float] = (6.0, 18.0), hall_depth: float = 8.0) -> np.ndarray:
    """Wall segments of a rectangular ring corridor (outer walls 0..width x 0..height; the
    corridors ``widths`` wide: bottom, right, top, left) with plain walls, four corners that
    differ a little (a chamfer, a door niche, a pillar, none), and one furnished hall opening
    off the bottom corridor between x = hall[0] and hall[1]."""
    W, H = width, height
    cb, cr, ct, cl = widths
    a, b = hall
    d = hall_depth
    walls = [
        # outer walls, the bottom one open onto the hall; the bottom-right corner chamfered
        [0, 0, a, 0], [b, 0, W - 1.5, 0], [W - 1.5, 0, W, 1.5], [W, 1.5, W, H - 5.0],
        # a door niche in the right wall near the top-right corner
        [W, H - 5.0, W + 0.6, H - 5.0], [W + 0.6, H - 5.0, W + 0.6, H - 4.0], [W + 0.6, H - 4.0, W, H - 4.0],
        [W, H - 4.0, W, H], [W, H, 0, H], [0, H, 0, 0],
        # the inner block
        [cl, cb, W - cr, cb], [W - cr, cb, W - cr, H - ct], [W - cr, H - ct, cl, H - ct], [cl, H - ct, cl, cb],
        # the hall: a slanted back wall, a niche, pillars and a counter
        [a, 0, a, -d], [a, -d, a + 5.0, -d - 1.5], [a + 5.0, -d - 1.5, b, -d], [b, -d, b, -3.0],
        [b, -3.0, b + 1.5, -3.0], [b + 1.5, -3.0, b + 1.5, -1.2], [b + 1.5, -1.2, b, -1.2], [b, -1.2, b, 0],
        [a + 2.0, -2.0, a + 4.5, -2.0], [a + 4.5, -2.0, a + 4.5, -2.8],
    ]
    for px, py, s in [(a + 7.0, -2.5, 0.25), (a + 9.0, -5.5, 0.25), (a + 3.0, -6.0, 0.25),
                      (1.5, H - 0.6, 0.2)]:   # the last: a pillar in the top-left corner
        walls += [[px - s, py - s, px + s, py - s], [px + s, py - s, px + s, py + s],
                  [px + s, py + s, px - s, py + s], [px - s, py + s, px - s, py - s]]
    return np.array(walls, float)


def ring_drive(width: float = 50.0, height: float = 30.0, widths: tuple = RING_WIDTHS, start: float = 12.0,
               beyond: float = 8.0, step: float = 0.2, turn_radius: float = 0.8) -> np.ndarray:
    """Poses (N, 3) along the ring corridors' centre lines, counter-clockwise from (start, the
    bottom corridor's middle) heading east, once round and ``beyond`` m past the start,
    ``step`` m apart (quarter-circle turns)."""
    W, H, r = width, height, turn_radius
    hb, hr, ht, hl = (w / 2 for w in widths)
    poses: list[tuple[float, float, float]] = []
    carry = [0.0]   # path already travelled into the next segment

    def straight(p, q, th):
        length = float(np.hypot(q[0] - p[0], q[1] - p[1]))
        s = carry[0]
        while s < length:
            t = s / length
            poses.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1]), th))
            s += step
        carry[0] = s - length

    def arc(cx, cy, th0):
        length = np.pi / 2 * r
        s = carry[0]
        while s < length:
            a = th0 + s / r
            poses.append((cx + r * np.sin(a), cy - r * np.cos(a), a))
            s += step
        carry[0] = s - length

    straight((start, hb), (W - hr - r, hb), 0.0)
    arc(W - hr - r, hb + r, 0.0)
    straight((W - hr, hb + r), (W - hr, H - ht - r), np.pi / 2)
    arc(W - hr - r, H - ht - r, np.pi / 2)
    straight((W - hr - r, H - ht), (hl + r, H - ht), np.pi)
    arc(hl + r, H - ht - r, np.pi)
    straight((hl, H - ht - r), (hl, hb + r), -np.pi / 2)
    arc(hl + r, hb + r, -np.pi / 2)
    straight((hl + r, hb), (start + beyond, hb), 0.0)
    out = np.array(poses)
    out[:, 2] = (out[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return out


#: a SICK LMS in its 0.5-deg mode, as in the MIT CSAIL log: 361 beams over 180 deg
SICK_361 = np.radians(np.linspace(-90.0, 90.0, 361))


def drive_scans(walls: np.ndarray, truth: np.ndarray, angles: np.ndarray = SICK_361, max_range: float = 20.0,
                sigma: float = 0.01, odom_scale: float = 1.0, odom_noise: tuple[float, float] = (0.01, 0.005),
                seed: int = 0, period: float = 0.2):
    """(stamp, points in base_link, odometry pose) per truth pose: ray-cast scans with range
    noise ``sigma`` and odometry integrated from the true increments, their translation
    scaled by ``odom_scale`` plus noise (per step: fraction of the step, rad)."""
    from proto.se2 import between, compose

    rng = np.random.default_rng(seed)
    odom = np.array(truth[0], float)
    out = []
    for i, pose in enumerate(truth):
        if i:
            d = between(truth[i - 1], pose)
            n = float(np.hypot(d[0], d[1]))
            d = np.array([odom_scale * d[0] + rng.normal(0, odom_noise[0] * n + 1e-4),
                          odom_scale * d[1] + rng.normal(0, odom_noise[0] * n + 1e-4),
                          d[2] + rng.normal(0, odom_noise[1] * max(n, 0.05))])
            odom = compose(odom, d)
        out.append((i * period, scan_points(walls, pose, angles, max_range, sigma, rng), odom.copy()))
    return out
