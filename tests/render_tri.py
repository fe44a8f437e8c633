"""A line-laser triangulation renderer with ground truth (issue 6, the "Project 88" scanner).

A camera and a line laser on a turntable: every image row sees the laser sheet at one
place, so a row gives one point by triangulation, and a 360-deg turn of the turntable is a
3D scan. This module renders what that camera sees in a synthetic flat (uint8 images with
ambient light, lamps and sensor noise, or only the per-row stripes a robot would extract
itself) together with the truth, so frontends/triangulation.py is tested against it.

The geometry follows the camera/scanner contract of issue 6 (see Camera). Its key property:
an image row (elevation eps) is the plane through the camera's baseline at that eps, and the
laser origin lies on the baseline, so the row meets the sheet in exactly one laser ray. Each
row's first hit is therefore one ray cast, not a dense sampling of the sheet.

Light model (counts on the 0..255 scale, before noise and clipping):
  diffuse spot:   power * albedo * cos(incidence) / (r_laser * r_camera)
A thin stripe's power per pixel falls with both distances (the laser's fan spreads as
r_laser, a pixel covers r_camera of the stripe's length and collects 1/r_camera^2), so about
1/r^2 with the two sensors 17.5 cm apart. Glossy faces (a mirror, the black shiny floor)
mirror a fraction `specular` of the light: the laser bounces once off them (a spurious lit
point elsewhere), and the camera sees lit points mirrored in them (below the floor for the
floor: the seed's erroneous points on vinyl). One bounce, no more.

Conventions the contract leaves open: an integer pixel index is the pixel's centre (truth iu
is in the units the formulas use); the turntable turns counter-clockwise seen from above. The
image sees the sheet out to 5.6 m (where iu reaches 0); the light model's ~2.5 m reach is
what limits the range, as on the seed's robot.

Deterministic given the seeds; vectorized over rows, pixels and rays (loops only over scene
objects and lamps).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

__all__ = [
    "Camera", "Material", "MATERIALS", "Lamp", "Scene", "SceneBuilder", "Ambient", "FrameTruth", "Spots", "Stripes",
    "room_scene", "flat_scene", "cast", "render_frame", "render_stripes", "scan", "camera_pose", "cam_to_scanner",
    "scanner_to_world", "turntable_frame", "SPURIOUS_KINDS", "ROBOT_RADIUS", "ROBOT_HEIGHT", "STEP_HEIGHT",
]

_CHUNK = 1 << 17      # ray-box pairs per block (bounds the (n, M, 3) temporaries to a few MB)
_EPS_DIR = 1e-12      # direction components below this are treated as this (no 0 * inf = NaN)
_OFFSET = 1e-6        # m, secondary rays start this far off the surface (no self-hit)
_TOL = 1e-6           # m, a camera ray that reaches this close to the point sees it
MAX_RANGE = 20.0      # m, the sheet's reach where the image would see it to infinity
ROBOT_RADIUS = 0.15   # m, the footprint for free()
ROBOT_HEIGHT = 0.25   # m, objects starting above this can be driven under
STEP_HEIGHT = 0.02    # m, bumps lower than this can be driven over; drops deeper are cliffs
SPURIOUS_KINDS = ("bounce", "reflection")  # Spots.kind 1: laser bounced off a glossy face; 2: seen in one
FLOOR_NAMES = frozenset({"floor", "mat", "stairs"})

# --------------------------------------------------------------------------- the camera/scanner contract


@dataclass(frozen=True)
class Camera:
    """The seed's angle-linear camera and its laser on the boom (the issue 6 contract).

    Camera frame: y forward (optical axis), x along the baseline, z up; the laser sits at
    (-a, 0, 0), its sheet is the vertical plane through it with horizontal direction
    (cos L, sin L, 0). Pixel (iu, iv) (integer index = pixel centre; iv along the stripe,
    row 0 at the top) sees azimuth phi = pi/2 + (iu/pu - 1/2) qu from +x and
    eps = (1/2 - iv/pv) qv: the ray (cos phi, sin phi, sin phi tan eps), i.e. z / y = tan eps.
    The camera centre is h above the floor on the turntable axis.
    """

    pu: int = 972          # columns, across the stripe
    pv: int = 1296         # rows, along the stripe (portrait)
    qu_deg: float = 47.0   # field of view across
    qv_deg: float = 62.2   # field of view along
    a: float = 0.175       # boom: camera to laser, m
    L_deg: float = 65.0    # laser to baseline
    h: float = 0.13        # camera centre above the floor, m

    @property
    def qu(self) -> float:
        return math.radians(self.qu_deg)

    @property
    def qv(self) -> float:
        return math.radians(self.qv_deg)

    @property
    def L(self) -> float:
        return math.radians(self.L_deg)

    def phi(self, iu) -> np.ndarray:
        return math.pi / 2 + (np.asarray(iu, dtype=np.float64) / self.pu - 0.5) * self.qu

    def eps(self, iv) -> np.ndarray:
        return (0.5 - np.asarray(iv, dtype=np.float64) / self.pv) * self.qv

    def ray(self, iu, iv) -> np.ndarray:
        """(..., 3) the contract's (unnormalized) ray of pixel (iu, iv), camera frame."""
        phi, eps = np.broadcast_arrays(self.phi(iu), self.eps(iv))
        s = np.sin(phi)
        return np.stack([np.cos(phi), s, s * np.tan(eps)], axis=-1)

    def project(self, p_cam) -> tuple[np.ndarray, np.ndarray]:
        """(iu, iv) of camera-frame points (..., 3): the contract's inverse of ray()."""
        p = np.asarray(p_cam, dtype=np.float64)
        phi = np.arctan2(p[..., 1], p[..., 0])
        eps = np.arctan(p[..., 2] / p[..., 1])
        return (phi - math.pi / 2) / self.qu * self.pu + self.pu / 2, (0.5 - eps / self.qv) * self.pv

    def sheet_point(self, iu, iv) -> np.ndarray:
        """(..., 3) camera-frame point where pixel (iu, iv)'s ray meets the sheet.

        The seed's triangle: l = a sin L / sin(phi - L) along the ray's horizontal part.
        For checks of the renderer only; the frontend is frontends/triangulation.py.
        """
        phi = self.phi(iu)
        l = self.a * math.sin(self.L) / np.sin(phi - self.L)
        return l[..., None] * self.ray(iu, iv)

    def laser_dirs(self, iv) -> np.ndarray:
        """(n, 3) unit camera-frame laser rays lighting rows iv: the sheet within each row plane."""
        t = np.tan(self.eps(iv))
        d = np.stack(np.broadcast_arrays(math.cos(self.L), math.sin(self.L), math.sin(self.L) * t), axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def far_reach(self, margin_px: float = 2.0) -> float:
        """Horizontal distance along the sheet from the laser to where it leaves the image (iu < 0)."""
        phi_min = float(self.phi(-margin_px))
        if phi_min <= self.L:
            return MAX_RANGE
        return min(MAX_RANGE, self.a * math.sin(phi_min) / math.sin(phi_min - self.L))


def camera_pose(pose_se2, theta: float, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(R, C): camera frame -> world, p_W = R p_cam + C, for robot pose (x, y, heading) and turntable theta."""
    x, y, heading = (float(v) for v in pose_se2)
    g = heading + theta - math.pi / 2
    c, s = math.cos(g), math.sin(g)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.array([x, y, camera.h])


def cam_to_scanner(p_cam, theta: float, camera: Camera) -> np.ndarray:
    """p_S = Rz(theta - pi/2) p_cam + (0, 0, h): scanner frame (base_link-aligned, origin on the floor)."""
    r, c = camera_pose((0.0, 0.0, 0.0), theta, camera)
    return np.asarray(p_cam, dtype=np.float64) @ r.T + c


def scanner_to_world(p_s, pose_se2) -> np.ndarray:
    x, y, heading = (float(v) for v in pose_se2)
    c, s = math.cos(heading), math.sin(heading)
    p = np.asarray(p_s, dtype=np.float64)
    return np.stack([c * p[..., 0] - s * p[..., 1] + x, s * p[..., 0] + c * p[..., 1] + y, p[..., 2]], axis=-1)


# --------------------------------------------------------------------------- scenes


@dataclass(frozen=True)
class Material:
    albedo: float            # diffuse reflectance at the laser's wavelength
    specular: float = 0.0    # fraction the object's glossy face mirrors (needs a glossy face)


MATERIALS = {
    "white": Material(0.8),          # painted walls, ceiling, masking tape
    "floor": Material(0.45),         # light wooden floor
    "wood": Material(0.35),
    "fabric": Material(0.25),
    "cardboard": Material(0.5),
    "metal": Material(0.55),
    "black": Material(0.05),         # cables
    "black_shiny": Material(0.03, 0.6),   # the seed's black vinyl: mostly specular (> 50 %)
    "mirror": Material(0.01, 0.9),
}


@dataclass(frozen=True)
class Lamp:
    """A light in view of the camera (not a surface: it occludes nothing). rgb: peak counts, may saturate."""

    name: str
    position: tuple[float, float, float]
    radius: float
    rgb: tuple[float, float, float]


# Lamps saturate their core. Neutral white clips in all channels at once; a warm white or
# yellow lamp clips red first, and its green then reads above mean(red, blue): it would
# pass a green detector's colour test, so these two stay clear of that.
WHITE_LAMP = (900.0, 900.0, 900.0)   # a red-only argmax picks it, a colour-selective one not
AMBER_LAMP = (700.0, 110.0, 40.0)    # red-orange: a red-only argmax picks it, a green detector not


@dataclass(frozen=True)
class _Geom:
    """Primitives of a scene (or a pruned subset), each tagged with its object index."""

    boxes: np.ndarray      # (Mb, 6) [xmin, ymin, zmin, xmax, ymax, zmax]
    box_obj: np.ndarray    # (Mb,)
    cyl: np.ndarray        # (Mc, 5) [cx, cy, cz, radius, half length]
    cyl_axis: np.ndarray   # (Mc,) 0, 1, 2
    cyl_obj: np.ndarray    # (Mc,)

    def subset(self, box_mask: np.ndarray, cyl_mask: np.ndarray) -> "_Geom":
        return _Geom(self.boxes[box_mask], self.box_obj[box_mask], self.cyl[cyl_mask], self.cyl_axis[cyl_mask],
                     self.cyl_obj[cyl_mask])

    def footprints(self) -> np.ndarray:
        """(Mb + Mc, 4) [xmin, ymin, xmax, ymax] of every primitive (boxes first)."""
        c, r, hl, ax = self.cyl[:, :3], self.cyl[:, 3], self.cyl[:, 4], self.cyl_axis
        ext = np.where(np.arange(3)[None, :] == ax[:, None], hl[:, None], r[:, None])
        return np.concatenate([self.boxes[:, [0, 1, 3, 4]],
                               np.column_stack([c[:, :2] - ext[:, :2], c[:, :2] + ext[:, :2]])])


@dataclass(frozen=True, eq=False)
class Scene:
    """Axis-aligned boxes and cylinders with a material each, plus lamps.

    Object indices: boxes first, then cylinders. glossy[i] = 2 * axis + (normal along +axis)
    names the face of box i that mirrors (-1: none): the top of a floor mat, a mirror's front.
    Floor-like objects (FLOOR_NAMES) are what floor_height() reads and the robot drives on.
    """

    geom: _Geom
    names: tuple[str, ...]
    materials: tuple[str, ...]
    albedo: np.ndarray
    specular: np.ndarray
    glossy: np.ndarray
    lamps: tuple[Lamp, ...] = ()

    def __len__(self) -> int:
        return len(self.names)

    def select(self, name: str) -> np.ndarray:
        """Boolean mask of the objects called name."""
        return np.array([n == name for n in self.names], dtype=bool)

    @property
    def glossy_objects(self) -> np.ndarray:
        return np.flatnonzero(self.glossy >= 0)

    def glossy_face(self, o: int) -> tuple[int, float, float]:
        """(axis, sign, plane coordinate) of object o's glossy face."""
        k, s = divmod(int(self.glossy[o]), 2)
        box = self.geom.boxes[o]
        return k, (1.0 if s else -1.0), float(box[3 + k] if s else box[k])

    # ------------------------------------------------------------------ truth queries

    def distance(self, points) -> np.ndarray:
        """(N,) distance of each point to the nearest true surface."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.full(len(p), np.inf)
        b = self.geom.boxes
        if len(b):
            centre, half = (b[:, :3] + b[:, 3:]) / 2, (b[:, 3:] - b[:, :3]) / 2
            step = max(1, _CHUNK // len(b))
            for s in range(0, len(p), step):
                q = np.abs(p[s:s + step, None, :] - centre) - half
                d = np.abs(np.linalg.norm(np.maximum(q, 0.0), axis=2) + np.minimum(q.max(axis=2), 0.0))
                out[s:s + step] = d.min(axis=1)
        for (cx, cy, cz, r, hl), k in zip(self.geom.cyl, self.geom.cyl_axis):
            q = p - (cx, cy, cz)
            dr = np.sqrt(np.sum(np.delete(q, k, axis=1) ** 2, axis=1)) - r
            da = np.abs(q[:, k]) - hl
            d = np.abs(np.hypot(np.maximum(dr, 0.0), np.maximum(da, 0.0)) + np.minimum(np.maximum(dr, da), 0.0))
            np.minimum(out, d, out=out)
        return out

    def floor_height(self, x, y) -> np.ndarray:
        """Height of the floor under (x, y): 0 on the floor, < 0 over a drop, -inf where there is none."""
        x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        fl = np.array([n in FLOOR_NAMES for n in self.names[:len(self.geom.boxes)]], dtype=bool)
        b = self.geom.boxes[fl]
        xs, ys = x.reshape(-1, 1), y.reshape(-1, 1)
        inside = (xs >= b[:, 0]) & (xs <= b[:, 3]) & (ys >= b[:, 1]) & (ys <= b[:, 4])
        top = np.where(inside, b[:, 5], -np.inf)
        return (top.max(axis=1) if len(b) else np.full(len(xs), -np.inf)).reshape(x.shape)

    def clearance(self, xy, robot_height: float = ROBOT_HEIGHT, step: float = STEP_HEIGHT) -> np.ndarray:
        """(N,) horizontal distance from points (N, 2) to the nearest obstacle footprint or drop.

        Obstacles: objects reaching from below robot_height to above step (cables are lower,
        a board higher up can be driven under); drops: floor lower than -step (the stairwell).
        """
        q = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        g = self.geom
        zlo = np.concatenate([g.boxes[:, 2], g.cyl[:, 2] - np.where(g.cyl_axis == 2, g.cyl[:, 4], g.cyl[:, 3])])
        zhi = np.concatenate([g.boxes[:, 5], g.cyl[:, 2] + np.where(g.cyl_axis == 2, g.cyl[:, 4], g.cyl[:, 3])])
        floor = np.array([n in FLOOR_NAMES for n in self.names], dtype=bool)
        block = np.where(floor, zhi < -step, (zlo < robot_height) & (zhi > step))
        fp = g.footprints()
        nb = len(g.boxes)
        out = np.full(len(q), np.inf)
        rect = block.copy()
        rect[nb:] &= g.cyl_axis != 2      # upright cylinders have round footprints
        if rect.any():
            f = fp[rect]
            gap = np.maximum(np.maximum(f[:, :2] - q[:, None, :], q[:, None, :] - f[:, 2:]), 0.0)
            out = np.linalg.norm(gap, axis=2).min(axis=1)
        for i in np.flatnonzero(block[nb:] & (g.cyl_axis == 2)):
            d = np.linalg.norm(q - g.cyl[i, :2], axis=1) - g.cyl[i, 3]
            np.minimum(out, np.maximum(d, 0.0), out=out)
        return out

    def free(self, xy, radius: float = ROBOT_RADIUS, **kw) -> np.ndarray:
        """(N,) True where a robot of this radius standing at xy touches no obstacle and no drop."""
        q = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        on_floor = np.abs(self.floor_height(q[:, 0], q[:, 1])) <= kw.get("step", STEP_HEIGHT)
        return on_floor & (self.clearance(q, **kw) >= radius)


class SceneBuilder:
    """Collects primitives; boxes get the low object indices, cylinders follow."""

    def __init__(self) -> None:
        self.boxes: list = []
        self.cyls: list = []
        self.lamps: list[Lamp] = []

    def box(self, name: str, material: str, lo, hi, albedo: float | None = None, glossy: str | None = None) -> None:
        """glossy: the mirroring face, "+z" (a mat's top), "+y" (a mirror facing +y), ..."""
        code = -1 if glossy is None else 2 * "xyz".index(glossy[1]) + (glossy[0] == "+")
        self.boxes.append((name, material, [*lo, *hi], albedo, code))

    def cyl(self, name: str, material: str, a, b, radius: float, albedo: float | None = None) -> None:
        """A cylinder from point a to point b (which differ along one axis only)."""
        a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        k = int(np.argmax(np.abs(b - a)))
        self.cyls.append((name, material, [*((a + b) / 2), radius, abs(b[k] - a[k]) / 2], k, albedo))

    def lamp(self, name: str, position, radius: float, rgb) -> None:
        self.lamps.append(Lamp(name, tuple(float(v) for v in position), radius, tuple(float(v) for v in rgb)))

    def build(self) -> Scene:
        nb, nc = len(self.boxes), len(self.cyls)
        boxes = np.array([b[2] for b in self.boxes], dtype=np.float64).reshape(-1, 6)
        if not (boxes[:, 3:] > boxes[:, :3]).all():
            raise ValueError("need xmax > xmin etc. for every box")
        cyl = np.array([c[2] for c in self.cyls], dtype=np.float64).reshape(-1, 5)
        items = [(b[0], b[1], b[3]) for b in self.boxes] + [(c[0], c[1], c[4]) for c in self.cyls]
        mats = [MATERIALS[m] for _, m, _ in items]
        geom = _Geom(boxes, np.arange(nb), cyl, np.array([c[3] for c in self.cyls], dtype=np.intp),
                     nb + np.arange(nc))
        glossy = np.array([b[4] for b in self.boxes] + [-1] * nc, dtype=np.intp)
        specular = np.array([m.specular for m in mats])
        if (specular[glossy < 0] > 0).any():
            raise ValueError("a specular material needs a glossy face")
        return Scene(geom, tuple(n for n, _, _ in items), tuple(m for _, m, _ in items),
                     np.array([m.albedo if a is None else a for (_, _, a), m in zip(items, mats)]),
                     specular, glossy, tuple(self.lamps))


WALL = 0.1
CEILING = 2.4


def _shell(bld: SceneBuilder, x1: float, y1: float, floor_parts=None) -> None:
    """Floor (or its given parts), ceiling and outer walls round the interior [0, x1] x [0, y1]."""
    t = WALL
    for lo, hi in floor_parts or [((-t, -t, -t), (x1 + t, y1 + t, 0.0))]:
        bld.box("floor", "floor", lo, hi)
    bld.box("ceiling", "white", (-t, -t, CEILING), (x1 + t, y1 + t, CEILING + t))
    bld.box("wall", "white", (-t, -t, 0.0), (x1 + t, 0.0, CEILING))
    bld.box("wall", "white", (-t, y1, 0.0), (x1 + t, y1 + t, CEILING))
    bld.box("wall", "white", (-t, 0.0, 0.0), (0.0, y1, CEILING))
    bld.box("wall", "white", (x1, 0.0, 0.0), (x1 + t, y1, CEILING))


def room_scene(lamps: bool = False) -> Scene:
    """A plain 3 x 3 m room centred on the origin (walls at +-1.5 m, 2.4 m high) with one box.

    The box: 0.5 m cube at x 0.4..0.9, y 0.6..1.1. lamps: a white lamp and an amber one in
    front of the east wall, in view from the origin facing +x.
    """
    bld = SceneBuilder()
    t = WALL
    bld.box("floor", "floor", (-1.5 - t, -1.5 - t, -t), (1.5 + t, 1.5 + t, 0.0))
    bld.box("ceiling", "white", (-1.5 - t, -1.5 - t, CEILING), (1.5 + t, 1.5 + t, CEILING + t))
    bld.box("wall", "white", (-1.5 - t, -1.5 - t, 0.0), (1.5 + t, -1.5, CEILING))
    bld.box("wall", "white", (-1.5 - t, 1.5, 0.0), (1.5 + t, 1.5 + t, CEILING))
    bld.box("wall", "white", (-1.5 - t, -1.5, 0.0), (-1.5, 1.5, CEILING))
    bld.box("wall", "white", (1.5, -1.5, 0.0), (1.5 + t, 1.5, CEILING))
    bld.box("box", "cardboard", (0.4, 0.6, 0.0), (0.9, 1.1, 0.5))
    if lamps:
        bld.lamp("white lamp", (1.4, 0.45, 0.6), 0.05, WHITE_LAMP)
        bld.lamp("amber lamp", (1.4, 0.1, 0.4), 0.04, AMBER_LAMP)
    return bld.build()


# Room interiors of flat_scene(), [xmin, ymin, xmax, ymax]; the door joins them at y in DOOR_Y.
FLAT_ROOMS = ((0.0, 0.0, 4.0, 3.0), (4.1, 0.0, 8.1, 3.0))
DOOR_Y = (1.0, 1.9)
DOOR_HEIGHT = 2.0
STAIRWELL = (7.0, 2.2, 8.1, 3.0)     # the hole in room B's floor, [xmin, ymin, xmax, ymax]
MIRROR = (5.2, 6.0)                  # x extent of the mirror on room B's south wall
MAT = (6.2, 0.9, 7.2, 1.9)           # the black shiny floor mat
BRIDGE = (2.4, 0.6, 3.4, 1.2)        # footprint of the bridge (board and its two supports)


def flat_scene(seed: int = 0) -> Scene:
    """Two rooms of 4 x 3 m joined by a 0.9 m door, walls 2.4 m (the seed's test sites in one flat).

    Room A (x 0..4): a desk with books, its chair, two cables on the floor, a bridge (a board
    at 0.28..0.30 m on two supports: a robot lower than that drives under it), a roll of tape,
    a white floor lamp and a red-orange desk lamp. Room B (x 4.1..8.1): a mirror on the south
    wall, a black shiny mat in front of a white freezer, small obstacles, and a stairwell
    going down in the north-east corner (a 0.72 m cliff at x = 7.0; the stairs come up at
    its far end). seed shifts the furniture by a few cm and changes the books.
    """
    rng = np.random.default_rng(seed)
    bld = SceneBuilder()
    t = WALL
    sx0, sy0, sx1, sy1 = STAIRWELL
    _shell(bld, 8.1, 3.0, floor_parts=[
        ((-t, -t, -t), (sx0, 3.0 + t, 0.0)), ((sx0, -t, -t), (8.1 + t, sy0, 0.0)),
        ((sx0, sy1, -t), (8.1 + t, 3.0 + t, 0.0)), ((sx1, sy0, -t), (8.1 + t, sy1, 0.0))])
    # the dividing wall at x 4.0..4.1 with its door and lintel
    bld.box("wall", "white", (4.0, 0.0, 0.0), (4.1, DOOR_Y[0], CEILING))
    bld.box("wall", "white", (4.0, DOOR_Y[1], 0.0), (4.1, 3.0, CEILING))
    bld.box("wall", "white", (4.0, DOOR_Y[0], DOOR_HEIGHT), (4.1, DOOR_Y[1], CEILING))

    def jig(scale: float = 0.05) -> np.ndarray:
        return np.append(rng.uniform(-scale, scale, 2), 0.0)

    _desk(bld, rng, np.array([0.2, 2.3, 0.0]) + jig() * [1, 0, 0])
    _chair(bld, np.array([0.75, 1.65, 0.0]) + jig())
    bld.cyl("cable", "black", (1.5, 2.55, 0.005), (3.3, 2.55, 0.005), 0.005)
    bld.cyl("cable", "black", (0.12, 0.4, 0.004), (0.12, 2.25, 0.004), 0.004)
    bx0, by0, bx1, by1 = BRIDGE
    bld.box("bridge", "white", (bx0, by0, 0.0), (bx0 + 0.1, by1, 0.28))    # supports, masking-taped
    bld.box("bridge", "white", (bx1 - 0.1, by0, 0.0), (bx1, by1, 0.28))
    bld.box("bridge", "white", (bx0, by0, 0.28), (bx1, by1, 0.30))
    tape = np.array([2.0, 1.5]) + jig()[:2]
    bld.cyl("tape", "white", (*tape, 0.0), (*tape, 0.05), 0.05)
    bld.cyl("lamp", "metal", (0.3, 0.3, 0.0), (0.3, 0.3, 1.2), 0.015)     # the floor lamp's stem
    bld.lamp("white lamp", (0.3, 0.3, 1.27), 0.07, WHITE_LAMP)
    # room B
    bld.box("mirror", "mirror", (MIRROR[0], 0.0, 0.05), (MIRROR[1], 0.01, 1.6), glossy="+y")
    mx0, my0, mx1, my1 = MAT
    bld.box("mat", "black_shiny", (mx0, my0, 0.0), (mx1, my1, 0.002), glossy="+z")
    bld.box("freezer", "white", (7.6, 0.3, 0.0), (8.1, 1.5, 1.4))
    for x, y in ((5.0, 2.3), (5.6, 2.65)):
        o = np.array([x, y, 0.0]) + jig(0.03)
        bld.box("obstacle", "cardboard", o, o + 0.1)
    bld.cyl("bin", "metal", (4.6, 0.5, 0.0), (4.6, 0.5, 0.35), 0.12)
    for k in range(1, 5):      # stairs coming up at the far (east) end: a 0.72 m drop at the edge x = 7.0
        bld.box("stairs", "wood", (sx1 - 0.275 * k, sy0, -0.9), (sx1 - 0.275 * (k - 1), sy1, -0.18 * k))
    for lo, hi in (((sx0, sy0 - t), (sx1, sy0)), ((sx0, sy1), (sx1, sy1 + t)), ((sx1, sy0), (sx1 + t, sy1))):
        bld.box("wall", "white", (*lo, -0.9), (*hi, -t))     # the stairwell's sides below the floor slab
    return bld.build()


def _desk(bld: SceneBuilder, rng: np.random.Generator, o: np.ndarray) -> None:
    """A 1.4 x 0.65 m desk (top at 0.74 m) with books: a lying stack, upright ones, an open one."""
    w, d, top = 1.4, 0.65, 0.74
    bld.box("desk", "wood", o + (0, 0, top - 0.03), o + (w, d, top))
    for x, y in ((0.02, 0.02), (w - 0.06, 0.02), (0.02, d - 0.06), (w - 0.06, d - 0.06)):
        bld.box("desk", "wood", o + (x, y, 0.0), o + (x + 0.04, y + 0.04, top - 0.03))
    z = top
    for _ in range(int(rng.integers(2, 5))):          # a stack of lying books
        size = rng.uniform([0.15, 0.21, 0.02], [0.2, 0.3, 0.05])
        lo = o + (0.15, 0.12, 0.0) + (*rng.uniform(-0.02, 0.02, 2), z)
        bld.box("book", "cardboard", lo, lo + size, albedo=float(rng.uniform(0.15, 0.8)))
        z += size[2]
    x = 0.55
    for _ in range(int(rng.integers(3, 7))):          # upright books along the wall
        size = rng.uniform([0.02, 0.15, 0.18], [0.06, 0.22, 0.3])
        bld.box("book", "cardboard", o + (x, d - size[1] - 0.02, top), o + (x + size[0], d - 0.02, top + size[2]),
                albedo=float(rng.uniform(0.1, 0.8)))
        x += size[0] + 0.002
    bld.box("book", "white", o + (0.9, 0.1, top), o + (1.3, 0.38, top + 0.015))   # open book / papers
    bld.cyl("lamp", "metal", o + (1.25, 0.5, top), o + (1.25, 0.5, top + 0.25), 0.01)
    bld.lamp("amber lamp", o + (1.25, 0.45, top + 0.3), 0.05, AMBER_LAMP)


def _chair(bld: SceneBuilder, o: np.ndarray) -> None:
    """A 0.45 m chair: seat at 0.45 m, a backrest up to 0.95 m on its south side, four legs."""
    s = 0.45
    bld.box("chair", "fabric", o + (0, 0, 0.43), o + (s, s, 0.47))
    bld.box("chair", "fabric", o + (0, 0, 0.47), o + (s, 0.05, 0.95))
    for x in (0.0, s - 0.04):
        for y in (0.0, s - 0.04):
            bld.box("chair", "metal", o + (x, y, 0.0), o + (x + 0.04, y + 0.04, 0.43))


# --------------------------------------------------------------------------- ray casting


def cast(scene: Scene | _Geom, origins, dirs, tmin: float = 1e-9) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, obj, normal) of the first hit along unit dirs (N, 3); t = inf, obj = -1 where none.

    The normal is the outward surface normal at the hit. A ray starting inside a primitive
    ignores it (its entry lies behind the origin).
    """
    g = scene.geom if isinstance(scene, Scene) else scene
    d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    o = np.broadcast_to(np.asarray(origins, dtype=np.float64), d.shape).reshape(-1, 3)
    t = np.full(len(d), np.inf)
    obj = np.full(len(d), -1, dtype=np.intp)
    normal = np.zeros((len(d), 3))
    if len(g.boxes) and len(d):
        _cast_boxes(g, o, d, tmin, t, obj, normal)
    for i in range(len(g.cyl)):
        _cast_cylinder(g.cyl[i], int(g.cyl_axis[i]), int(g.cyl_obj[i]), o, d, tmin, t, obj, normal)
    return t, obj, normal


def _cast_boxes(g: _Geom, o, d, tmin, t, obj, normal) -> None:
    d = np.where(np.abs(d) < _EPS_DIR, np.where(d < 0, -_EPS_DIR, _EPS_DIR), d)
    inv = 1.0 / d
    lo, hi = g.boxes[:, :3], g.boxes[:, 3:]
    step = max(1, _CHUNK // len(lo))
    for s in range(0, len(d), step):
        sl = slice(s, s + step)
        t1 = (lo - o[sl, None, :]) * inv[sl, None, :]        # (n, M, 3) slab entries and exits
        t2 = (hi - o[sl, None, :]) * inv[sl, None, :]
        tn = np.minimum(t1, t2)
        far = np.maximum(t1, t2, out=t1).min(axis=2)
        axis = tn.argmax(axis=2)
        near = np.take_along_axis(tn, axis[..., None], axis=2)[..., 0]
        near[(near > far) | (near <= tmin)] = np.inf
        m = near.argmin(axis=1)
        rows = np.arange(len(m))
        tb = near[rows, m]
        better = tb < t[sl]
        idx = np.flatnonzero(better) + s
        t[idx] = tb[better]
        obj[idx] = g.box_obj[m[better]]
        k = axis[rows, m][better]
        normal[idx] = 0.0
        normal[idx, k] = -np.sign(d[idx, k])


def _cast_cylinder(c, k, o_idx, o, d, tmin, t, obj, normal) -> None:
    centre, r, hl = c[:3], c[3], c[4]
    u, w = [j for j in range(3) if j != k]
    q = o - centre
    a = d[:, u] ** 2 + d[:, w] ** 2
    b = 2.0 * (q[:, u] * d[:, u] + q[:, w] * d[:, w])
    cc = q[:, u] ** 2 + q[:, w] ** 2 - r * r
    disc = b * b - 4.0 * a * cc
    with np.errstate(divide="ignore", invalid="ignore"):
        ts = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
        side = (disc > 0) & (a > 1e-18) & (ts > tmin) & (np.abs(q[:, k] + ts * d[:, k]) <= hl)
        best = np.where(side, ts, np.inf)
        n = q + ts[:, None] * d
        n[:, k] = 0.0
        n /= r
        for sign in (-1.0, 1.0):                       # the end caps, entered from outside
            tc = (sign * hl - q[:, k]) / d[:, k]
            ru, rw = q[:, u] + tc * d[:, u], q[:, w] + tc * d[:, w]
            cap = (d[:, k] * sign < 0) & (tc > tmin) & (ru * ru + rw * rw <= r * r) & (tc < best)
            best = np.where(cap, tc, best)
            n[cap] = 0.0
            n[cap, k] = sign
    better = best < t
    t[better] = best[better]
    obj[better] = o_idx
    normal[better] = n[better]


def _prune(scene: Scene, tri: np.ndarray, pad: float = 1e-3) -> _Geom:
    """The primitives whose footprint meets the 2D triangle tri (3, 2) (separating axis test)."""
    fp = scene.geom.footprints()
    lo, hi = fp[:, :2] - pad, fp[:, 2:] + pad
    keep = ~((tri[:, 0].max() < lo[:, 0]) | (tri[:, 0].min() > hi[:, 0])
             | (tri[:, 1].max() < lo[:, 1]) | (tri[:, 1].min() > hi[:, 1]))
    corners = np.stack([lo, np.column_stack([lo[:, 0], hi[:, 1]]), hi, np.column_stack([hi[:, 0], lo[:, 1]])], axis=1)
    for i in range(3):
        e = tri[(i + 1) % 3] - tri[i]
        n = np.array([-e[1], e[0]])
        proj_t = tri @ n
        proj_b = corners @ n                            # (M, 4)
        keep &= ~((proj_b.max(axis=1) < proj_t.min()) | (proj_b.min(axis=1) > proj_t.max()))
    nb = len(scene.geom.boxes)
    return scene.geom.subset(keep[:nb], keep[nb:])


# --------------------------------------------------------------------------- light


@dataclass
class Spots:
    """Spurious laser spots in the image (not on the sheet where the row says): one per row crossed.

    world: the apparent 3D point (for a reflection: the mirror image behind the glossy face),
    kind: index + 1 into SPURIOUS_KINDS, obj: the glossy object responsible.
    """

    iu: np.ndarray
    iv: np.ndarray
    peak: np.ndarray
    world: np.ndarray
    kind: np.ndarray
    obj: np.ndarray

    @staticmethod
    def empty() -> "Spots":
        z = np.zeros(0)
        return Spots(z, np.zeros(0, dtype=np.intp), z, np.zeros((0, 3)), np.zeros(0, dtype=np.intp),
                     np.zeros(0, dtype=np.intp))

    @staticmethod
    def concat(parts: list["Spots"]) -> "Spots":
        parts = [p for p in parts if len(p.iu)] or [Spots.empty()]
        return Spots(*(np.concatenate([getattr(p, f) for p in parts])
                       for f in ("iu", "iv", "peak", "world", "kind", "obj")))

    def __len__(self) -> int:
        return len(self.iu)


@dataclass
class FrameTruth:
    """What one frame shows, per image row iv (pv rows).

    iu: exact sub-pixel column of the stripe centre where the laser's first hit on the
    row's ray is in the image and seen by the camera (NaN otherwise; faint hits, e.g. on the
    mirror, are lit too: see peak). scanner / world: that hit (NaN where not lit).
    peak: its expected laser response in counts before noise and clipping (0 where not lit).
    obj: the object the laser hits first (-1: none, or beyond the image's reach), also where
    the camera does not see it. spurious: the other laser spots (mirror bounces and
    reflections). lamps: (name, iu, iv) of the lamps drawn (images only).
    """

    theta: float
    pose: np.ndarray
    iv: np.ndarray
    iu: np.ndarray
    peak: np.ndarray
    scanner: np.ndarray
    world: np.ndarray
    obj: np.ndarray
    spurious: Spots
    lamps: list = field(default_factory=list)

    @property
    def lit(self) -> np.ndarray:
        return np.isfinite(self.iu)


@dataclass
class _Light:
    truth: FrameTruth
    R: np.ndarray
    C: np.ndarray


def _project(camera: Camera, R: np.ndarray, C: np.ndarray, p_w: np.ndarray) -> tuple[np.ndarray, ...]:
    """(iu, iv, in front) of world points for the camera at (R, C)."""
    pc = (p_w - C) @ R
    with np.errstate(divide="ignore", invalid="ignore"):
        iu, iv = camera.project(pc)
    return iu, iv, pc[:, 1] > 1e-9


def _in_image(camera: Camera, iu, iv) -> np.ndarray:
    return (iu >= 0) & (iu <= camera.pu - 1) & (iv >= 0) & (iv <= camera.pv - 1)


def _seen(g, C: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distance, visible) of world points p from the camera centre C (occlusion by g)."""
    v = p - C
    dist = np.linalg.norm(v, axis=1)
    t, _, _ = cast(g, C, v / dist[:, None])
    return dist, t >= dist - _TOL


def _light(scene: Scene, pose_se2, theta: float, camera: Camera, power: float) -> _Light:
    """The laser's first hit per row, what the camera sees of it, and the spurious spots."""
    R, C = camera_pose(pose_se2, theta, camera)
    rows = np.arange(camera.pv)
    origin = C + R @ (-camera.a, 0.0, 0.0)
    dirs = camera.laser_dirs(rows) @ R.T
    reach = camera.far_reach()
    along = R @ (math.cos(camera.L), math.sin(camera.L), 0.0)
    tri = np.array([origin[:2], C[:2], origin[:2] + reach * along[:2]])
    local = _prune(scene, tri)    # every ray that can reach the image lies over this triangle

    t, obj, nrm = cast(local, origin, dirs)
    t[t * np.hypot(dirs[:, 0], dirs[:, 1]) > reach] = np.inf     # beyond the image: pruned geometry unsure
    obj[~np.isfinite(t)] = -1
    hit = origin + np.where(np.isfinite(t), t, np.nan)[:, None] * dirs
    ok = obj >= 0
    base = np.zeros(camera.pv)       # light leaving the hit per unit camera distance
    base[ok] = power * scene.albedo[obj[ok]] * np.abs(np.sum(dirs[ok] * nrm[ok], axis=1)) / t[ok]

    iu = np.full(camera.pv, np.nan)
    peak = np.zeros(camera.pv)
    u, _, front = _project(camera, R, C, np.where(ok[:, None], hit, C + R[:, 1]))
    cand = np.flatnonzero(ok & front & (u >= 0) & (u <= camera.pu - 1))
    dist, vis = _seen(local, C, hit[cand])
    lit = cand[vis]
    iu[lit] = u[lit]
    peak[lit] = base[lit] / dist[vis]
    world = np.full((camera.pv, 3), np.nan)
    world[lit] = hit[lit]
    x, y, heading = (float(v) for v in pose_se2)
    c, s = math.cos(heading), math.sin(heading)
    rel = world - (x, y, 0.0)
    scanner = np.column_stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]])

    spur = []
    for o in scene.glossy_objects:
        spur.append(_bounce(scene, camera, R, C, o, dirs, t, obj, nrm, hit, power))
        spur.append(_reflection(scene, camera, R, C, o, hit, obj, base))
    truth = FrameTruth(theta=float(theta), pose=np.array(pose_se2, dtype=np.float64), iv=rows, iu=iu, peak=peak,
                       scanner=scanner, world=world, obj=obj, spurious=Spots.concat(spur))
    return _Light(truth, R, C)


