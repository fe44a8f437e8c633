"""Rigid 3D registration of two clouds: voxel surfels, then GICP on the points.

The surfel match (frontends/ct_match.py with one trajectory sample per cloud) is fast and
has a wide basin (coarse-to-fine voxels) but is only as precise as 0.3 m voxel
statistics allow where the scene is not made of planes (trees, clutter: the nodding-laser
scans). Open3D's generalized ICP on the points then finishes from it.

register_global (the end of this file) needs no guess: FPFH + RANSAC / FGR hypotheses,
point-to-plane ICP, and a verdict (success, reason) from checks a wrong pose fails.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from frontends.ct_match import CTMatchConfig, CTMatchResult, TimedCloud, match_sweeps
from proto.factors import RelativePoseFactor
from proto.se2 import adjoint, between, compose, inverse, tangent_to_world, wrap

__all__ = ["RigidConfig", "RigidResult", "register_rigid", "point_to_plane_rms", "register_gicp",
           "OdometryNoise", "ZLockConfig", "ZLockResult", "register_zlock", "project_se2", "se2_matrix",
           "odometry_covariance_se2"]


class RigidConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    surfels: CTMatchConfig = CTMatchConfig(
        ground=False, samples_per_sweep=1, max_points=100_000,
        schedule=((1.0, 1.5), (0.6, 0.9), (0.3, 0.45), (0.3, 0.3), (0.3, 0.2)))
    refine: bool = True
    gicp_distance: float = Field(0.1, gt=0, description="m: GICP correspondence distance")
    gicp_iterations: int = Field(30, ge=1)
    voxel_down: float = Field(0.0, ge=0, description="m: downsample before GICP (0 = all points)")


@dataclass
class RigidResult:
    transform: np.ndarray        # 4x4: cloud b's frame in cloud a's frame
    surfel: CTMatchResult        # the surfel stage (covariance, degeneracy, pairs)
    gicp_fitness: float          # share of b's points with a correspondence (nan without refine)
    gicp_rmse: float             # m
    seconds: float


def register_rigid(a: np.ndarray, b: np.ndarray, guess: np.ndarray, config: RigidConfig | None = None) -> RigidResult:
    """Pose of cloud b (N, 3) in cloud a's frame, from the initial guess (4x4)."""
    cfg = config or RigidConfig()
    t0 = time.perf_counter()
    ca = TimedCloud(np.asarray(a, float), np.zeros(len(a), np.int64), np.array([0.0]))
    cb = TimedCloud(np.asarray(b, float), np.zeros(len(b), np.int64), np.array([1.0]))
    m = match_sweeps(ca, np.eye(4)[None], cb, np.asarray(guess, float)[None], cfg.surfels)
    T = m.relative if m.pairs else np.asarray(guess, float)
    fitness = rmse = float("nan")
    if cfg.refine:
        import open3d as o3d  # only here: the surfel stage needs no open3d

        reg = o3d.pipelines.registration
        pa, pb = (o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(p, float))) for p in (a, b))
        if cfg.voxel_down > 0:
            pa, pb = pa.voxel_down_sample(cfg.voxel_down), pb.voxel_down_sample(cfg.voxel_down)
        r = reg.registration_generalized_icp(pb, pa, cfg.gicp_distance, T,
                                             reg.TransformationEstimationForGeneralizedICP(),
                                             reg.ICPConvergenceCriteria(max_iteration=cfg.gicp_iterations))
        T, fitness, rmse = np.asarray(r.transformation), float(r.fitness), float(r.inlier_rmse)
    return RigidResult(T, m, fitness, rmse, time.perf_counter() - t0)


def point_to_plane_rms(reference: np.ndarray, cloud: np.ndarray, transform: np.ndarray, *, k: int = 10,
                       max_distance: float = 0.1) -> tuple[float, float]:
    """RMS distance of ``cloud`` (moved by transform) to the local planes of ``reference``
    (PCA of k neighbours, planar ones only), over points with a neighbour within
    max_distance; and the share of points that had one (the overlap the RMS is over)."""
    from scipy.spatial import cKDTree

    moved = np.asarray(cloud, float) @ transform[:3, :3].T + transform[:3, 3]
    d, j = cKDTree(reference).query(moved, k=k)
    near = d[:, 0] < max_distance
    nb = reference[j[near]]
    mu = nb.mean(axis=1)
    centred = nb - mu[:, None]
    w, v = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred))
    planar = w[:, 1] > 4.0 * w[:, 0]
    r = np.einsum("ni,ni->n", moved[near] - mu, v[:, :, 0])[planar]
    return float(np.sqrt(np.mean(r ** 2))) if r.size else float("nan"), float(near.mean())


