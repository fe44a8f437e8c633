"""Planes of a 3D sweep (Achim, section 2): probabilistic region growing over voxel
shape features, and the RANSAC baseline the paper compares it with.

Region growing (``segment_planes``) works on the voxels of ``voxel_features``:

1. pick a random planar voxel that no plane holds yet (the seed);
2. draw two distances and two angles; they define two segments from the seed's
   centroid, lying in the seed's plane. The voxels holding the two endpoints must
   exist, be planar, be free, have a normal within ``seed_angle_deg`` of the
   seed's and a centroid within ``seed_offset`` of the seed's plane. Candidate seeds
   are tested a batch at a time (numpy over the batch), in draw order;
3. when the test passes, grow a region from the seed voxel, breadth first, a whole
   frontier per round: the 26 neighbours of every frontier voxel are looked up at
   once (searchsorted over the sorted packed voxel keys), and a neighbour joins when
   it is planar, free, its normal lies within ``grow_angle_deg`` of the region's
   running (count-weighted, sign-aligned) mean normal and its centroid within
   ``grow_distance`` of the region's plane, refitted each round from the members'
   pooled scatter;
4. a region of at least ``min_voxels`` voxels is a plane: its normal is the least
   eigenvector of the pooled scatter (the sum of every member's count-weighted second
   moment about the common centroid), not an average of the voxel normals;
5. stop after ``max_failures`` consecutive failed seeds (endpoint test failed, or the
   region was too small), when no free planar voxel is left, or at ``max_planes``;
6. planes that agree and lie at most ``merge_gap`` voxels apart (one surface split by a
   band of sparse, non-planar voxels) are merged and refitted.

Beyond the paper, ``grow_nonplanar`` lets the growth take non-planar voxels whose points
lie on the region's plane: a spinning laser's scanlines are ~3 deg apart, so beyond a few
metres a voxel often holds one scanline and is line-like, not planar (on flat() sweeps
this raises the points covered from ~77 % to ~88 %; benchmarks/bench_planes.py).

Normals point towards the sensor origin (0, 0, 0) of the input frame (``viewpoint``
when the input frame's origin is elsewhere, e.g. base_link on the floor).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from frontends.voxel_features import VoxelFeatures, pack_keys, voxel_keys

__all__ = ["Plane", "PlaneSegmentation", "RegionGrowConfig", "segment_planes", "ransac_planes",
           "plane_from_points", "PlaneQuality", "plane_quality", "coplanar_surfaces", "neighbour_lookup"]


@dataclass(frozen=True)
class Plane:
    """One segmented plane: points x on it satisfy normal . x + offset = 0 (frame of the input)."""

    normal: np.ndarray        # (3,) unit normal (sign: pointing towards the sensor origin)
    offset: float             # d in n . x + d = 0, metres
    centroid: np.ndarray      # (3,) mean of the plane's points
    n_points: int
    area: float               # m^2: number of voxels x voxel_size^2 (RANSAC: from its inliers' voxels)
    extent_min: np.ndarray    # (3,) axis-aligned bounds of its points
    extent_max: np.ndarray    # (3,)
    rms: float                # RMS point-to-plane residual of its points, metres
    voxels: np.ndarray        # (K,) rows of the VoxelFeatures it was grown from (empty for RANSAC)
    # (3, 3) population scatter of its points about the centroid (1/N sum (x-c)(x-c)^T);
    # its least eigenvalue is rms^2. Lets planes be merged or matched by their moments.
    scatter: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))


@dataclass(frozen=True)
class PlaneSegmentation:
    planes: list[Plane]       # largest first (region growing: most voxels; RANSAC: most inliers)
    labels: np.ndarray        # region growing: (M,) plane per voxel; RANSAC: (N,) per point; -1 none
    seconds: float            # wall time of the segmentation (not of the voxel features)
    seeds_tried: int = 0      # region growing: candidate seeds tested (RANSAC: planes tried)

    def point_labels(self, point_voxel: np.ndarray) -> np.ndarray:
        """Plane of every point, from a voxel labelling and VoxelFeatures.point_voxel."""
        pv = np.asarray(point_voxel)
        return np.where(pv >= 0, self.labels[np.maximum(pv, 0)], -1) if self.labels.size else np.full(pv.shape, -1)


class RegionGrowConfig(BaseModel):
    """Probabilistic region growing over planar voxels (angles in degrees, distances in metres)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    seed_min_distance: float = Field(0.3, gt=0, description="shortest of the two seed segments (m)")
    seed_max_distance: float = Field(0.75, gt=0, description="longest of the two seed segments (m)")
    seed_angle_deg: float = Field(10.0, gt=0, lt=90,
                                  description="endpoint voxels' normals within this of the seed's (deg)")
    seed_offset: float = Field(0.05, gt=0, description="endpoint voxels' centroids within this of the seed's plane (m)")
    grow_angle_deg: float = Field(10.0, gt=0, lt=90,
                                  description="a joining voxel's normal within this of the region's mean normal (deg)")
    grow_distance: float = Field(0.05, gt=0,
                                 description="a joining voxel's centroid within this of the region's plane (m)")
    grow_nonplanar: bool = Field(False, description="also grow over non-planar voxels (e.g. a single scanline "
                                 "far away, line-like) whose points lie on the region's plane; off: the paper's "
                                 "planar voxels only")
    nonplanar_rms: float = Field(0.02, gt=0, description="with grow_nonplanar: largest RMS spread of a non-planar "
                                 "voxel's points along the region's normal (m)")
    min_voxels: int = Field(6, ge=1, description="smallest region kept as a plane (voxels)")
    merge_gap: int = Field(2, ge=0, description="merge two planes that agree (grow angle and distance) and whose "
                           "voxels are at most this many voxels apart; 0: no merging (voxels)")
    max_failures: int = Field(100, ge=1, description="consecutive failed seeds that end the segmentation")
    max_planes: int = Field(256, ge=1, description="at most this many planes")
    seed_batch: int = Field(16, ge=1, description="candidate seeds tested together (numpy over the batch)")
    seed: int = Field(0, description="seed of the default random generator (when no rng is passed)")
    viewpoint: tuple[float, float, float] = Field((0.0, 0.0, 0.0),
                                                  description="normals point towards this point of the input "
                                                  "frame: the sensor origin (m)")


