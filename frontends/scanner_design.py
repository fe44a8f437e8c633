"""Design helpers of the seed's boom-arm scanner (sections 5.2.1, 4.1.2, figure 24).

Geometry as in frontends.triangulation: camera at the origin looking along +y, laser
at x = -a, its sheet at angle L to the baseline. The column seeing azimuth phi meets
the sheet at depth y = a / (cot L - cot phi), so with t = tan(qu/2) the image edges
see the nearest depth k = a / (cot L + t) (iu = pu) and the farthest j = a / (cot L - t)
(iu = 0). Solving for a and L gives the seed's two equations.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from frontends.triangulation import ScannerConfig

__all__ = ["boom_design", "scan_range", "mount_height", "Falloff", "falloff", "falloff_png"]


def boom_design(j_far: float, k_near: float, qu_deg: float,
                angle_step_deg: Optional[float] = None) -> tuple[float, float]:
    """(boom a, laser angle L in deg) that put depths k_near..j_far on the image edges.

    The seed's equations: L = atan((j - k) tan((180 - qu)/2) / (j + k)),
    a = j (tan(90 - L) - cot((180 - qu)/2)); a in the unit of j and k.
    For 20-300 cm and 47 deg they give L = 63.57 deg, a = 18.64 cm, not the seed's
    built 65 deg / 17.5 cm. Those follow from `angle_step_deg`=5: L rounded to a
    printable 5 deg, then a = 2 j k cot(L) / (j + k), the boom that keeps the centre
    column's depth a tan L at the harmonic mean 2 j k / (j + k) = 37.5 cm of the range
    (the range's ends then move: 19.4-555 cm, see scan_range).
    """
    if not 0 < k_near < j_far:
        raise ValueError("need 0 < k_near < j_far")
    half = np.radians(90.0 - qu_deg / 2.0)                  # (180 - qu) / 2
    L = np.arctan((j_far - k_near) * np.tan(half) / (j_far + k_near))
    if angle_step_deg is None:
        a = j_far * (np.tan(np.pi / 2 - L) - 1.0 / np.tan(half))
        return float(a), float(np.degrees(L))
    L_deg = float(np.round(np.degrees(L) / angle_step_deg) * angle_step_deg)
    a = 2.0 * j_far * k_near / (j_far + k_near) / np.tan(np.radians(L_deg))
    return float(a), L_deg


def scan_range(config: ScannerConfig) -> tuple[float, float]:
    """(nearest, farthest) depth y the image edges see on the sheet; inf when the far edge never meets it."""
    cot_l, t = 1.0 / np.tan(config.laser_angle), np.tan(config.qu / 2)
    far = config.boom / (cot_l - t) if cot_l > t else np.inf
    return float(config.boom / (cot_l + t)), float(far)


def mount_height(k_near: float, qv_deg: float) -> float:
    """Camera-centre height that puts the floor at the near range on the bottom row (seed 4.1.2).

    h = k tan(qv / 2): the lowest ray (eps = -qv/2) meets the floor at depth k. The
    seed prints q_u in the formula, but its knowns are q_v and its 12 cm need q_v.
    """
    return float(k_near * np.tan(np.radians(qv_deg) / 2.0))


@dataclass(frozen=True)
class Falloff:
    """Displacement of a point on the sheet when its stripe moves by one pixel (m)."""

    depth: np.ndarray   # y of the point (m)
    dx: np.ndarray      # |dx| per pixel
    dy: np.ndarray      # |dy| per pixel (depth)
    drange: np.ndarray  # |d sqrt(x^2 + y^2)| per pixel


def falloff(config: ScannerConfig, depth=None) -> Falloff:
    """One-pixel error versus depth, from the derivative of the triangulation.

    dy/dphi = y^2 / (a sin^2 phi) and dx = cot L dy along the sheet; dphi per pixel
    is qu / pu. `depth` defaults to 200 samples of the visible range.
    """
    near, far = scan_range(config)
    if depth is None:
        depth = np.linspace(near, min(far, 50 * near), 200)
    y = np.asarray(depth, dtype=np.float64)
    cot_l = 1.0 / np.tan(config.laser_angle)
    cot_phi = cot_l - config.boom / y
    sin2 = 1.0 / (1.0 + cot_phi ** 2)
    dy = y ** 2 / (config.boom * sin2) * (config.qu / config.pu)
    dx = np.abs(cot_l) * dy
    x = -config.boom + y * cot_l
    drange = np.abs(x * cot_l * dy + y * dy) / np.hypot(x, y)
    return Falloff(depth=y, dx=dx, dy=dy, drange=drange)


def falloff_png(path, config: ScannerConfig, depth=None) -> None:
    """The seed's figure 24: x, y (and range) error of a one-pixel offset versus depth, as a PNG."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = falloff(config, depth)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(f.depth * 100, f.dx * 100, label="x")
    ax.plot(f.depth * 100, f.dy * 100, label="y (depth)")
    ax.plot(f.depth * 100, f.drange * 100, "--", label="range")
    ax.set_xlabel("depth y (cm)")
    ax.set_ylabel("error of one pixel (cm)")
    ax.set_title(f"a = {config.boom * 100:.1f} cm, L = {config.laser_angle_deg:g} deg, "
                 f"{config.pu} px over {config.qu_deg:g} deg")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