# --------------------------------------------------------------------------- z-locked (SE(2)) registration
#
# The seed (sec. 5.3.1) locks z by zeroing the third row of GICP's 4x4 before applying it:
# the upper-left block keeps GICP's roll and pitch (x and y of every point still move with
# z, and the block is no rotation any more) and x, y, yaw were estimated with three extra,
# free degrees of freedom. Here the estimate lives in SE(2) from the start: Gauss-Newton on
# GICP's point-to-distribution cost (Segal et al. 2009, the cost open3d minimizes) over
# (x, y, yaw) only, so z, roll and pitch are exactly zero by construction, the result is the
# optimum of the planar problem, and its Hessian is the covariance's information directly.
# The loop the issue names (a few 6-DoF open3d GICP iterations, project, restart) is
# method="project": its fixed point is where a 6-DoF step has no planar part (the planar
# part of the unconstrained optimum, not the planar optimum), it settles into 2-cycles that
# need a rule to stop, and it takes about twice as long. On floor-dominated turntable scans
# both agree to a few tenths of a millimetre, tilted table or not: the floor holds roll and
# pitch (benchmarks/bench_registration.py).


class OdometryNoise(BaseModel):
    """Project 88's stepper odometry (seed sec. 6.1.1) for a turn-drive-turn move, plus slip."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    linear: float = Field(0.005, ge=0, description="1 sigma share of the distance driven (seed: below 0.482 %)")
    angular: float = Field(0.007, ge=0, description="1 sigma share of each turn (seed: below 0.723 %)")
    slip_xy: float = Field(0.03, ge=0, description="m, 1 sigma per move and axis: wheel slip, bumps")
    slip_theta: float = Field(float(np.radians(2.0)), ge=0, description="rad, 1 sigma per move: wheel slip")


class ZLockConfig(BaseModel):
    """Registration of two scans of a robot on a flat floor (z up, floor at z = 0 in both frames)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    max_correspondence_distance: tuple[float, ...] = Field(
        (0.5, 0.25, 0.1), min_length=1,
        description="m, one Gauss-Newton stage per distance, coarse to fine: a 3 deg slip moves a wall "
                    "3 m away by 16 cm, the last stage is what fitness and the covariance use")
    iterations: int = Field(30, ge=1, description="per stage (method 'project': GICP rounds per stage)")
    tolerance: float = Field(1e-5, gt=0, description="a stage has converged when its step is below this (m; rad)")
    voxel_down: float = Field(0.05, ge=0, description="m: both clouds thinned to one point per voxel (0 = all)")
    neighbours: int = Field(20, ge=5, description="k nearest neighbours for each point's normal (GICP's 20)")
    epsilon: float = Field(1e-3, gt=0, lt=1, description="GICP's plane regularization: covariance diag(eps, 1, 1)")
    floor_normal_z: float = Field(
        0.9, gt=0, le=1, description="source points whose normal has |n_z| above this (floor, table tops) "
                                     "carry no x, y, yaw and are left out of the SE(2) estimate")
    method: Literal["se2", "project"] = Field(
        "se2", description="se2: Gauss-Newton in (x, y, yaw) on GICP's cost; project: open3d 6-DoF GICP in "
                           "short runs, each projected to SE(2) and restarted from there")
    project_iterations: int = Field(3, ge=1, description="method 'project': 6-DoF GICP iterations per run")
    smaller_to_larger: bool = Field(True, description="register the smaller cloud to the larger, invert back "
                                                      "(seed sec. 5.3.3: the search cost follows the source)")
    min_fitness: float = Field(0.3, ge=0, le=1, description="gate: share of source points with a correspondence")
    max_rmse: float = Field(0.03, gt=0, description="gate, m: point-to-plane RMS over the correspondences")
    min_pairs: int = Field(100, ge=3, description="gate: correspondences of non-horizontal source points")
    max_sigma_xy: float = Field(0.05, gt=0, description="gate, m: larger position sigma means degenerate")
    max_sigma_theta: float = Field(float(np.radians(1.0)), gt=0, description="gate, rad: same for yaw")
    max_odometry_nees: float | None = Field(
        100.0, gt=0, description="gate: the registration's distance from the guess, squared in the odometry "
                                 "covariance (about 10 sigma); catches a plausible fit at the wrong place "
                                 "(a similar room, a symmetric corridor). 30 (5 sigma) refused right fits "
                                 "after long drives in the exploration benchmark (NEES 30-43). None: off")
    covariance: Literal["gicp", "open3d"] = Field(
        "gicp", description="gicp: inverse Gauss-Newton Hessian of the SE(2) cost, times its residual "
                            "variance; open3d: get_information_matrix_from_point_clouds (point-to-point, "
                            "6x6) marginalized to (x, y, yaw): blind to sliding along walls")
    covariance_scale: float = Field(
        2.5, gt=0, description="multiplies the covariance: neighbouring residuals share their normals and "
                               "sampling, so they are not independent. 2.5 brings the mean NEES of the 'gicp' "
                               "covariance to 3 on 30 synthetic room pairs (tests/test_registration_zlock.py, "
                               "seeds 100-129) and keeps it at 2.2-3.5 on other rooms and rendered flats; the "
                               "'open3d' one would need 5 to 25 depending on the scene")
    odometry: OdometryNoise = OdometryNoise()


