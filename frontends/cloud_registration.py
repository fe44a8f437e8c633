"""Register two clouds as ``zenloc register`` does: z-locked (robot scans on a flat floor),
from a guess, or from nothing (the global search); the result says whether it can be
trusted (``success``, ``reason``, ``quality``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from frontends.global_registration import GlobalConfig, register_global
from frontends.registration3d import RigidConfig, ZLockConfig, register_rigid, register_zlock, se2_matrix
from proto.errors import BadInput

__all__ = ["Registration", "register_clouds"]


@dataclass
class Registration:
    transform: np.ndarray    # 4x4: maps source points into the target's frame; when not success, the best
                             # candidate (not an answer; z-lock: its guess, as register_zlock returns it)
    covariance: np.ndarray   # 6x6 (rx, ry, rz, x, y, z) or 3x3 (x, y, theta) with --zlock
    axes: tuple[str, ...]
    method: str
    fitness: float           # the refinement's share of points with a correspondence at its own distance (no
                             # quality measure: a wrong fit scores 1.000 at a wide distance)
    rmse: float              # m, the refinement's
    seconds: float
    covariance_model: str    # where the covariance comes from, in a few words
    rejected: str = ""       # z-lock: why its gates refused the fit (the guess is returned)
    success: bool = True     # False: no answer (reason says why), whatever transform holds
    reason: str = ""
    quality: dict = field(default_factory=dict)   # 6-DoF: overlap, sharpness, RMSE, agreement, runner-up, sigma


def _guess_matrix(guess) -> np.ndarray:

    g = np.asarray(guess, float)
    if g.shape == (4, 4):
        return g
    if g.shape == (3,):
        return se2_matrix(g)
    raise BadInput(f"guess must be (x, y, theta) or a 4x4 matrix, got shape {g.shape}")


def register_clouds(source: np.ndarray, target: np.ndarray, *, zlock: bool = False,
                    max_distance: Optional[float] = None, guess=None, config=None) -> Registration:
    """Pose of ``source`` in ``target``'s frame; ``success`` False (and ``reason``) when the
    result is not trustworthy.

    6-DoF without ``guess`` (frontends/registration3d.register_global): FPFH + RANSAC / FGR
    hypotheses and the identity, each refined by point-to-plane ICP at distances derived
    from the point spacing, the best kept and checked (two-sided overlap within 1.5
    spacings, contact sharpness, RMSE, the runner-up, how many hypotheses agree, how well
    the pose is constrained). With ``guess`` (x, y, theta on the floor, or a 4x4):
    register_rigid from it (voxel surfels, then GICP within ``max_distance``, default
    RigidConfig's); its result and the guess itself refined by register_global's ICP, the
    better kept and checked (no agreement check: there is no independent hypothesis). ``max_distance``
    without a guess: the final ICP distance (m). ``config``: a GlobalConfig.

    ``zlock``: robot scans on a flat floor, z up (register_zlock from ``guess``, default the
    origin: x, y, yaw only; stages at 5, 2.5 and 1 times ``max_distance``); its own gates
    decide ``success``."""
    if max_distance is not None and not max_distance > 0:
        raise BadInput("--max-distance must be > 0")
    if zlock:
        start = np.zeros(3) if guess is None else np.asarray(guess, float)
        if start.shape != (3,):
            raise BadInput(f"--zlock takes its guess as (x, y, theta), got shape {start.shape}")
        cfg = ZLockConfig() if max_distance is None else ZLockConfig(
            max_correspondence_distance=(5 * max_distance, 2.5 * max_distance, max_distance))
        r = register_zlock(source, target, start, cfg)
        return Registration(r.transform, r.covariance, ("x", "y", "theta"), "z-lock (x, y, yaw)", r.fitness,
                            r.rmse, r.seconds, "GICP cost Hessian, calibrated scale", r.reason,
                            success=not r.reason, reason=r.reason)
    gcfg = config or GlobalConfig()
    for name, cloud in (("source", source), ("target", target)):
        if len(np.asarray(cloud).reshape(-1, 3)) < 20:
            raise BadInput(f"the {name} has {len(cloud)} points: too few to register")
    if guess is None:
        if max_distance is not None:
            gcfg = gcfg.model_copy(update={"final_distance": max_distance})
        r = register_global(source, target, gcfg)
        method, seconds = "6-DoF (FPFH + RANSAC / FGR hypotheses, point-to-plane ICP)", r.seconds
    else:
        rcfg = RigidConfig() if max_distance is None else RigidConfig(gicp_distance=max_distance)
        start = _guess_matrix(guess)
        rigid = register_rigid(target, source, start, rcfg)
        # both refined by register_global's ICP (distances from the spacing) and checked: the
        # surfels + GICP result, and the guess itself (GICP within 0.1 m can leave a good
        # guess on a small object: bun090 -> bun000 from the turntable angle)
        r = register_global(source, target, gcfg.model_copy(update={"feature_voxels": ()}),
                            starts=[("surfels + GICP", rigid.transform), ("guess", start)])
        method, seconds = "6-DoF from the guess (surfels + GICP, point-to-plane ICP)", rigid.seconds + r.seconds
    q = r.quality
    quality = {**q.as_dict(), "agreement": r.agreement, "hypotheses": len(r.hypotheses), "runner_up": r.runner_up,
               "sigma": r.sigma}
    model = (f"point-to-plane sandwich over {gcfg.covariance_block:g}-spacing cells x {gcfg.covariance_scale:g} "
             f"(calibrated on 6 bunny pairs)")
    return Registration(r.transform, r.covariance, ("rx", "ry", "rz", "x", "y", "z"), method, r.icp_fitness,
                        r.icp_rmse, seconds, model, success=r.success, reason=r.reason, quality=quality)
