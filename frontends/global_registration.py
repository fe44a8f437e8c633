"""6-DoF registration of two clouds without a guess (``zenloc register``): FPFH + RANSAC / FGR
hypotheses, each refined by point-to-plane ICP, the best scored in terms a wrong answer
cannot score well on, and reported as failed when it is doubtful. Every length is a
multiple of the clouds' own point spacing."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["GlobalConfig", "GlobalResult", "CloudQuality", "Hypothesis", "Candidate", "point_spacing",
           "register_global"]


# How it works
#
# ``zenloc register`` from the identity used to run register_rigid from it: GICP within
# 0.1 m on a 15 cm bunny takes every point as a correspondence, slides into whatever
# minimum is nearest and reports fitness 1.000 at that distance, right or wrong.
# register_global starts from global estimates instead, refines each and says how good the
# best is in terms a wrong answer cannot score well on. Every length is a multiple of the
# clouds' own point spacing (median nearest-neighbour distance), nothing is fitted to one
# object's size.
#
#   1. both clouds thinned to ``work_points`` (voxel grid) and to ``coarse_points``;
#      normals with consistent signs (_orient_normals): FPFH is not invariant to a normal's
#      sign, and with open3d's unoriented normals 1-2 % of bun000 -> bun090's nearest
#      feature matches were right (open3d's RANSAC found the pose in 3 of 24 runs), with
#      oriented ones 10-13 % (24 of 24);
#   2. FPFH at each of ``feature_voxels`` (x spacing); RANSAC (``ransac_seeds`` runs) and
#      FGR on them, for the source's features as they are and as they would be with every
#      normal negated (the viewer on the other side: _flipped, no recomputation): one
#      hypothesis per run, plus the identity (or the given starts);
#   3. every hypothesis refined by point-to-plane ICP on the coarse clouds, the results
#      grouped (poses within ``same_pose``), the best of each group (up to ``candidates``)
#      refined again on the work clouds;
#   4. each candidate scored at a tight inlier distance (1.5 spacings): the share of either
#      cloud within it of the other, how sharp the contact is (of the points within
#      ``region`` inlier distances of the other cloud, the share within one: surfaces that
#      cross or hover score low), the point-to-plane RMS; the best score (two-sided overlap
#      x sharpness) wins;
#   5. gates: overlap, sharpness, RMS, the runner-up (the best distinct candidate's score
#      relative to the best's), the agreement (how many hypotheses landed on the best) and
#      how well the pose is held (its covariance as a displacement of the source's points).


class GlobalConfig(BaseModel):
    """register_global. Lengths are multiples of the point spacing (the larger of the two
    work clouds' median nearest-neighbour distance) unless they say m."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    work_points: int = Field(20_000, ge=500, description="both clouds thinned on a voxel grid to about this many "
                                                         "points for the final refinement and the score")
    coarse_points: int = Field(3_000, ge=200, description="the same for refining the hypotheses")
    feature_voxels: tuple[float, ...] = Field((5.0, 8.0), description="x spacing: FPFH voxel sizes, one feature "
                                              "set and its RANSAC / FGR runs each; () = no global search")
    feature_points: int = Field(6_000, ge=100, description="a feature voxel grows until a cloud has at most this "
                                                           "many points (large clouds: time)")
    normal_radius: float = Field(4.0, gt=0, description="x spacing: normals of the work clouds (max 30 neighbours)")
    feature_radius: float = Field(5.0, gt=0, description="x feature voxel: FPFH radius (max 100 neighbours)")
    ransac_seeds: int = Field(1, ge=0, description="RANSAC runs per feature voxel and normal sign (seeds seed, "
                                                   "seed + 1, ...)")
    ransac_iterations: int = Field(20_000, ge=100)
    ransac_confidence: float = Field(0.999, gt=0, lt=1)
    fgr: bool = Field(True, description="one FGR (fast global registration) run per feature voxel as well")
    identity: bool = Field(True, description="refine the identity as well (when no starts are given)")
    coarse_distances: tuple[float, ...] = Field((4.0, 2.0, 1.0), min_length=1,
                                                description="x the coarse clouds' spacing: ICP correspondence "
                                                            "distances for every hypothesis, coarse to fine")
    refine_distances: tuple[float, ...] = Field((4.0, 2.0), min_length=1,
                                                description="x spacing: ICP distances of a candidate on the work "
                                                            "clouds")
    iterations: int = Field(30, ge=1, description="ICP iterations per coarse distance at most")
    refine_iterations: int = Field(10, ge=1, description="ICP iterations per refine distance at most (a candidate "
                                                         "starts within a coarse spacing)")
    tolerance: float = Field(0.01, gt=0, description="x spacing: an ICP run has converged when its step moves "
                                                     "the source's points less than this (RMS)")
    final_distance: float | None = Field(None, gt=0, description="m: replaces the last refine distance "
                                                                 "(zenloc register --max-distance)")
    candidates: int = Field(4, ge=1, description="groups of refined hypotheses refined again and scored")
    refine_share: float = Field(0.5, ge=0, le=1, description="groups whose score on the coarse clouds is below "
                                                             "this share of the best group's are not refined "
                                                             "again (nor count for the runner-up)")
    inlier_distance: float = Field(1.5, gt=0, description="x spacing: a point is explained within this of the "
                                                          "other cloud (or noise_factor x the surfaces' "
                                                          "thickness, when that is larger)")
    noise_factor: float = Field(5.0, gt=0, description="x the surface thickness (median RMS off the local plane)")
    region: float = Field(3.0, gt=1, description="x inlier distance: the contact zone of the sharpness")
    same_pose: float = Field(2.0, gt=0, description="x spacing (of the clouds compared): two poses are one "
                                                    "solution when they move the source's points less than "
                                                    "this apart (RMS)")
    min_overlap: float = Field(0.2, ge=0, le=1, description="gate: share of the source and of the target within "
                                                           "the inlier distance of the other (from a given start: "
                                                           "of either; a source that covers a small part of the "
                                                           "target may fit it in more places than one)")
    min_sharpness: float = Field(0.75, ge=0, le=1, description="gate: of the points within region of the other "
                                                             "cloud, the share within the inlier distance")
    max_rmse: float = Field(0.35, gt=0, description="gate, x inlier distance: point-to-plane RMS over the "
                                                   "inliers (uniform in the band: 0.58)")
    min_agreement: int = Field(2, ge=1, description="gate: hypotheses that land on the best (global search "
                                                    "only: a single start agrees with itself)")
    max_runner_up: float = Field(0.7, gt=0, le=1, description="gate: the best distinct candidate's score "
                                                             "over the best's")
    covariance_block: float = Field(20.0, gt=0, description="x spacing: cells whose residuals the sandwich "
                                                            "covariance takes as correlated")
    covariance_scale: float = Field(5.0, gt=0, description="multiplies the sandwich covariance: errors correlate "
                                                           "beyond a cell too (a scanner's calibration); 5 brings "
                                                           "the mean NEES on the 6 ordered bunny pairs (against "
                                                           "bun.conf, itself a registration) from 32 to 6.5")
    max_sigma: float = Field(1.0, gt=0, description="gate, x spacing: the pose's largest 1-sigma uncertainty as "
                                                    "an RMS displacement of the source's points (sliding)")
    seed: int = 0