@dataclass
class ZLockResult:
    delta: np.ndarray          # (x, y, theta): the source's pose in the target's frame (odometry if rejected)
    covariance: np.ndarray     # 3x3 in the source's tangent (gtsam Pose2: x, y, theta)
    used_odometry: bool
    reason: str                # why the registration was rejected ("" if it was not)
    registered: np.ndarray     # (x, y, theta) the registration found, kept even when rejected
    converged: bool
    fitness: float             # share of the registered cloud's points with a correspondence
    rmse: float                # m, point-to-plane over those correspondences
    pairs: int                 # correspondences in the SE(2) estimate (non-horizontal points)
    iterations: int
    swapped: bool              # the target was registered to the source and the result inverted
    seconds: float

    @property
    def transform(self) -> np.ndarray:
        """4x4 on the floor: maps source points into the target's frame."""
        return se2_matrix(self.delta)

    def factor(self, from_key: int, to_key: int) -> RelativePoseFactor:
        """from_key is the target scan, to_key the source scan."""
        kind, source = ("odometry", "odometry") if self.used_odometry else ("scan", "zlock_gicp")
        return RelativePoseFactor(from_key, to_key, np.array(self.delta, float), np.array(self.covariance, float),
                                  kind, source=source)


def se2_matrix(pose) -> np.ndarray:
    """(x, y, theta) -> 4x4 rotation about z and translation in the floor plane."""
    x, y, th = (float(v) for v in pose)
    c, s = np.cos(th), np.sin(th)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = x, y
    return T


def project_se2(T: np.ndarray) -> np.ndarray:
    """The planar part of a 4x4: yaw of the rotation's projection onto z (the closest planar
    rotation in the Frobenius sense: atan2(R10 - R01, R00 + R11)), x and y of the
    translation; z, roll and pitch dropped."""
    T = np.asarray(T, float)
    return np.array([T[0, 3], T[1, 3], np.arctan2(T[1, 0] - T[0, 1], T[0, 0] + T[1, 1])])


def odometry_covariance_se2(delta, noise: OdometryNoise) -> np.ndarray:
    """Covariance (to_key's tangent) of a move delta driven as turn, straight line, turn
    (the seed's robot turns on the spot): each turn's error is angular x its angle, the
    line's linear x its length; the first turn's error swings the line sideways."""
    x, y, th = (float(v) for v in delta)
    d = float(np.hypot(x, y))
    t1 = float(np.arctan2(y, x)) if d > 1e-9 else 0.0
    t2 = float(wrap(th - t1))
    c1, s1 = np.cos(t1), np.sin(t1)
    J = np.array([[-d * s1, c1, 0.0], [d * c1, s1, 0.0], [1.0, 0.0, 1.0]])   # d(x, y, th) / d(t1, d, t2)
    motion = J @ np.diag([(noise.angular * t1) ** 2, (noise.linear * d) ** 2, (noise.angular * t2) ** 2]) @ J.T
    B = tangent_to_world(th)
    slip = np.diag([noise.slip_xy ** 2, noise.slip_xy ** 2, noise.slip_theta ** 2])
    return B.T @ motion @ B + slip