def _bounce(scene, camera, R, C, o, dirs, t, obj, nrm, hit, power) -> Spots:
    """The laser mirrored by object o's glossy face, seen where it lands (one bounce)."""
    k, sign, _ = scene.glossy_face(o)
    sel = np.flatnonzero((obj == o) & (nrm[:, k] * sign > 0.5))
    if not len(sel):
        return Spots.empty()
    n = np.zeros(3)
    n[k] = sign
    d2 = dirs[sel] - 2.0 * (dirs[sel] @ n)[:, None] * n
    start = hit[sel] + _OFFSET * n
    t2, obj2, n2 = cast(scene, start, d2)
    ok = obj2 >= 0
    p2 = start + np.where(ok, t2, 0.0)[:, None] * d2
    u, v, front = _project(camera, R, C, p2)
    ok &= front & _in_image(camera, u, v)
    dist, vis = _seen(scene, C, np.where(ok[:, None], p2, C + R[:, 1]))
    ok &= vis
    light = np.zeros(len(sel))
    m = np.flatnonzero(ok)
    light[m] = (scene.specular[o] * power * scene.albedo[obj2[m]] * np.abs(np.sum(d2[m] * n2[m], axis=1))
                / ((t[sel[m]] + t2[m]) * dist[m]))
    return _rasterize(camera, sel, u, v, light, p2, ok, obj2, kind=1, o=o)