@dataclass
class CloudQuality:
    """How well a pose explains two clouds, at a distance a wrong pose cannot satisfy."""

    spacing: float              # m: the point spacing the distances are multiples of
    inlier_distance: float      # m
    overlap_source: float       # share of the (thinned) source within inlier_distance of the target
    overlap_target: float       # the same for the target
    sharpness: float            # of the points within region x inlier_distance of the other cloud, share within 1
    rmse: float                 # m: point-to-plane (target normals) over the source's inliers
    inliers: int                # source points within inlier_distance

    @property
    def overlap(self) -> float:
        """The two-sided overlap."""
        return 0.5 * (self.overlap_source + self.overlap_target)

    @property
    def score(self) -> float:
        """What candidates are ranked by: the two-sided overlap times the sharpness (a
        surface lying on the other from the wrong side overlaps two thirds as much as the
        right pose on a synthetic terrain, but at 56 % sharpness, against 95 %)."""
        return self.overlap * self.sharpness

    def as_dict(self) -> dict:
        return {"spacing": self.spacing, "inlier_distance": self.inlier_distance,
                "overlap_source": self.overlap_source, "overlap_target": self.overlap_target,
                "sharpness": self.sharpness, "rmse": self.rmse, "inliers": self.inliers}


@dataclass
class Hypothesis:
    origin: str                 # "ransac 5 seed 0", "fgr 8 flipped", "identity", a given start's name
    start: np.ndarray           # 4x4 before refinement
    refined: np.ndarray         # 4x4 after the coarse refinement
    score: float                # its score (CloudQuality.score) on the coarse clouds
    candidate: int              # the candidate it landed on (index into GlobalResult.candidates), -1: none