@dataclass
class _Prepared:
    points: np.ndarray       # (N, 3) after downsampling
    normals: np.ndarray      # (N, 3)
    cov: np.ndarray          # (N, 3, 3) GICP's regularized covariance (unitless plane model)
    pcd: object              # the open3d cloud (points and normals)


def _prepare(points: np.ndarray, cfg: ZLockConfig) -> _Prepared:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float).reshape(-1, 3)))
    if cfg.voxel_down > 0:
        pcd = pcd.voxel_down_sample(cfg.voxel_down)
    if len(pcd.points) >= 3:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(cfg.neighbours))
    pts = np.asarray(pcd.points)
    n = np.asarray(pcd.normals) if pcd.has_normals() else np.zeros_like(pts)
    # R diag(eps, 1, 1) R^T with R taking e1 to the normal: open3d's (and GICP's) plane covariance
    cov = np.eye(3) - (1.0 - cfg.epsilon) * np.einsum("ni,nj->nij", n, n)
    return _Prepared(pts, n, cov, pcd)


@dataclass
class _Normal:
    H: np.ndarray            # 3x3 Gauss-Newton information in (x, y, theta), right tangent
    g: np.ndarray            # gradient
    cost: float              # sum of squared Mahalanobis residuals
    pairs: int


def _normal_equations(src: _Prepared, use: np.ndarray, tgt: _Prepared, tree, pose, distance: float) -> _Normal:
    """GICP's cost sum d^T (C_t + R C_s R^T)^-1 d over nearest-neighbour pairs of the source
    points ``use`` at pose, linearized in the pose's right tangent (x, y, theta)."""
    s = src.points[use]
    c, sn = np.cos(pose[2]), np.sin(pose[2])
    R = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
    moved = s @ R.T + [pose[0], pose[1], 0.0]
    dist, j = tree.query(moved, distance_upper_bound=distance)
    ok = np.isfinite(dist)
    if ok.sum() < 3:
        return _Normal(np.zeros((3, 3)), np.zeros(3), 0.0, int(ok.sum()))
    i, j = np.flatnonzero(ok), j[ok]
    d = moved[i] - tgt.points[j]
    W = np.linalg.inv(tgt.cov[j] + R @ src.cov[use][i] @ R.T)
    J = np.empty((len(i), 3, 3))
    J[:, :, :2] = R[:, :2]                                         # d moved / d (x, y) in the source's axes
    J[:, :, 2] = np.stack([-s[i, 1], s[i, 0], np.zeros(len(i))], 1) @ R.T   # d moved / d theta
    WJ = W @ J
    H = np.einsum("nki,nkj->ij", J, WJ)
    g = np.einsum("nki,nk->i", WJ, d)
    return _Normal(H, g, float(np.einsum("ni,nij,nj->", d, W, d)), len(i))


def _estimate_se2(src: _Prepared, use, tgt: _Prepared, tree, guess, cfg: ZLockConfig) -> tuple[np.ndarray, bool, int]:
    pose, total, converged = np.array(guess, float), 0, False
    for distance in cfg.max_correspondence_distance:
        converged = False
        for _ in range(cfg.iterations):
            total += 1
            ne = _normal_equations(src, use, tgt, tree, pose, distance)
            if ne.pairs < 3:
                return pose, False, total
            try:
                step = -np.linalg.solve(ne.H, ne.g)
            except np.linalg.LinAlgError:
                return pose, False, total
            pose = compose(pose, step)
            if np.max(np.abs(step)) < cfg.tolerance:
                converged = True
                break
    return pose, converged, total