# 26-neighbourhood offsets and their packed-key differences: pack_keys is linear in the
# key (21 bits per biased coordinate), so packed(k + d) = packed(k) + packed_delta(d)
# whenever both keys are in range.
_OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                     if (i, j, k) != (0, 0, 0)], np.int64)
_PACK_DELTA = (_OFFSETS[:, 0] << 42) + (_OFFSETS[:, 1] << 21) + _OFFSETS[:, 2]


class neighbour_lookup:
    """Rows of voxels by packed key: np.searchsorted over the sorted packed keys."""

    def __init__(self, keys: np.ndarray):
        packed = pack_keys(np.asarray(keys, np.int64)) if len(keys) else np.zeros(0, np.int64)
        self.order = np.argsort(packed, kind="stable")
        self.sorted = packed[self.order]
        if self.sorted.size > 1 and (self.sorted[1:] == self.sorted[:-1]).any():
            raise ValueError("voxel keys are not unique (features split into groups?): "
                             "segment planes on features computed without groups")
        self.packed = packed

    def rows(self, packed_query: np.ndarray) -> np.ndarray:
        """Row of each packed key, -1 where no voxel has it."""
        q = np.asarray(packed_query, np.int64)
        if self.sorted.size == 0:
            return np.full(q.shape, -1, np.int64)
        i = np.searchsorted(self.sorted, q)
        i = np.minimum(i, self.sorted.size - 1)
        return np.where(self.sorted[i] == q, self.order[i], -1)

    def neighbours(self, rows: np.ndarray) -> np.ndarray:
        """(len(rows), 26) rows of the 26 neighbours of each voxel, -1 where absent."""
        return self.rows(self.packed[rows][:, None] + _PACK_DELTA[None, :])


def _least_eigvec(s: np.ndarray) -> tuple[np.ndarray, float]:
    w, v = np.linalg.eigh(s)
    return v[:, 0], max(float(w[0]), 0.0)