def _reflection(scene, camera, R, C, o, hit, obj, base) -> Spots:
    """Lit points as the camera sees them mirrored in object o's glossy face."""
    k, sign, c = scene.glossy_face(o)
    if sign * (C[k] - c) <= 0:
        return Spots.empty()            # the camera is behind the face
    box = scene.geom.boxes[o]
    sel = np.flatnonzero((obj >= 0) & (obj != o) & (base > 0))
    sel = sel[sign * (hit[sel, k] - c) > 1e-4]          # lit points in front of the face, not on it
    p = hit[sel]
    virt = p.copy()
    virt[:, k] = 2.0 * c - p[:, k]
    f = (c - C[k]) / (virt[:, k] - C[k])
    m = C + f[:, None] * (virt - C)                      # where the camera's ray meets the face
    others = [j for j in range(3) if j != k]
    on_face = np.all((m[:, others] >= box[others]) & (m[:, others] <= box[[j + 3 for j in others]]), axis=1)
    u, v, front = _project(camera, R, C, virt)
    ok = on_face & front & _in_image(camera, u, v)
    idx = np.flatnonzero(ok)
    if len(idx):
        to_face = np.linalg.norm(m[idx] - C, axis=1)
        ray = (virt[idx] - C) / np.linalg.norm(virt[idx] - C, axis=1)[:, None]
        t1, _, _ = cast(scene, C, ray)
        n = np.zeros(3)
        n[k] = sign
        start = m[idx] + _OFFSET * n
        back = p[idx] - start
        blen = np.linalg.norm(back, axis=1)
        t2, _, _ = cast(scene, start, back / blen[:, None])
        ok[idx] = (t1 >= to_face - _TOL) & (t2 >= blen - _TOL)
    light = np.zeros(len(sel))
    good = np.flatnonzero(ok)
    light[good] = scene.specular[o] * base[sel[good]] / np.linalg.norm(virt[good] - C, axis=1)
    return _rasterize(camera, sel, u, v, light, virt, ok, obj[sel], kind=2, o=o)