def _estimate_project(src: _Prepared, tgt: _Prepared, guess, cfg: ZLockConfig) -> tuple[np.ndarray, bool, int]:
    import open3d as o3d

    reg = o3d.pipelines.registration
    est = reg.TransformationEstimationForGeneralizedICP(cfg.epsilon)
    crit = reg.ICPConvergenceCriteria(max_iteration=cfg.project_iterations)
    pose, total, converged = np.array(guess, float), 0, False
    for distance in cfg.max_correspondence_distance:
        converged, back = False, None
        for _ in range(cfg.iterations):
            total += 1
            r = reg.registration_generalized_icp(src.pcd, tgt.pcd, distance, se2_matrix(pose), est, crit)
            new = project_se2(np.asarray(r.transformation))
            # project-and-restart can settle into a 2-cycle (two correspondence sets taking
            # turns, ~1e-5 apart): back where it was two runs ago counts as converged
            done = np.max(np.abs(between(pose, new))) < cfg.tolerance or (
                back is not None and np.max(np.abs(between(back, new))) < cfg.tolerance)
            back, pose = pose, new
            if done:
                converged = True
                break
    return pose, converged, total


def _open3d_covariance(src: _Prepared, tgt: _Prepared, pose, distance: float, rmse: float) -> np.ndarray:
    """open3d's point-to-point information (left tangent about the target's origin, unit
    variance per coordinate) inverted, its (tx, ty, rz) block taken (= marginalizing rx, ry,
    tz), moved to the pose's right tangent, times rmse^2 / 3. Its translation block is the
    pair count times identity whatever the geometry: a corridor looks as certain along as across."""
    import open3d as o3d

    info = o3d.pipelines.registration.get_information_matrix_from_point_clouds(
        src.pcd, tgt.pcd, distance, se2_matrix(pose))
    cov6 = np.linalg.pinv(info)
    idx = [3, 4, 2]
    left = cov6[np.ix_(idx, idx)] * (rmse ** 2 / 3.0 if np.isfinite(rmse) else 1.0)
    A = np.linalg.inv(adjoint(pose))
    return A @ left @ A.T


def _fit_quality(src: _Prepared, tgt: _Prepared, tree, pose, distance: float) -> tuple[float, float]:
    """Share of all source points with a target point within distance, and the
    point-to-plane RMS (target normals) over them."""
    if not len(src.points):
        return 0.0, float("nan")
    c, s = np.cos(pose[2]), np.sin(pose[2])
    moved = src.points @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) + [pose[0], pose[1], 0.0]
    dist, j = tree.query(moved, distance_upper_bound=distance)
    ok = np.isfinite(dist)
    if not ok.any():
        return 0.0, float("nan")
    r = np.einsum("ni,ni->n", moved[ok] - tgt.points[j[ok]], tgt.normals[j[ok]])
    return float(ok.mean()), float(np.sqrt(np.mean(r ** 2)))


def _gate(cfg: ZLockConfig, converged: bool, fitness: float, rmse: float, pairs: int, cov: np.ndarray,
          pose: np.ndarray, guess: np.ndarray, odometry_cov: np.ndarray) -> str:
    if pairs < cfg.min_pairs:
        return f"{pairs} non-horizontal correspondences < {cfg.min_pairs} (featureless)"
    if not converged:
        return "not converged"
    if fitness < cfg.min_fitness:
        return f"fitness {fitness:.2f} < {cfg.min_fitness}"
    if not np.isfinite(rmse) or rmse > cfg.max_rmse:
        return f"rmse {rmse * 1000:.1f} mm > {cfg.max_rmse * 1000:.1f} mm"
    if not np.all(np.isfinite(cov)):
        return "degenerate (singular information)"
    sxy = float(np.sqrt(max(np.linalg.eigvalsh(cov[:2, :2])[-1], 0.0)))
    sth = float(np.sqrt(max(cov[2, 2], 0.0)))
    if sxy > cfg.max_sigma_xy or sth > cfg.max_sigma_theta:
        return f"degenerate (sigma {sxy * 100:.1f} cm, {np.degrees(sth):.2f} deg)"
    if cfg.max_odometry_nees is not None:
        e = between(guess, pose)            # the correction, in the guess's tangent (first order)
        nees = float(e @ np.linalg.solve(odometry_cov, e))
        if nees > cfg.max_odometry_nees:
            return f"{nees:.0f} odometry NEES from the guess > {cfg.max_odometry_nees:.0f}"
    return ""