@dataclass
class Candidate:
    transform: np.ndarray       # 4x4 after the refinement on the work clouds
    quality: CloudQuality
    support: int                # hypotheses that landed on it


@dataclass
class GlobalResult:
    transform: np.ndarray       # 4x4: maps source points into the target's frame (the best candidate)
    success: bool
    reason: str                 # why it failed ("" if it did not)
    quality: CloudQuality       # the best candidate's
    agreement: int              # hypotheses that landed on the best candidate
    runner_up: float            # the best distinct candidate's score over the best's (0: none)
    sigma: float                # m: the pose's largest 1-sigma uncertainty, as an RMS displacement of the source
    hypotheses: list[Hypothesis]
    candidates: list[Candidate]
    covariance: np.ndarray      # 6x6 (rx, ry, rz, x, y, z), left tangent about the target's origin
    icp_fitness: float          # the final ICP's share of source points with a correspondence (at its distance)
    icp_rmse: float             # m, its point-to-plane RMS
    seconds: float


@dataclass
class _Level:
    points: np.ndarray
    normals: np.ndarray         # with consistent signs (_orient_normals)
    pcd: object                 # open3d cloud with those normals
    tree: object                # cKDTree of points
    spacing: float              # m, median nearest-neighbour distance


@dataclass
class _Cloud:
    work: _Level
    coarse: _Level
    thickness: float            # m, median RMS distance of a work point's 10 neighbours from their plane


def point_spacing(points: np.ndarray, sample: int = 2000, seed: int = 0) -> float:
    """Median nearest-neighbour distance of a cloud (over a sample of its points)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, float)
    if len(pts) < 2:
        return float("nan")
    idx = np.random.default_rng(seed).choice(len(pts), min(sample, len(pts)), replace=False)
    d, _ = cKDTree(pts).query(pts[idx], k=2)
    return float(np.median(d[:, 1]))


def _thin(pcd, target_points: int, spacing: float):
    """pcd on a voxel grid coarse enough for about target_points (unchanged when it has fewer)."""
    n = len(pcd.points)
    if n <= target_points:
        return pcd
    voxel = spacing * np.sqrt(n / target_points)   # a surface: points go as 1 / voxel^2
    out = pcd
    for _ in range(6):
        out = pcd.voxel_down_sample(voxel)
        if len(out.points) <= 1.2 * target_points:
            break
        voxel *= np.sqrt(len(out.points) / target_points)
    return out


def _level(pcd, seed: int) -> _Level:
    from scipy.spatial import cKDTree

    pts = np.asarray(pcd.points)
    return _Level(pts, np.asarray(pcd.normals), pcd, cKDTree(pts), point_spacing(pts, seed=seed))


def _prepare_cloud(points: np.ndarray, cfg: GlobalConfig) -> _Cloud:
    import open3d as o3d

    pts = np.asarray(points, float).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) < 20:
        raise ValueError(f"a cloud of {len(pts)} points cannot be registered")
    pcd = _thin(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)), cfg.work_points, point_spacing(pts))
    work = np.asarray(pcd.points)
    spacing = point_spacing(work, seed=cfg.seed)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.normal_radius * spacing, max_nn=30))
    pcd.normals = o3d.utility.Vector3dVector(_orient_normals(work, np.asarray(pcd.normals)))
    fine = _level(pcd, cfg.seed)
    coarse_pcd = _thin(pcd, cfg.coarse_points, spacing)
    coarse_pcd.normalize_normals()
    # surface thickness: RMS of 10 neighbours off their plane (curvature included)
    idx = np.random.default_rng(cfg.seed).choice(len(work), min(2000, len(work)), replace=False)
    _, j = fine.tree.query(work[idx], k=min(10, len(work)))
    nb = work[j] - work[j].mean(axis=1, keepdims=True)
    lam = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", nb, nb) / nb.shape[1])[:, 0]
    return _Cloud(fine, _level(coarse_pcd, cfg.seed), float(np.sqrt(max(np.median(lam), 0.0))))


def _orient_normals(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Normals with consistent signs, as FPFH needs them (its angles change with the signs).
    A scan from one viewpoint (its normals, turned into one hemisphere, have a mean of
    length 0.5 or more: a cos-weighted hemisphere gives 0.67) points them at the viewer
    (the mean); anything else (a 360 degree scan from inside, a merged cloud) away from the
    centroid. Which way the viewer is stays open: the matching tries both global signs."""
    n = np.array(normals, float)
    axis = np.linalg.eigh(n.T @ n)[1][:, -1]
    for _ in range(2):
        mean = (n * np.sign(n @ axis)[:, None]).mean(axis=0)
        axis = mean / max(np.linalg.norm(mean), 1e-12)
    if np.linalg.norm(mean) >= 0.5:
        n[n @ axis < 0] *= -1.0
    else:
        n[np.einsum("ij,ij->i", n, points - points.mean(axis=0)) < 0] *= -1.0
    return n


