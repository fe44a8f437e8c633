"""The plane map a sweep robot localizes on: planes placed in the map frame, merged where they
are one surface, sorted into walls and floors/ceilings/tables (see frontends/plane_localize.py)."""


from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from frontends.matching import UNINFORMATIVE
from frontends.planes import Plane
from proto.se2 import wrap

__all__ = ["PlaneMapConfig", "PlaneMap", "PlaneLocalizeResult", "place_plane", "merge_planes", "plane_from_face"]


# -- planes ------------------------------------------------------------------------------------

def _rotation(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(8, 3) corners of an axis-aligned box."""
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def place_plane(plane: Plane, pose) -> Plane:
    """A plane seen from a robot at pose (x, y, theta) on the floor, in the pose's parent frame.

    The extent is the box around the moved extent's corners (exact along a wall's length).
    """
    R = _rotation(float(pose[2]))
    t = np.array([pose[0], pose[1], 0.0], float)
    n = R @ plane.normal
    corners = _box_corners(plane.extent_min, plane.extent_max) @ R.T + t
    return replace(plane, normal=n, offset=float(plane.offset - n @ t), centroid=R @ plane.centroid + t,
                   extent_min=corners.min(axis=0), extent_max=corners.max(axis=0))


def _extent_area(normal: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Area of a planar patch filling its box: sum over axes of |n_k| x the box face across k
    (exact for a rectangle whose box is tight, whatever its heading)."""
    size = np.maximum(np.asarray(hi, float) - lo, 0.0)
    faces = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]])
    return float(np.abs(normal) @ faces)


def plane_from_face(normal, offset: float, bbox_min, bbox_max, n_points: int = 1000, rms: float = 0.0) -> Plane:
    """A Plane from a ground-truth face (n . x + d = 0 and its axis-aligned box)."""
    n = np.asarray(normal, float)
    n = n / np.linalg.norm(n)
    lo, hi = np.asarray(bbox_min, float), np.asarray(bbox_max, float)
    mid = 0.5 * (lo + hi)
    centroid = mid - (n @ mid + offset) * n
    return Plane(n, float(offset), centroid, int(n_points), _extent_area(n, lo, hi), lo, hi, float(rms),
                 np.zeros(0, np.int64))


def merge_planes(planes: Sequence[Plane], angle: float, distance: float, gap: float) -> list[Plane]:
    """One plane per physical plane: those whose normals agree within ``angle``, whose centroids
    lie within ``distance`` of each other's plane and whose boxes overlap (grown by ``gap``) are
    merged, transitively; the merge is point-weighted, its box the union."""
    planes = list(planes)
    if len(planes) < 2:
        return planes
    N = np.array([p.normal for p in planes])
    D = np.array([p.offset for p in planes])
    C = np.array([p.centroid for p in planes])
    lo = np.array([p.extent_min for p in planes])
    hi = np.array([p.extent_max for p in planes])
    dist = np.abs(N @ C.T + D[:, None])                  # [i, j]: centroid j to plane i
    adj = ((N @ N.T >= np.cos(angle)) & (dist <= distance) & (dist.T <= distance)
           & np.all((lo[:, None] - gap <= hi[None]) & (lo[None] - gap <= hi[:, None]), axis=2))
    count, label = connected_components(csr_matrix(adj), directed=False)
    out = []
    for k in range(count):
        rows = np.flatnonzero(label == k)
        if len(rows) == 1:
            out.append(planes[rows[0]])
            continue
        w = np.array([max(planes[i].n_points, 1) for i in rows], float)
        n = (w[:, None] * N[rows]).sum(axis=0)
        n /= np.linalg.norm(n)
        c = (w[:, None] * C[rows]).sum(axis=0) / w.sum()
        box_lo, box_hi = lo[rows].min(axis=0), hi[rows].max(axis=0)
        # Sweeps see the same patch again and again: the area is at most the box's.
        area = min(sum(planes[i].area for i in rows), _extent_area(n, box_lo, box_hi))
        rms = float(np.sqrt((w * np.array([planes[i].rms for i in rows]) ** 2).sum() / w.sum()))
        out.append(Plane(n, float(-n @ c), c, int(w.sum()), area, box_lo, box_hi, rms, np.zeros(0, np.int64)))
    out.sort(key=lambda p: -p.area)
    return out


def _kinds(planes: Sequence[Plane], vertical_tol: float, horizontal_tol: float, min_area: float):
    """Rows of the walls (|n_z| <= sin vertical_tol) and flats (|n_z| >= cos horizontal_tol)."""
    if not planes:
        return np.zeros(0, int), np.zeros(0, int)
    nz = np.abs(np.array([p.normal[2] for p in planes]))
    big = np.array([p.area >= min_area for p in planes])
    return (np.flatnonzero(big & (nz <= np.sin(vertical_tol))),
            np.flatnonzero(big & (nz >= np.cos(horizontal_tol))))