def _oriented(normal: np.ndarray, centroid: np.ndarray, viewpoint: np.ndarray | None = None
              ) -> tuple[np.ndarray, float]:
    """Unit normal pointing towards the viewpoint (default the origin): n . (v - c) >= 0,
    and its offset d = -n . c."""
    n = normal / np.linalg.norm(normal)
    v = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, float)
    if n @ (v - centroid) < 0:
        n = -n
    return n, -float(n @ centroid)


def _plane_basis(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit in-plane directions u, w per normal (B, 3)."""
    a = np.zeros_like(normals)
    use_y = np.abs(normals[:, 0]) > 0.9
    a[~use_y, 0] = 1.0
    a[use_y, 1] = 1.0
    u = np.cross(normals, a)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(normals, u)


def segment_planes(features: VoxelFeatures, config: RegionGrowConfig = RegionGrowConfig(),
                   rng: np.random.Generator | None = None) -> PlaneSegmentation:
    """Planes of a sweep by probabilistic region growing over its voxel features (see module doc)."""
    t0 = time.perf_counter()
    cfg = config
    if cfg.seed_max_distance < cfg.seed_min_distance:
        raise ValueError("seed_max_distance must be >= seed_min_distance")
    rng = np.random.default_rng(cfg.seed) if rng is None else rng
    f = features
    m = len(f)
    labels = np.full(m, -1, np.int64)
    if m == 0:
        return PlaneSegmentation([], labels, time.perf_counter() - t0)
    vs = f.voxel_size
    look = neighbour_lookup(f.keys)
    normals = f.normal
    mean = f.mean
    count = f.count.astype(float)
    planar = f.planar.copy()
    cos_seed = np.cos(np.radians(cfg.seed_angle_deg))
    cos_grow = np.cos(np.radians(cfg.grow_angle_deg))
    # label -1: free; -2: in the region being grown; >= 0: plane (renumbered at the end)
    pool = np.flatnonzero(planar)
    regions: list[np.ndarray] = []
    failures = tried = 0
    while pool.size and failures < cfg.max_failures and len(regions) < cfg.max_planes:
        b = min(cfg.seed_batch, cfg.max_failures - failures)
        seeds = pool[rng.integers(0, pool.size, b)]
        dist = rng.uniform(cfg.seed_min_distance, cfg.seed_max_distance, (b, 2))
        ang = rng.uniform(0.0, 2.0 * np.pi, (b, 2))
        n_s = normals[seeds]
        u, w = _plane_basis(n_s)
        direction = (np.cos(ang)[:, :, None] * u[:, None, :] + np.sin(ang)[:, :, None] * w[:, None, :])
        ends = mean[seeds][:, None, :] + dist[:, :, None] * direction          # (b, 2, 3), in the seed's plane
        ekeys = voxel_keys(ends.reshape(-1, 3), vs)
        try:
            erows = look.rows(pack_keys(ekeys)).reshape(b, 2)
        except ValueError:       # an endpoint beyond the packing range: no voxel there
            erows = np.full((b, 2), -1, np.int64)
        er = np.maximum(erows, 0)
        ok = (erows >= 0) & planar[er] & (labels[er] == -1)
        ok &= np.abs(np.einsum("bij,bj->bi", normals[er], n_s)) >= cos_seed
        ok &= np.abs(np.einsum("bij,bj->bi", mean[er] - mean[seeds][:, None, :], n_s)) <= cfg.seed_offset
        ok = ok.all(axis=1)
        passed = np.flatnonzero(ok)
        if passed.size == 0:
            failures += b
            tried += b
            continue
        first = int(passed[0])
        failures += first
        tried += first + 1
        region = _grow(int(seeds[first]), look, normals, mean, count, f.scatter, planar, labels,
                       cos_grow, cfg.grow_distance, cfg.nonplanar_rms if cfg.grow_nonplanar else None)
        if region.size >= cfg.min_voxels:
            labels[region] = len(regions)
            regions.append(region)
            failures = 0
            pool = pool[labels[pool] == -1]
        else:
            labels[region] = -1
            failures += 1
    if cfg.merge_gap > 0 and len(regions) > 1:
        regions = _merge(regions, labels, look, f, cos_grow, cfg.grow_distance, cfg.merge_gap)
    view = np.asarray(cfg.viewpoint, float)
    planes = [_region_plane(r, f, view) for r in regions]
    order = sorted(range(len(planes)), key=lambda i: (-planes[i].voxels.size, -planes[i].n_points))
    remap = np.full(len(planes) + 1, -1, np.int64)
    remap[np.array(order, np.int64)] = np.arange(len(order))
    return PlaneSegmentation([planes[i] for i in order], remap[labels], time.perf_counter() - t0, tried)


def _grow(seed: int, look: neighbour_lookup, normals, mean, count, scatter, planar, labels,
          cos_grow: float, max_dist: float, thin: float | None = None) -> np.ndarray:
    """Breadth-first region from ``seed``, one frontier per round; members get label -2.

    thin: also take non-planar voxels whose centroid passes the distance test and whose
    points' RMS spread along the region's normal is at most ``thin`` (their own normal
    means nothing, so they do not enter the mean normal)."""
    ref = mean[seed]
    n_ref = normals[seed]
    # running sums about the seed centroid ref: N, sum n (mu - ref), sum n (S + (mu-ref)(mu-ref)^T),
    # and the count-weighted, sign-aligned sum of normals
    members = [np.array([seed])]
    labels[seed] = -2
    n_tot = count[seed]
    s1 = np.zeros(3)
    s2 = count[seed] * scatter[seed]
    nsum = count[seed] * n_ref
    frontier = np.array([seed])
    while frontier.size:
        n_avg = nsum / np.linalg.norm(nsum)
        c = s1 / n_tot
        pn, _ = _least_eigvec(s2 / n_tot - np.outer(c, c))
        c_world = ref + c
        cand = look.neighbours(frontier).ravel()
        cand = np.unique(cand[cand >= 0])
        free = labels[cand] == -1
        cand = cand[free & planar[cand]] if thin is None else cand[free]
        if cand.size == 0:
            break
        pl = planar[cand]
        nc = normals[cand]
        dots = nc @ n_avg
        near = np.abs((mean[cand] - c_world) @ pn) <= max_dist
        flat = pl & (np.abs(dots) >= cos_grow) & near
        keep = flat
        if thin is not None:
            spread = np.einsum("i,kij,j->k", pn, scatter[cand], pn)
            keep = flat | (~pl & near & (spread <= thin * thin))
        frontier = cand[keep]
        if frontier.size == 0:
            break
        labels[frontier] = -2
        members.append(frontier)
        wts = count[frontier]
        dmu = mean[frontier] - ref
        n_tot += wts.sum()
        s1 += wts @ dmu
        s2 += np.einsum("k,kij->ij", wts, scatter[frontier]) + np.einsum("k,ki,kj->ij", wts, dmu, dmu)
        nsum += (count[cand[flat]] * np.sign(dots[flat])) @ nc[flat]
    return np.concatenate(members)


def _merge(regions: list[np.ndarray], labels: np.ndarray, look: neighbour_lookup, f: VoxelFeatures,
           cos_grow: float, max_dist: float, gap: int) -> list[np.ndarray]:
    """Union of planes split by a thin band of non-planar voxels (e.g. sparse ones far away).

    Two planes merge when their normals agree within the grow angle, each one's centroid
    lies within the grow distance of the other's plane, and some voxel of the smaller one
    has a voxel of the other within ``gap`` + 1 voxels (Chebyshev), looked up in the hash.
    Labels are rewritten to the merged numbering.
    """
    planes = [_region_plane(r, f) for r in regions]
    nrm = np.array([p.normal for p in planes])
    cen = np.array([p.centroid for p in planes])
    off = np.array([p.offset for p in planes])
    agree = np.abs(nrm @ nrm.T) >= cos_grow
    dist = np.abs(cen @ nrm.T + off[None, :])          # [i, j]: centroid of i to the plane of j
    agree &= (dist <= max_dist) & (dist.T <= max_dist)
    ii, jj = np.nonzero(np.triu(agree, 1))
    if ii.size == 0:
        return regions
    r = np.arange(-gap - 1, gap + 2)
    offs = np.array(np.meshgrid(r, r, r, indexing="ij")).reshape(3, -1).T
    offs = offs[np.any(offs != 0, axis=1)]
    delta = (offs[:, 0] << 42) + (offs[:, 1] << 21) + offs[:, 2]
    parent = list(range(len(regions)))

    def root(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for i, j in zip(ii.tolist(), jj.tolist()):          # few pairs: fragments of one surface
        a, b = (i, j) if regions[i].size <= regions[j].size else (j, i)
        near = look.rows(look.packed[regions[a]][:, None] + delta[None, :])
        hit = near[near >= 0]
        if (labels[hit] == b).any():
            ra, rb = root(a), root(b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([root(k) for k in range(len(regions))])
    uniq, new_id = np.unique(roots, return_inverse=True)
    merged = [np.concatenate([regions[k] for k in np.flatnonzero(new_id == u)]) for u in range(uniq.size)]
    for k, reg in enumerate(merged):
        labels[reg] = k
    return merged


def _region_plane(region: np.ndarray, f: VoxelFeatures, viewpoint: np.ndarray | None = None) -> Plane:
    """Plane of a region from the members' pooled scatter (count-weighted second moments)."""
    cnt = f.count[region].astype(float)
    n = cnt.sum()
    ref = f.mean[region[0]]
    dmu = f.mean[region] - ref
    c = (cnt @ dmu) / n
    s2 = (np.einsum("k,kij->ij", cnt, f.scatter[region]) + np.einsum("k,ki,kj->ij", cnt, dmu, dmu)) / n
    s = s2 - np.outer(c, c)
    s = 0.5 * (s + s.T)
    v, lam = _least_eigvec(s)
    centroid = ref + c
    normal, offset = _oriented(v, centroid, viewpoint)
    # bounds of the points, from the voxel moments: a voxel's points span about
    # mean +- sqrt(3) sigma per axis (uniform spread), clipped to the voxel's cube
    vs = f.voxel_size
    half = np.sqrt(3.0 * np.maximum(np.diagonal(f.scatter[region], axis1=1, axis2=2), 0.0))
    lo = np.maximum(f.mean[region] - half, f.keys[region] * vs)
    hi = np.minimum(f.mean[region] + half, (f.keys[region] + 1) * vs)
    return Plane(normal=normal, offset=offset, centroid=centroid, n_points=int(f.count[region].sum()),
                 area=float(region.size * vs * vs), extent_min=lo.min(axis=0), extent_max=hi.max(axis=0),
                 rms=float(np.sqrt(lam)), voxels=np.sort(region), scatter=s)


def plane_from_points(points: np.ndarray, voxel_size: float = 0.3, viewpoint: np.ndarray | None = None) -> Plane:
    """Least-squares (PCA) plane of a set of points, area from their distinct voxels; the
    normal points towards ``viewpoint`` (default the origin)."""
    pts = np.asarray(points, float)
    c = pts.mean(axis=0)
    d = pts - c
    s = d.T @ d / len(pts)
    v, lam = _least_eigvec(s)
    normal, offset = _oriented(v, c, viewpoint)
    n_vox = np.unique(pack_keys(voxel_keys(pts, voxel_size))).size
    return Plane(normal=normal, offset=offset, centroid=c, n_points=len(pts), area=float(n_vox * voxel_size ** 2),
                 extent_min=pts.min(axis=0), extent_max=pts.max(axis=0), rms=float(np.sqrt(lam)),
                 voxels=np.zeros(0, np.int64), scatter=s)


def ransac_planes(points: np.ndarray, *, distance: float = 0.03, max_planes: int = 12, min_points: int = 500,
                  iterations: int = 1000, voxel_size: float = 0.3, seed: int | None = 0,
                  viewpoint: Sequence[float] = (0.0, 0.0, 0.0)) -> PlaneSegmentation:
    """Baseline: open3d's RANSAC ``segment_plane`` repeatedly on the raw points, removing
    each plane's inliers, until ``max_planes`` planes or a plane of fewer than
    ``min_points`` inliers. Each plane is refitted (PCA) to its inliers; labels are per
    point, normals towards ``viewpoint`` (the sensor origin). ``seed`` seeds open3d's
    generator (None: leave it); open3d 0.20 runs the RANSAC iterations on several threads,
    so the inlier sets still vary slightly from run to run."""
    import open3d as o3d  # noqa: PLC0415  (heavy: only the baseline needs it)

    t0 = time.perf_counter()
    pts = np.asarray(points, float)
    labels = np.full(len(pts), -1, np.int64)
    if seed is not None:
        o3d.utility.random.seed(int(seed))
    remaining = np.arange(len(pts))
    found: list[tuple[Plane, np.ndarray]] = []
    tried = 0
    while len(found) < max_planes and remaining.size >= max(min_points, 3):
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[remaining]))
        _, inl = pcd.segment_plane(distance_threshold=distance, ransac_n=3, num_iterations=iterations)
        tried += 1
        inl = np.asarray(inl, np.int64)
        if inl.size < min_points:
            break
        idx = remaining[inl]
        found.append((plane_from_points(pts[idx], voxel_size, np.asarray(viewpoint, float)), idx))
        keep = np.ones(remaining.size, bool)
        keep[inl] = False
        remaining = remaining[keep]
    # most inliers first (the area of a thin slice of noise left over a big plane can be large)
    found.sort(key=lambda pi: -pi[0].n_points)
    for i, (_, idx) in enumerate(found):
        labels[idx] = i
    return PlaneSegmentation([p for p, _ in found], labels, time.perf_counter() - t0, tried)