def _register_one_way(source, target, guess, cfg: ZLockConfig):
    """(pose, covariance, converged, fitness, rmse, pairs, iterations) of source in target's frame."""
    from scipy.spatial import cKDTree

    src, tgt = _prepare(source, cfg), _prepare(target, cfg)
    use = np.flatnonzero(np.abs(src.normals[:, 2]) <= cfg.floor_normal_z)
    if len(use) < cfg.min_pairs or len(tgt.points) < 3:
        return np.array(guess, float), np.full((3, 3), np.nan), False, 0.0, float("nan"), len(use), 0
    tree = cKDTree(tgt.points)
    if cfg.method == "se2":
        pose, converged, its = _estimate_se2(src, use, tgt, tree, guess, cfg)
    else:
        pose, converged, its = _estimate_project(src, tgt, guess, cfg)
    final = cfg.max_correspondence_distance[-1]
    ne = _normal_equations(src, use, tgt, tree, pose, final)
    fitness, rmse = _fit_quality(src, tgt, tree, pose, final)
    if cfg.covariance == "open3d":
        cov = _open3d_covariance(src, tgt, pose, final, rmse)
    else:
        try:
            # residual variance from the fit: one effective residual per pair (GICP's plane
            # weights make the in-plane components ~1/eps weaker than the normal one)
            cov = np.linalg.inv(ne.H) * ne.cost / max(ne.pairs - 3, 1)
        except np.linalg.LinAlgError:
            cov = np.full((3, 3), np.nan)
    return pose, cov * cfg.covariance_scale, converged, fitness, rmse, ne.pairs, its


def register_zlock(source: np.ndarray, target: np.ndarray, guess_se2, config: ZLockConfig | None = None, *,
                   odometry_delta=None) -> ZLockResult:
    """Pose (x, y, theta) of the source scan in the target scan's frame, both (N, 3) with z up
    and the floor at z = 0, from the odometry guess; odometry (with its covariance) instead
    when the registration fails its gates.

    odometry_delta: the move odometry measured since the target was scanned, for the
    odometry covariance (fallback and gate). Default: the guess itself, which is that move
    when the target is the previous scan; pass it when the target is a map (the guess is
    then a map pose, not a move)."""
    cfg = config or ZLockConfig()
    t0 = time.perf_counter()
    guess = np.asarray(guess_se2, float)
    odo_cov = odometry_covariance_se2(guess if odometry_delta is None else odometry_delta, cfg.odometry)
    swapped = cfg.smaller_to_larger and len(source) > len(target)
    if swapped:
        pose, cov, conv, fit, rmse, pairs, its = _register_one_way(target, source, inverse(guess), cfg)
        A = adjoint(pose)            # T exp(xi) inverted is exp(-xi) T^-1: Ad(T) takes it to T^-1's right tangent
        pose, cov = inverse(pose), A @ cov @ A.T
    else:
        pose, cov, conv, fit, rmse, pairs, its = _register_one_way(source, target, guess, cfg)
    reason = _gate(cfg, conv, fit, rmse, pairs, cov, pose, guess, odo_cov)
    if reason:
        delta, cov_out = guess, odo_cov
    else:
        delta, cov_out = pose, 0.5 * (cov + cov.T)
    return ZLockResult(np.array(delta, float), cov_out, bool(reason), reason, np.array(pose, float), conv, fit,
                       rmse, pairs, its, swapped, time.perf_counter() - t0)


def register_gicp(source: np.ndarray, target: np.ndarray, guess: np.ndarray,
                  distances: tuple[float, ...] = (0.01, 0.005, 0.002), iterations: int = 50,
                  voxel: float = 0.0, neighbours: int = 20):
    """6-DoF open3d GICP of source onto target from guess (4x4), one run per correspondence
    distance, coarse to fine. Returns (4x4 source -> target, fitness, inlier RMSE)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    clouds = []
    for p in (source, target):
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(p, float).reshape(-1, 3)))
        if voxel > 0:
            pcd = pcd.voxel_down_sample(voxel)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(neighbours))
        clouds.append(pcd)
    T, r = np.asarray(guess, float), None
    for d in distances:
        r = reg.registration_generalized_icp(clouds[0], clouds[1], d, T,
                                             reg.TransformationEstimationForGeneralizedICP(),
                                             reg.ICPConvergenceCriteria(max_iteration=iterations))
        T = np.asarray(r.transformation)
    return T, float(r.fitness), float(r.inlier_rmse)
