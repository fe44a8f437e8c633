"""Point clouds from files: PLY and PCD through open3d, a bag's PointCloud2; and the
registration of two of them (``zenloc register``) with frontends/registration3d.py.

    points = read_cloud("scan.ply")                 # (N, 3) float64
    write_cloud("scan.pcd", points)
    points = load_cloud("run.db3:/points")          # first PointCloud2 of a bag's topic
    reg = register_clouds(source, target)          # reg.success, reg.reason, reg.quality
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from .errors import BadInput, DataError

__all__ = ["CLOUD_SUFFIXES", "read_cloud", "write_cloud", "load_cloud", "Registration", "register_clouds"]

CLOUD_SUFFIXES = (".ply", ".pcd")


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise DataError(f"{path}: not a point cloud file (.ply or .pcd)")
    return suffix


def read_cloud(path: str | Path) -> np.ndarray:
    """(N, 3) float64 points of a PLY or PCD file; non-finite points dropped."""
    import open3d as o3d  # noqa: PLC0415

    path = Path(path)
    _suffix(path)
    if not path.is_file():
        raise DataError(f"point cloud not found: {path}")
    # open3d does not raise on a bad file: it warns and returns an empty cloud
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pts = np.asarray(o3d.io.read_point_cloud(str(path)).points, dtype=np.float64)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if not len(pts):
        raise DataError(f"cannot read point cloud {path} (unreadable, or no points)")
    return pts


def write_cloud(path: str | Path, points: np.ndarray) -> Path:
    """Write (N, 3) points as PLY or PCD (by the suffix), binary."""
    import open3d as o3d  # noqa: PLC0415

    path = Path(path)
    _suffix(path)
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise BadInput(f"points must have shape (N, 3), got {pts.shape}")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        ok = o3d.io.write_point_cloud(str(path), pcd, write_ascii=False)
    if not ok:
        raise DataError(f"cannot write point cloud {path}")
    return path


def load_cloud(spec: str | Path) -> np.ndarray:
    """A PLY or PCD file, or a bag's first PointCloud2: ``BAG`` (its only PointCloud2 topic)
    or ``BAG:TOPIC``."""
    from .rosbag import is_bag, read_bag_clouds  # noqa: PLC0415

    text = str(spec)
    bag, _, topic = text.partition(":")
    if not topic or not is_bag(bag):
        bag, topic = text, ""
    if not is_bag(bag):
        return read_cloud(text)
    for _, _, points in read_bag_clouds(bag, topic or None):
        if not len(points):
            raise DataError(f"{text}: the first PointCloud2 has no finite points")
        return points
    raise DataError(f"{text}: no PointCloud2 message")


# --------------------------------------------------------------------------- registration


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
    from frontends.registration3d import se2_matrix  # noqa: PLC0415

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
    from frontends.registration3d import (GlobalConfig, RigidConfig, ZLockConfig, register_global,  # noqa: PLC0415
                                          register_rigid, register_zlock)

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