def _rasterize(camera, rows, u, v, light, pts, ok, obj, kind, o, max_gap=0.05, max_rows=64) -> Spots:
    """Spots at every image row that the polyline of spurious samples crosses.

    The samples come from consecutive laser rows (rows); neighbours on the same object and
    less than max_gap apart are joined, so a mirrored stripe is continuous in the image as
    a real one is, wherever it runs. Half-open row intervals: a shared vertex is drawn once.
    """
    n = camera.pv
    full = lambda a, fill: np.full((n,) + a.shape[1:], fill, dtype=a.dtype)   # noqa: E731
    U, V, I, P, K, B = full(u, np.nan), full(v, np.nan), full(light, 0.0), full(pts, np.nan), full(ok, False), \
        full(obj, -1)
    U[rows], V[rows], I[rows], P[rows], K[rows], B[rows] = u, v, light, pts, ok, obj
    seg = K[:-1] & K[1:] & (B[:-1] == B[1:])
    seg[seg] = np.linalg.norm(P[1:][seg] - P[:-1][seg], axis=1) < max_gap
    s = np.flatnonzero(seg)
    v0, v1 = V[s], V[s + 1]
    lo, hi = np.ceil(np.minimum(v0, v1)), np.ceil(np.maximum(v0, v1))
    cnt = (hi - lo).astype(np.intp)
    cnt[cnt > max_rows] = 0
    j = np.repeat(np.arange(len(s)), cnt)
    r = lo[j] + (np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt))
    f = ((r - v0[j]) / (v1[j] - v0[j]))[:, None]
    a, b = s[j], s[j] + 1
    iu = (U[a] + f[:, 0] * (U[b] - U[a]))
    peak = I[a] + f[:, 0] * (I[b] - I[a])
    world = P[a] + f * (P[b] - P[a])
    used = np.zeros(n, dtype=bool)
    used[s] = used[s + 1] = True
    iso = np.flatnonzero(K & ~used)                  # lone samples: a spot in their nearest row
    iu = np.concatenate([iu, U[iso]])
    iv = np.concatenate([r, np.rint(V[iso])]).astype(np.intp)
    peak = np.concatenate([peak, I[iso]])
    world = np.concatenate([world, P[iso]])
    keep = (iv >= 0) & (iv < camera.pv) & (iu >= 0) & (iu <= camera.pu - 1) & (peak > 0)
    m = int(keep.sum())
    return Spots(iu[keep], iv[keep], peak[keep], world[keep], np.full(m, kind, dtype=np.intp),
                 np.full(m, o, dtype=np.intp))