@dataclass(frozen=True)
class _Walls:
    """Vertical planes as oriented 2D lines nu . p + delta = 0, extent [s0, s1] along u = rot90(nu)."""

    nu: np.ndarray          # (K, 2) unit
    delta: np.ndarray       # (K,)
    phi: np.ndarray         # (K,) heading of nu
    centroid: np.ndarray    # (K, 2)
    s0: np.ndarray          # (K,)
    s1: np.ndarray          # (K,)
    z0: np.ndarray          # (K,) height extent
    z1: np.ndarray
    area: np.ndarray        # (K,)
    sigma_d: np.ndarray     # (K,) offset sigma (m)
    sigma_a: np.ndarray     # (K,) heading sigma (rad)
    source: np.ndarray      # (K,) row in the plane list

    def __len__(self) -> int:
        return len(self.delta)

    @property
    def u(self) -> np.ndarray:
        return np.column_stack([-self.nu[:, 1], self.nu[:, 0]])

    def ends(self) -> tuple[np.ndarray, np.ndarray]:
        """(K, 2) end points of each wall's extent on its line."""
        foot = -self.delta[:, None] * self.nu
        return foot + self.s0[:, None] * self.u, foot + self.s1[:, None] * self.u

    def flipped(self) -> "_Walls":
        """The same lines with the other orientation (for maps whose normals have no side)."""
        return replace(self, nu=-self.nu, delta=-self.delta, phi=wrap(self.phi + np.pi), s0=-self.s1, s1=-self.s0)

    @staticmethod
    def concat(a: "_Walls", b: "_Walls") -> "_Walls":
        return _Walls(*(np.concatenate([getattr(a, f), getattr(b, f)]) for f in a.__dataclass_fields__))


def _walls(planes: Sequence[Plane], rows: np.ndarray, plane_sigma: float = 0.0, angle_sigma: float = 0.0) -> _Walls:
    P = [planes[i] for i in rows]
    if not P:
        z = np.zeros(0)
        return _Walls(np.zeros((0, 2)), z, z, np.zeros((0, 2)), z, z, z, z, z, z, z, np.zeros(0, int))
    n = np.array([p.normal for p in P])
    c = np.array([p.centroid for p in P])
    lo = np.array([p.extent_min for p in P])
    hi = np.array([p.extent_max for p in P])
    norm = np.linalg.norm(n[:, :2], axis=1)
    nu = n[:, :2] / norm[:, None]
    # the line where the plane cuts its centroid's height
    delta = (np.array([p.offset for p in P]) + n[:, 2] * c[:, 2]) / norm
    u = np.column_stack([-nu[:, 1], nu[:, 0]])
    # a segment's box projects onto its own direction exactly: min/max over the 4 xy corners
    cx = np.stack([lo[:, 0], hi[:, 0], lo[:, 0], hi[:, 0]], axis=1)
    cy = np.stack([lo[:, 1], lo[:, 1], hi[:, 1], hi[:, 1]], axis=1)
    s = u[:, :1] * cx + u[:, 1:] * cy
    s0, s1 = s.min(axis=1), s.max(axis=1)
    npts = np.maximum([p.n_points for p in P], 1).astype(float)
    rms = np.array([p.rms for p in P])
    length = np.maximum(s1 - s0, 0.1)
    # Offset: the points' own noise plus what no single sweep sees (map error, segmentation
    # bias); heading: a line of length L fit to n points of noise rms, plus a floor, plus the
    # offset error spread over half the wall (a short wall's normal is as good as its ends).
    sigma_d = np.sqrt(plane_sigma ** 2 + rms ** 2 / npts)
    sigma_a = np.sqrt(angle_sigma ** 2 + 12.0 * rms ** 2 / (npts * length ** 2) + (2 * plane_sigma / length) ** 2)
    return _Walls(nu, delta, np.arctan2(nu[:, 1], nu[:, 0]), c[:, :2], s0, s1, lo[:, 2], hi[:, 2],
                  np.array([p.area for p in P]), sigma_d, sigma_a, np.asarray(rows, int))


@dataclass(frozen=True)
class _Flats:
    """Horizontal planes: a height and an xy box."""

    height: np.ndarray      # (K,)
    lo: np.ndarray          # (K, 2)
    hi: np.ndarray          # (K, 2)
    centroid: np.ndarray    # (K, 2)
    radius: np.ndarray      # (K,) half side of a square inside the flat: a rotation-free core
    area: np.ndarray
    source: np.ndarray

    def __len__(self) -> int:
        return len(self.height)