# ----------------------------------------------------------------------------- quality


@dataclass(frozen=True)
class PlaneQuality:
    """Segmented planes against ground-truth faces (per-point, in the truth frame).

    truth_points[g]: points of the sweep on true face g; coverage[g]: share of them in the
    one segmented plane covering most of them (nan when the face has too few points);
    fragments[g]: segmented planes matched to g. For segmented plane j: match[j] its true
    face (most of its points' face, -1 when most lie on none), purity[j] the share of its
    points on that face, angle_deg[j] / offset_err[j] its normal / offset error against it.
    With join_coplanar the true "faces" are coplanar_surfaces (surface_of_face maps them).
    """

    truth_points: np.ndarray
    coverage: np.ndarray
    fragments: np.ndarray
    match: np.ndarray
    purity: np.ndarray
    angle_deg: np.ndarray
    offset_err: np.ndarray
    surface_of_face: np.ndarray | None = None   # truth index (surface) of each given face

    @property
    def seen(self) -> np.ndarray:
        return ~np.isnan(self.coverage)


def _face(t: Any) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    if isinstance(t, dict):
        vals = (t["normal"], t["offset"], t["bbox_min"], t["bbox_max"])
    elif hasattr(t, "normal"):
        vals = (t.normal, t.offset, t.bbox_min, t.bbox_max)
    else:
        vals = tuple(t)
    n, d, lo, hi = vals
    n = np.asarray(n, float)
    scale = np.linalg.norm(n)
    return n / scale, float(d) / scale, np.asarray(lo, float), np.asarray(hi, float)


