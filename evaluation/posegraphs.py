"""Pose-graph benchmarks' scoring and test data: the SE-Sync objective (Rosen et al., IJRR 2019)
to compare with published optima, and false loop closures injected into a clean graph."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from proto.posegraph import PoseGraphData, _trace_of_inverse, quat_to_rot, rot2, rot_to_quat, sesync_weights, yaw  # noqa: F401



# ---------------------------------------------------------------- SE-Sync objective

def sesync_objective(g: PoseGraphData, rotations: np.ndarray, translations: np.ndarray) -> float:
    """sum_e kappa ||R_j - R_i R_ij||_F^2 + tau ||t_j - t_i - R_i t_ij||^2 (no 1/2)."""
    kappa, tau = sesync_weights(g)
    Ri, Rj, ti, tj = rotations[g.i], rotations[g.j], translations[g.i], translations[g.j]
    dR = Rj - Ri @ g.rel_rotations
    dt = tj - ti - np.einsum("mab,mb->ma", Ri, g.rel_translations)
    return float(kappa @ np.einsum("mab,mab->m", dR, dR) + tau @ np.einsum("ma,ma->m", dt, dt))


# ---------------------------------------------------------------- test data

def inject_false_loops(g: PoseGraphData, fraction: float, rng: np.random.Generator,
                       max_translation: float = 10.0) -> tuple[PoseGraphData, np.ndarray]:
    """Append random loop closures so that `fraction` of all loop closures are false.

    Each joins two random non-consecutive vertices with a uniformly random relative pose
    (translation within +-max_translation per axis, any rotation) and the information of a
    random true loop, so it cannot be told apart by its weight. Returns the graph and the
    per-edge mask of the false ones.
    """
    if not 0 <= fraction < 1:
        raise ValueError("fraction must be in [0, 1)")
    loops = np.flatnonzero(~g.odometry)
    n_true = len(loops) if len(loops) else g.num_edges
    n = int(round(fraction / (1 - fraction) * n_true))
    a = rng.integers(0, g.num_poses, size=4 * n + 16)
    b = rng.integers(0, g.num_poses, size=4 * n + 16)
    ok = np.abs(a - b) > 1                      # not an odometry pair (rows, as g.odometry)
    a, b = a[ok][:n], b[ok][:n]
    d = g.dim
    t = rng.uniform(-max_translation, max_translation, size=(n, d))
    if d == 2:
        R = rot2(rng.uniform(-np.pi, np.pi, size=n))
    else:
        R = quat_to_rot(rng.normal(size=(n, 4)))
    info = g.information[rng.choice(loops if len(loops) else np.arange(g.num_edges), size=n)]
    out = replace(g, i=np.concatenate([g.i, a]), j=np.concatenate([g.j, b]),
                  rel_rotations=np.concatenate([g.rel_rotations, R]),
                  rel_translations=np.concatenate([g.rel_translations, t]),
                  information=np.concatenate([g.information, info]))
    false = np.zeros(out.num_edges, bool)
    false[g.num_edges:] = True
    return out, false