def _flats(planes: Sequence[Plane], rows: np.ndarray) -> _Flats:
    P = [planes[i] for i in rows]
    if not P:
        z = np.zeros(0)
        return _Flats(z, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)), z, z, np.zeros(0, int))
    lo = np.array([p.extent_min[:2] for p in P])
    hi = np.array([p.extent_max[:2] for p in P])
    c = np.array([p.centroid for p in P])
    area = np.array([p.area for p in P])
    # the box of a flat seen at a slant holds more than the flat: its core is what must overlap
    radius = np.maximum(np.minimum(0.5 * (hi - lo).min(axis=1), 0.25 * np.sqrt(area)), 0.05)
    return _Flats(c[:, 2], lo, hi, c[:, :2], radius,
                  area, np.asarray(rows, int))


# -- the map -----------------------------------------------------------------------------------

class PlaneMapConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    oriented: bool = Field(True, description="map normals point to the side the map was seen from (segmented "
                           "sweeps); False: either side (ground-truth faces of unknown sense)")
    merge: bool = Field(True, description="merge duplicates of one physical plane")
    merge_angle: float = Field(np.radians(4.0), gt=0, description="normals of duplicates agree within (rad)")
    merge_distance: float = Field(0.05, gt=0, description="a duplicate's centroid is this close to the plane (m)")
    merge_gap: float = Field(0.3, ge=0, description="duplicates' boxes overlap once grown by this (m)")
    vertical_tol: float = Field(np.radians(10.0), gt=0, description="a wall's normal is this close to horizontal")
    horizontal_tol: float = Field(np.radians(10.0), gt=0, description="a flat's normal is this close to vertical")
    min_area: float = Field(0.1, ge=0, description="smaller map planes are left out (m^2)")
    floor_band: float = Field(0.3, gt=0, description="flats this close above the lowest big one are floor (m)")
    floor_min_area: float = Field(1.0, ge=0, description="a floor is at least this big (m^2)")
    surface_step: float = Field(0.4, gt=0, description="spacing of the points that stand for a map plane "
                                "in the visibility test (m)")
    surface_points: int = Field(300, ge=1, description="at most this many points per map plane")