def coplanar_surfaces(truth: Sequence[Any], gap: float = 0.05) -> np.ndarray:
    """Surface id of every true face: coplanar faces (same normal and offset) whose boxes
    touch (within ``gap``) are one surface, e.g. a wall on both sides of a door and the
    lintel above it, which no segmentation could (or should) tell apart."""
    faces = [_face(x) for x in truth]
    parent = list(range(len(faces)))

    def root(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for i, (ni, di, loi, hii) in enumerate(faces):
        for j in range(i + 1, len(faces)):
            nj, dj, loj, hij = faces[j]
            if ni @ nj > 1 - 1e-9 and abs(di - dj) < 1e-6 and np.all(np.maximum(loj - hii, loi - hij) <= gap):
                ri, rj = root(i), root(j)
                parent[max(ri, rj)] = min(ri, rj)
    return np.unique([root(k) for k in range(len(faces))], return_inverse=True)[1].reshape(-1)


def plane_quality(points: np.ndarray, point_labels: np.ndarray, planes: Sequence[Plane], truth: Sequence[Any],
                  *, pose: np.ndarray | None = None, tolerance: float = 0.05, margin: float = 0.05,
                  min_truth_points: int = 200, join_coplanar: float | None = 0.05,
                  min_extent: float = 0.0) -> PlaneQuality:
    """Coverage of the true faces and purity / angle / offset error of the segmented planes.

    points (N, 3) and planes in the sensor frame, point_labels (N,) plane per point (-1 none);
    truth: faces with normal, offset (n . x + d = 0), bbox_min, bbox_max in the truth frame
    (objects, dicts or tuples); pose (4, 4) the sensor in the truth frame (None: identity).
    A point lies on a face when within ``tolerance`` of its plane and ``margin`` of its box
    (the nearest such face when several qualify). With ``join_coplanar`` (a gap in metres)
    touching coplanar faces count as one true plane (coplanar_surfaces); the per-truth
    arrays are then per surface. A true plane counts as seen (has a coverage) when it has
    ``min_truth_points`` points and its box's second largest side is ``min_extent`` or more
    (a 4 cm table edge or a 2 cm board is no plane at 0.3 m voxels; its points still count
    against the purity of planes that take them).
    """
    pts = np.asarray(points, float)
    lab = np.asarray(point_labels, np.int64)
    T = np.eye(4) if pose is None else np.asarray(pose, float)
    R, t = T[:3, :3], T[:3, 3]
    world = pts @ R.T + t
    faces = [_face(x) for x in truth]
    g = len(faces)
    best = np.full(len(pts), np.inf)
    gt = np.full(len(pts), -1, np.int64)
    for k, (n, d, lo, hi) in enumerate(faces):      # loop over faces, numpy over points
        r = np.abs(world @ n + d)
        inside = (r <= tolerance) & np.all((world >= lo - margin) & (world <= hi + margin), axis=1) & (r < best)
        gt[inside] = k
        best[inside] = r[inside]
    surf = np.arange(g)
    lo_all = np.array([x[2] for x in faces]).reshape(-1, 3)
    hi_all = np.array([x[3] for x in faces]).reshape(-1, 3)
    if join_coplanar is not None and g:
        surf = coplanar_surfaces(truth, join_coplanar)
        first = np.unique(surf, return_index=True)[1]
        faces = [faces[k] for k in first]
        g = len(faces)
        gt = np.where(gt >= 0, surf[np.maximum(gt, 0)], -1)
    size = np.zeros(g)
    for k in range(g):
        members = surf == k
        side = np.sort(hi_all[members].max(axis=0) - lo_all[members].min(axis=0))
        size[k] = side[1]
    np_ = len(planes)
    truth_points = np.bincount(gt[gt >= 0], minlength=g)
    # joint histogram (segmented plane, true face), -1 of either as the last row / column
    joint = np.zeros((np_ + 1, g + 1), np.int64)
    np.add.at(joint, (np.where(lab >= 0, lab, np_), np.where(gt >= 0, gt, g)), 1)
    match = np.full(np_, -1, np.int64)
    purity = np.full(np_, np.nan)
    angle = np.full(np_, np.nan)
    off = np.full(np_, np.nan)
    for j, pl in enumerate(planes):
        row = joint[j]
        tot = row.sum()
        if tot == 0:
            continue
        k = int(np.argmax(row[:g])) if g else -1
        if k < 0 or row[k] == 0:         # none of its points on a true face
            purity[j] = 0.0
            continue
        match[j] = k
        purity[j] = row[k] / tot
        n, d, _, _ = faces[k]
        n_s = R.T @ n                    # the true plane in the sensor frame
        d_s = d + n @ t
        if n_s @ pl.normal < 0:
            n_s, d_s = -n_s, -d_s
        angle[j] = np.degrees(np.arccos(np.clip(n_s @ pl.normal, -1.0, 1.0)))
        off[j] = abs(pl.offset - d_s)
    coverage = np.full(g, np.nan)
    fragments = np.zeros(g, np.int64)
    for k in range(g):
        fragments[k] = int((match == k).sum())
        if truth_points[k] >= min_truth_points and size[k] >= min_extent:
            mine = np.flatnonzero(match == k)
            coverage[k] = joint[mine, k].max() / truth_points[k] if mine.size else 0.0
    return PlaneQuality(truth_points, coverage, fragments, match, purity, angle, off, surf)