# --------------------------------------------------------------------------- images


LASER_POWER = 250.0   # counts from a white Lambertian surface 1 m from both at normal incidence
LASER_COLOURS = {     # channel response to each laser: a little bleeds into the others
    "red": (1.0, 0.08, 0.05),
    "green": (0.12, 1.0, 0.18),
    "blue": (0.05, 0.2, 1.0),
}


@dataclass(frozen=True)
class Ambient:
    """Room light: a smooth background that moves with the view direction, and the scene's lamps."""

    level: float = 20.0                    # mean background, counts
    tint: tuple = (1.0, 0.92, 0.8)         # warm indoor light
    variation: float = 0.5                 # relative swing of the background
    lamps: bool = True


def _colour(laser_colour) -> np.ndarray:
    return np.asarray(LASER_COLOURS[laser_colour] if isinstance(laser_colour, str) else laser_colour, dtype=np.float32)


def _background(camera: Camera, pose_se2, theta: float, amb: Ambient) -> np.ndarray:
    """(pv, pu, 3) float32: a smooth function of the world direction (separable: cheap)."""
    az = float(pose_se2[2]) + theta - math.pi / 2 + camera.phi(np.arange(camera.pu))
    el = camera.eps(np.arange(camera.pv))
    col = 1.0 + amb.variation * (0.3 * np.sin(az + 0.7) + 0.2 * np.sin(3.0 * az + 2.1))
    row = 1.0 + amb.variation * 0.5 * np.sin(2.0 * el + 0.4)
    tint = amb.level * np.asarray(amb.tint, dtype=np.float32)
    return (row.astype(np.float32)[:, None, None] * col.astype(np.float32)[None, :, None]) * tint