def _flipped(fpfh: np.ndarray) -> np.ndarray:
    """FPFH (N, 33) of the same points with every normal negated: its first and third
    11-bin histograms (two signed angles) are mirrored, the second is unchanged."""
    out = fpfh.copy()
    out[:, 0:11] = fpfh[:, 10::-1]
    out[:, 22:33] = fpfh[:, 32:21:-1]
    return out


def _features(level: _Level, voxel: float, cfg: GlobalConfig):
    import open3d as o3d

    down = level.pcd.voxel_down_sample(voxel)
    for _ in range(5):
        if len(down.points) <= cfg.feature_points:
            break
        voxel *= np.sqrt(len(down.points) / cfg.feature_points)
        down = level.pcd.voxel_down_sample(voxel)
    down.normalize_normals()
    feat = o3d.pipelines.registration.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.feature_radius * voxel, max_nn=100))
    return down, feat, voxel


def _global_hypotheses(src: _Cloud, tgt: _Cloud, spacing: float, cfg: GlobalConfig) -> list[tuple[str, np.ndarray]]:
    import open3d as o3d

    reg = o3d.pipelines.registration
    out = []
    for k in cfg.feature_voxels:
        (ds, fs, vs), (dt, ft, vt) = (_features(c.work, k * spacing, cfg) for c in (src, tgt))
        voxel = max(vs, vt)
        for sign, feat in (("", fs), (" flipped", reg.Feature())):
            if sign:    # the source's viewer on the other side: the same features, mirrored
                feat.data = np.ascontiguousarray(_flipped(np.asarray(fs.data).T).T)
            for s in range(cfg.ransac_seeds):
                o3d.utility.random.seed(cfg.seed + s)
                r = reg.registration_ransac_based_on_feature_matching(
                    ds, dt, feat, ft, True, 1.5 * voxel, reg.TransformationEstimationPointToPoint(False), 3,
                    [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                     reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
                    reg.RANSACConvergenceCriteria(cfg.ransac_iterations, cfg.ransac_confidence))
                out.append((f"ransac {k:g}{sign} seed {cfg.seed + s}", np.asarray(r.transformation)))
            if cfg.fgr:
                r = reg.registration_fgr_based_on_feature_matching(
                    ds, dt, feat, ft, reg.FastGlobalRegistrationOption(maximum_correspondence_distance=1.5 * voxel))
                out.append((f"fgr {k:g}{sign}", np.asarray(r.transformation)))
    return out


def _icp(src: _Level, tgt: _Level, T: np.ndarray, distances, iterations: int, tolerance: float):
    """Point-to-plane ICP (target normals) of src onto tgt from T (4x4), one Gauss-Newton
    run per correspondence distance, coarse to fine; a run ends when its step moves the
    source's points less than ``tolerance`` (m, RMS). Returns (T, share of src points
    with a correspondence at the last distance, their point-to-plane RMS)."""
    from scipy.spatial.transform import Rotation

    T = np.array(T, float)
    pts = src.points
    centre = pts.mean(axis=0)
    radius2 = float(np.mean(np.sum((pts - centre) ** 2, axis=1)))
    fit, rmse = 0.0, float("nan")
    for d in distances:
        for _ in range(iterations):
            moved = pts @ T[:3, :3].T + T[:3, 3]
            dist, j = tgt.tree.query(moved, distance_upper_bound=d)
            ok = np.isfinite(dist)
            fit = float(ok.mean())
            if ok.sum() < 6:
                return T, fit, float("nan")
            # about the moved source's centroid: rotation and translation steps decouple better
            c = moved[ok].mean(axis=0)
            q, n = moved[ok] - c, tgt.normals[j[ok]]
            r = np.einsum("ni,ni->n", moved[ok] - tgt.points[j[ok]], n)
            rmse = float(np.sqrt(np.mean(r ** 2)))
            J = np.hstack([np.cross(q, n), n])
            H = J.T @ J
            try:
                xi = -np.linalg.solve(H + 1e-12 * np.trace(H) * np.eye(6), J.T @ r)
            except np.linalg.LinAlgError:
                return T, fit, rmse
            R = Rotation.from_rotvec(xi[:3]).as_matrix()
            step = np.eye(4)
            step[:3, :3] = R
            step[:3, 3] = c + xi[3:] - R @ c          # rotate about c, then translate
            T = step @ T
            if np.sqrt(xi[:3] @ xi[:3] * radius2 + xi[3:] @ xi[3:]) < tolerance:
                break
    return T, fit, rmse


def _quality(src: _Level, tgt: _Level, T: np.ndarray, tau: float, region: float) -> CloudQuality:
    from scipy.spatial import cKDTree

    moved = src.points @ T[:3, :3].T + T[:3, 3]
    big = region * tau
    ds, js = tgt.tree.query(moved, distance_upper_bound=big)
    dt, _ = cKDTree(moved).query(tgt.points, distance_upper_bound=big)
    in_s, in_t = ds < tau, dt < tau
    near = int(np.isfinite(ds).sum() + np.isfinite(dt).sum())
    sharp = float((in_s.sum() + in_t.sum()) / near) if near else 0.0
    rmse = float("nan")
    if in_s.any():
        r = np.einsum("ni,ni->n", moved[in_s] - tgt.points[js[in_s]], tgt.normals[js[in_s]])
        rmse = float(np.sqrt(np.mean(r ** 2)))
    return CloudQuality(max(src.spacing, tgt.spacing), tau, float(in_s.mean()), float(in_t.mean()), sharp, rmse,
                        int(in_s.sum()))


def _pose_distance(A: np.ndarray, B: np.ndarray, mean: np.ndarray, second: np.ndarray) -> float:
    """RMS distance between the source's points moved by A and by B (closed form from the
    points' mean and second moment)."""
    D, d = A[:3, :3] - B[:3, :3], A[:3, 3] - B[:3, 3]
    return float(np.sqrt(max(np.trace(D @ second @ D.T) + 2.0 * d @ (D @ mean) + d @ d, 0.0)))


def _sandwich_covariance(src: _Level, tgt: _Level, T: np.ndarray, tau: float, block: float) -> np.ndarray:
    """Point-to-plane covariance of the pose (left tangent about the target's origin,
    rotation first) that does not take neighbouring residuals as independent: H^-1 (sum
    over cells of g_c g_c^T) H^-1, g_c the gradient J^T r summed over a cubic cell of
    ``block`` m (the cluster-robust 'sandwich': residuals within a cell may be correlated
    in any way, cells are independent)."""
    moved = src.points @ T[:3, :3].T + T[:3, 3]
    d, j = tgt.tree.query(moved, distance_upper_bound=tau)
    ok = np.isfinite(d)
    if ok.sum() < 12:
        return np.full((6, 6), np.nan)
    q, n = moved[ok], tgt.normals[j[ok]]
    r = np.einsum("ni,ni->n", q - tgt.points[j[ok]], n)
    J = np.hstack([np.cross(q, n), n])                  # d r / d (omega, v) of exp(xi) applied on the left
    _, label = np.unique(np.floor(q / block).astype(np.int64), axis=0, return_inverse=True)
    g = np.zeros((int(label.max()) + 1, 6))
    np.add.at(g, label.ravel(), J * r[:, None])
    try:
        Hi = np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return np.full((6, 6), np.nan)
    cov = Hi @ (g.T @ g) @ Hi
    return 0.5 * (cov + cov.T)


def register_global(source: np.ndarray, target: np.ndarray, config: GlobalConfig | None = None, *,
                    starts=()) -> GlobalResult:
    """Pose of ``source`` (N, 3) in ``target``'s frame without an initial guess: global
    hypotheses (FPFH + RANSAC / FGR) and the identity, each refined by point-to-plane ICP,
    the best kept and gated (``success``, ``reason``). ``starts``: (name, 4x4) pairs refined
    as hypotheses instead of the identity; with ``feature_voxels=()`` the only ones (a
    local refinement, gated but for the agreement)."""
    cfg = config or GlobalConfig()
    t0 = time.perf_counter()
    src, tgt = _prepare_cloud(source, cfg), _prepare_cloud(target, cfg)
    spacing = max(src.work.spacing, tgt.work.spacing)
    coarse_spacing = max(src.coarse.spacing, tgt.coarse.spacing)
    noise = cfg.noise_factor * max(src.thickness, tgt.thickness)
    tau = max(cfg.inlier_distance * spacing, noise)
    tau_c = max(cfg.inlier_distance * coarse_spacing, noise)
    if cfg.feature_voxels:
        import open3d as o3d  # its RANSAC warns about few mutual matches: they are expected here

        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            hypotheses = _global_hypotheses(src, tgt, spacing, cfg)
    else:
        hypotheses = []
    given = [(name, np.asarray(T, float)) for name, T in starts]
    starts = hypotheses + given
    if not given and (cfg.identity or not starts):
        starts.append(("identity", np.eye(4)))
    mean, second = src.work.points.mean(axis=0), src.work.points.T @ src.work.points / len(src.work.points)

    def dist(A, B):
        return _pose_distance(A, B, mean, second)

    # every hypothesis refined on the coarse clouds (a start next to an earlier one: once)
    hyps: list[Hypothesis] = []
    coarse = [k * coarse_spacing for k in cfg.coarse_distances]
    for origin, T0 in starts:
        twin = next((h for h in hyps if dist(h.start, T0) < cfg.same_pose * coarse_spacing), None)
        if twin is not None:
            hyps.append(Hypothesis(origin, T0, twin.refined, twin.score, -1))
            continue
        T, _, _ = _icp(src.coarse, tgt.coarse, T0, coarse, cfg.iterations, cfg.tolerance * coarse_spacing)
        hyps.append(Hypothesis(origin, T0, T, _quality(src.coarse, tgt.coarse, T, tau_c, cfg.region).score, -1))
    # grouped; the best of each group refined on the work clouds, the groups that land together merged
    groups: list[list[int]] = []
    for i in sorted(range(len(hyps)), key=lambda i: -hyps[i].score):
        same = cfg.same_pose * coarse_spacing
        g = next((g for g in groups if dist(hyps[g[0]].refined, hyps[i].refined) < same), None)
        g.append(i) if g is not None else groups.append([i])
    fine = [k * spacing for k in cfg.refine_distances]
    if cfg.final_distance is not None:
        fine[-1] = cfg.final_distance
    cands: list[Candidate] = []
    fits: list[tuple[float, float]] = []
    top = hyps[groups[0][0]].score
    for n, g in enumerate(groups):
        # the coarse clouds' looser inlier distance flatters wrong poses: only the work clouds' scores compare
        if n >= cfg.candidates or hyps[g[0]].score < cfg.refine_share * top:
            continue
        T, fit, rmse = _icp(src.work, tgt.work, hyps[g[0]].refined, fine, cfg.refine_iterations,
                            cfg.tolerance * spacing)
        k = next((k for k, c in enumerate(cands) if dist(c.transform, T) < cfg.same_pose * spacing), None)
        if k is None:
            k = len(cands)
            cands.append(Candidate(T, _quality(src.work, tgt.work, T, tau, cfg.region), 0))
            fits.append((fit, rmse))
        cands[k].support += len(g)
        for i in g:
            hyps[i].candidate = k
    best = max(range(len(cands)), key=lambda k: cands[k].quality.score)
    c = cands[best]
    others = [o.quality.score for k, o in enumerate(cands) if k != best]
    runner = max(others) / c.quality.score if others and c.quality.score > 0 else 0.0
    cov = cfg.covariance_scale * _sandwich_covariance(src.work, tgt.work, c.transform, tau,
                                                      cfg.covariance_block * spacing)
    sigma = _displacement_sigma(src.work.points @ c.transform[:3, :3].T + c.transform[:3, 3], cov)
    reason = _global_gate(cfg, c.quality, c.support, runner, len(hyps), bool(cfg.feature_voxels), cov, sigma)
    return GlobalResult(c.transform, not reason, reason, c.quality, c.support, runner, sigma, hyps, cands, cov,
                        fits[best][0], fits[best][1], time.perf_counter() - t0)


def _displacement_sigma(moved: np.ndarray, cov: np.ndarray) -> float:
    """The pose's largest 1-sigma uncertainty as the RMS displacement of the (moved) source
    points: sqrt of the largest eigenvalue of M cov, M = mean J^T J, J = [-[q]x, I]."""
    if not np.all(np.isfinite(cov)):
        return float("inf")
    q = moved
    M = np.zeros((6, 6))
    S = q.T @ q / len(q)                      # mean q q^T
    m = q.mean(axis=0)
    # [q]x^T [q]x = |q|^2 I - q q^T; -[q]x^T = [q]x
    M[:3, :3] = np.trace(S) * np.eye(3) - S
    cross_m = np.array([[0.0, -m[2], m[1]], [m[2], 0.0, -m[0]], [-m[1], m[0], 0.0]])
    M[:3, 3:] = cross_m
    M[3:, :3] = cross_m.T
    M[3:, 3:] = np.eye(3)
    return float(np.sqrt(max(np.max(np.linalg.eigvals(M @ cov).real), 0.0)))


def _global_gate(cfg: GlobalConfig, q: CloudQuality, agreement: int, runner: float, n: int, global_search: bool,
                 cov: np.ndarray, sigma: float) -> str:
    mm = q.inlier_distance * 1000
    over = min(q.overlap_source, q.overlap_target) if global_search else max(q.overlap_source, q.overlap_target)
    if over < cfg.min_overlap:
        which = ("source" if q.overlap_source <= q.overlap_target else "target") if global_search else "clouds"
        return (f"low overlap: {100 * over:.0f} % of the {which} within {mm:.3g} mm of the other "
                f"(< {100 * cfg.min_overlap:.0f} %)")
    if q.sharpness < cfg.min_sharpness:
        return (f"loose contact: {100 * q.sharpness:.0f} % of the points near the other cloud are within "
                f"{mm:.3g} mm (< {100 * cfg.min_sharpness:.0f} %)")
    if not np.isfinite(q.rmse) or q.rmse > cfg.max_rmse * q.inlier_distance:
        return f"residuals too wide: RMSE {q.rmse * 1000:.3g} mm > {cfg.max_rmse * mm:.3g} mm"
    if runner > cfg.max_runner_up:
        return f"two distinct solutions score alike (the runner-up scores {100 * runner:.0f} % of the best)"
    if global_search and agreement < cfg.min_agreement:
        return f"hypotheses disagree: {agreement} of {n} land on the best (< {cfg.min_agreement})"
    if not np.all(np.isfinite(cov)):
        return "degenerate (singular information)"
    if sigma > cfg.max_sigma * q.spacing:
        return (f"poorly constrained: 1-sigma {sigma * 1000:.3g} mm of the source's points (> "
                f"{cfg.max_sigma:g} spacing, {cfg.max_sigma * q.spacing * 1000:.3g} mm): it may slide")
    return ""