class PlaneMap:
    """Known planes in the map frame, split once into walls and flats for scoring."""

    def __init__(self, planes: Sequence[Plane], config: PlaneMapConfig | None = None):
        self.config = c = config or PlaneMapConfig()
        planes = list(planes)
        if c.merge:
            planes = merge_planes(planes, c.merge_angle, c.merge_distance, c.merge_gap)
        self.planes = planes
        walls, flats = _kinds(planes, c.vertical_tol, c.horizontal_tol, c.min_area)
        if not len(walls):
            raise ValueError("the map has no wall (vertical plane): nothing fixes a pose on it")
        w = _walls(planes, walls)
        # A face of unknown sense is both senses: the scan's (towards the sensor) picks one.
        self.walls = w if c.oriented else _Walls.concat(w, w.flipped())
        self.flats = _flats(planes, flats)
        self.floors = self._floors()
        self.used = np.concatenate([walls, flats])
        self.is_flat = np.isin(np.arange(len(planes)), flats)
        self.normals = np.array([p.normal for p in planes])
        self.areas = np.array([p.area for p in planes])
        self.surface, self.surface_plane = self._surface(_walls(planes, walls), self.flats)
        P = [planes[i] for i in self.used]
        # every wall and flat occludes what lies behind it: its box shrunk along its sides (a
        # corner does not hide the wall it meets), grown a little across it (a face has no thickness)
        lo, hi = np.array([p.extent_min for p in P]), np.array([p.extent_max for p in P])
        inset = np.where(hi - lo > 0.1, 0.03, -0.01)
        self.occluders = (np.array([p.normal for p in P]), np.array([p.offset for p in P]), lo + inset, hi - inset)
        pts = np.concatenate([np.array([p.extent_min[:2] for p in planes]),
                              np.array([p.extent_max[:2] for p in planes])])
        self.bounds = np.array([pts.min(axis=0), pts.max(axis=0)])   # (2, 2): lo, hi

    def _floors(self) -> np.ndarray:
        """(F, 2, 2) xy boxes (lo, hi) of the floor planes: where the robot can stand."""
        f, c = self.flats, self.config
        big = f.area >= c.floor_min_area
        if not big.any():
            return np.zeros((0, 2, 2))
        floor = big & (f.height <= f.height[big].min() + c.floor_band)
        return np.stack([f.lo[floor], f.hi[floor]], axis=1)

    def _surface(self, walls: _Walls, flats: _Flats) -> tuple[np.ndarray, np.ndarray]:
        """Points spread over each wall and flat (cell centres), and the plane row of each."""
        c = self.config
        pts, owner = [], []

        def grid(a0, a1, b0, b1):
            na = max(int(np.ceil((a1 - a0) / c.surface_step)), 1)
            nb = max(int(np.ceil((b1 - b0) / c.surface_step)), 1)
            while na * nb > c.surface_points:
                na, nb = max((na + 1) // 2, 1), max((nb + 1) // 2, 1)
            a = a0 + (np.arange(na) + 0.5) * (a1 - a0) / na
            b = b0 + (np.arange(nb) + 0.5) * (b1 - b0) / nb
            return [v.ravel() for v in np.meshgrid(a, b)]

        for k in range(len(walls)):
            s, z = grid(walls.s0[k], walls.s1[k], walls.z0[k], walls.z1[k])
            xy = -walls.delta[k] * walls.nu[k] + s[:, None] * walls.u[k]
            pts.append(np.column_stack([xy, z]))
            owner.append(np.full(len(s), walls.source[k]))
        for k in range(len(flats)):
            x, y = grid(flats.lo[k, 0], flats.hi[k, 0], flats.lo[k, 1], flats.hi[k, 1])
            pts.append(np.column_stack([x, y, np.full(len(x), flats.height[k])]))
            owner.append(np.full(len(x), flats.source[k]))
        return np.concatenate(pts), np.concatenate(owner).astype(int)

    @classmethod
    def from_faces(cls, faces, config: PlaneMapConfig | None = None) -> "PlaneMap":
        """From ground-truth faces: objects with normal, offset, bbox_min, bbox_max (or such tuples)."""
        planes = []
        for f in faces:
            if isinstance(f, Plane):
                planes.append(f)
                continue
            n, d, lo, hi = ((f.normal, f.offset, f.bbox_min, f.bbox_max) if hasattr(f, "normal") else f)
            planes.append(plane_from_face(n, d, lo, hi))
        return cls(planes, config)

    @classmethod
    def from_sweeps(cls, sweeps: Sequence[tuple[np.ndarray, Sequence[Plane]]],
                    config: PlaneMapConfig | None = None) -> "PlaneMap":
        """From (pose, planes in that pose's base frame) pairs: sweeps placed at their graph poses."""
        return cls([place_plane(p, pose) for pose, planes in sweeps for p in planes], config)


# -- localization ------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlaneLocalizeResult:
    """What :class:`frontends.relocalize.RelocalizeResult` holds, for the spinning laser."""

    success: bool
    pose: np.ndarray           # (x, y, theta) in the map frame; on failure the best rejected guess, or NaN
    covariance: np.ndarray     # 3x3 in the pose's local tangent (gtsam Pose2 convention); on failure the
                               # rejected guess' own (a corridor's: long along it), uninformative if none
    score: float               # refined fit in [0, 1]: how well the map explains the scan's planes (weighted
                               # mean match) x how much of the map surface in view the scan shows
    keyframe: int              # -1: a plane map has no keyframes
    candidates_tried: int      # distinct hypotheses refined
    reason: str                # "ok" or why it failed
    seconds: float
    margin: float = 0.0        # likelihood of the second distinct hypothesis / the best's (0: no rival)
    search_score: float = 0.0  # best score of the sampled search
    explained: float = 0.0     # share of the scan's plane area matched at the pose
    coverage: float = 0.0      # weighted share of the map surface visible from the pose that the scan shows
    samples: int = 0           # poses scored by the search
    # distinct refined hypotheses, best first: x, y, theta, log-likelihood, fit, explained, coverage,
    # matched walls, largest position sigma
    hypotheses: np.ndarray = field(default_factory=lambda: np.zeros((0, 9)))
    match: None = None         # RelocalizeResult's ICP match: none here

    @property
    def confidence(self) -> float:
        """0 when failed; else how clearly the pose beats the next distinct one, in (0, 1]."""
        return float(1.0 - self.margin) if self.success else 0.0


# -- small numerics shared with the localizer ----------------------------------------------------
def _expand(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every (row, index) with lo[row] <= index < hi[row], row-major."""
    counts = hi - lo
    owner = np.repeat(np.arange(len(lo)), counts)
    start = np.cumsum(counts) - counts
    return owner, lo[owner] + np.arange(int(counts.sum())) - start[owner]


def _inverse_information(H: np.ndarray) -> np.ndarray:
    """H^-1, each direction's variance capped at the uninformative one (H may be singular)."""
    lam, vec = np.linalg.eigh(0.5 * (H + H.T))
    inv = 1.0 / np.maximum(lam, 1.0 / UNINFORMATIVE[0, 0])
    return (vec * inv) @ vec.T


def _sigma_xy(cov: np.ndarray) -> float:
    return float(np.sqrt(max(np.linalg.eigvalsh(cov[:2, :2])[-1], 0.0)))


def _mahalanobis(pose, prior) -> float:
    mean, cov = prior
    d = np.asarray(pose, float) - mean
    d[2] = wrap(d[2])
    return float(np.sqrt(max(d @ np.linalg.solve(cov + 1e-12 * np.eye(3), d), 0.0)))