def _splat(img: np.ndarray, rows, iu, peak, colour: np.ndarray, fwhm: float) -> None:
    """Add a Gaussian stripe profile across each row (in place)."""
    if not len(rows):
        return
    sigma = fwhm / (2.0 * math.sqrt(2.0 * math.log(2.0)))
    k = int(math.ceil(3.5 * sigma))
    cols = np.rint(iu).astype(np.intp)[:, None] + np.arange(-k, k + 1)
    val = (peak[:, None] * np.exp(-0.5 * ((cols - iu[:, None]) / sigma) ** 2)).astype(np.float32)
    inside = (cols >= 0) & (cols < img.shape[1])
    rr, cc, vv = np.broadcast_to(rows[:, None], cols.shape)[inside], cols[inside], val[inside]
    for ch in range(3):
        np.add.at(img[..., ch], (rr, cc), vv * colour[ch])


def _draw_lamps(img, scene: Scene, camera: Camera, R, C) -> list:
    """Glowing blobs of the lamps in view and not hidden (they light nothing: ambient only)."""
    drawn = []
    for lamp in scene.lamps:
        pos = np.asarray(lamp.position)
        pc = (pos - C) @ R
        dist = float(np.linalg.norm(pc))
        if pc[1] <= 0.05:
            continue
        iu, iv = (float(x) for x in camera.project(pc))
        ang = math.atan2(lamp.radius, dist)
        su, sv = max(ang / camera.qu * camera.pu, 1.0), max(ang / camera.qv * camera.pv, 1.0)
        u0, u1 = max(int(iu - 4 * su), 0), min(int(iu + 4 * su) + 1, camera.pu)
        v0, v1 = max(int(iv - 4 * sv), 0), min(int(iv + 4 * sv) + 1, camera.pv)
        if u0 >= u1 or v0 >= v1:
            continue
        t, _, _ = cast(scene, C, (pos - C) / dist)
        if t[0] < dist - lamp.radius:
            continue
        gu = np.exp(-0.5 * ((np.arange(u0, u1) - iu) / su) ** 2)
        gv = np.exp(-0.5 * ((np.arange(v0, v1) - iv) / sv) ** 2)
        img[v0:v1, u0:u1] += (gv[:, None, None] * gu[None, :, None] * np.asarray(lamp.rgb)).astype(np.float32)
        drawn.append((lamp.name, iu, iv))
    return drawn


def render_frame(scene: Scene, pose_se2, theta: float, camera: Camera = Camera(), laser_colour="green",
                 ambient: Ambient | None = Ambient(), noise: float = 2.0, seed: int = 0, *,
                 laser_power: float = LASER_POWER, stripe_fwhm: float = 1.5,
                 shot: float = 0.25) -> tuple[np.ndarray, FrameTruth]:
    """(image uint8 (pv, pu, 3), truth) of one turntable step.

    laser_colour: "red", "green", "blue" or a channel response (3,). ambient: None for a
    dark room. noise: read noise sigma in counts; shot: variance per count of signal.
    stripe_fwhm: the stripe's full width at half maximum across the row, px.
    """
    light = _light(scene, pose_se2, theta, camera, laser_power)
    tr = light.truth
    img = (_background(camera, pose_se2, theta, ambient) if ambient is not None
           else np.zeros((camera.pv, camera.pu, 3), dtype=np.float32))
    colour = _colour(laser_colour)
    lit = np.flatnonzero(tr.lit)
    sp = tr.spurious
    _splat(img, np.concatenate([lit, sp.iv]), np.concatenate([tr.iu[lit], sp.iu]),
           np.concatenate([tr.peak[lit], sp.peak]), colour, stripe_fwhm)
    if ambient is not None and ambient.lamps:
        tr.lamps = _draw_lamps(img, scene, camera, light.R, light.C)
    rng = np.random.default_rng(seed)
    if noise > 0 or shot > 0:
        sigma = np.sqrt(np.float32(noise * noise) + np.float32(shot) * np.maximum(img, 0.0))
        img += sigma * rng.standard_normal(img.shape, dtype=np.float32)
    np.clip(img, 0.0, 255.0, out=img)
    img += 0.5
    return img.astype(np.uint8), tr


# --------------------------------------------------------------------------- stripes


@dataclass
class Stripes:
    """What a robot that extracts the stripe itself sends: per row the brightest laser spot.

    iu: sub-pixel column (NaN: nothing above threshold), peak: its response (0..255, 0: none).
    source: 0 the row's own laser hit, 1 / 2 a spurious spot (SPURIOUS_KINDS), -1 none;
    the robot cannot know it: it is there for checks.
    """

    theta: float
    iv: np.ndarray
    iu: np.ndarray
    peak: np.ndarray
    source: np.ndarray


def render_stripes(scene: Scene, pose_se2, theta: float, camera: Camera = Camera(), *, threshold: float = 10.0,
                   jitter: float = 0.0, seed: int = 0,
                   laser_power: float = LASER_POWER) -> tuple[Stripes, FrameTruth]:
    """(stripes, truth) of one turntable step without an image: the fast path for long runs.

    jitter: Gaussian sub-pixel noise (px) on the reported columns (speckle, extraction).
    """
    tr = _light(scene, pose_se2, theta, camera, laser_power).truth
    lit = np.flatnonzero(tr.lit)
    sp = tr.spurious
    rows = np.concatenate([lit, sp.iv])
    iu = np.concatenate([tr.iu[lit], sp.iu])
    peak = np.minimum(np.concatenate([tr.peak[lit], sp.peak]), 255.0)
    src = np.concatenate([np.zeros(len(lit), dtype=np.intp), sp.kind])
    order = np.lexsort((peak, rows))                  # the brightest spot of each row comes last
    rows, iu, peak, src = rows[order], iu[order], peak[order], src[order]
    last = np.flatnonzero(np.r_[rows[1:] != rows[:-1], True]) if len(rows) else np.zeros(0, dtype=np.intp)
    last = last[peak[last] >= threshold]
    out = Stripes(float(theta), np.arange(camera.pv), np.full(camera.pv, np.nan), np.zeros(camera.pv),
                  np.full(camera.pv, -1, dtype=np.intp))
    r = rows[last]
    out.iu[r] = iu[last]
    if jitter > 0:
        out.iu[r] += jitter * np.random.default_rng(seed).standard_normal(len(r))
        out.iu[r] = np.clip(out.iu[r], 0.0, camera.pu - 1)
    out.peak[r], out.source[r] = peak[last], src[last]
    return out, tr


def scan(scene: Scene, pose_se2, camera: Camera = Camera(), steps: int = 320, *, images: bool = True,
         seed: int = 0, **kw) -> Iterator[tuple[float, np.ndarray | Stripes, FrameTruth]]:
    """One 360-deg turn of the turntable: (theta, image or stripes, truth) for theta = 2 pi k / steps.

    kw go to render_frame (images=True) or render_stripes; each step has its own noise seed.
    """
    seeds = np.random.SeedSequence(seed).generate_state(steps)
    for k in range(steps):
        theta = 2.0 * math.pi * k / steps
        if images:
            img, tr = render_frame(scene, pose_se2, theta, camera, seed=int(seeds[k]), **kw)
            yield theta, img, tr
        else:
            st, tr = render_stripes(scene, pose_se2, theta, camera, seed=int(seeds[k]), **kw)
            yield theta, st, tr


def turntable_frame(payload, theta: float, camera: Camera = Camera(), *, laser_colour: str = "green",
                    stamp: float = 1000.0, seq: int = 0, scan_id: int = 0, step: int = 0, steps: int = 320):
    """A proto.TurntableFrame of an image or Stripes (rows without a stripe: column -1), for the service."""
    from proto import TurntableFrame
    from proto.models import LineLaserScanner

    scanner = LineLaserScanner(pu=camera.pu, pv=camera.pv, qu=camera.qu, qv=camera.qv, boom=camera.a,
                               laser_angle=camera.L, mount_height=camera.h, laser_colour=laser_colour)
    common = dict(stamp=stamp, seq=seq, scan_id=scan_id, step=step, steps=steps, turntable_angle=float(theta),
                  scanner=scanner)
    if isinstance(payload, Stripes):
        cols = np.where(np.isfinite(payload.iu), payload.iu, -1.0).astype(np.float32)
        return TurntableFrame(stripe_rows=payload.iv.astype(np.float32), stripe_columns=cols,
                              stripe_peaks=payload.peak.astype(np.float32), **common)
    return TurntableFrame(image=np.asarray(payload, dtype=np.uint8), **common)
