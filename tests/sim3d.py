"""A spinning-laser simulator with ground truth (issue 5): box scenes, vectorized ray casting,
a robot driving waypoints, and odometry that over-estimates rotation (Achim's robot).

Everything is deterministic given the seed. Conventions: world z up, floor at z = 0; robot
poses are (x, y, theta) with theta continuous (never wrapped); sweeps are real
proto.SpinningSweep messages whose points follow spin_geometry's formula.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from frontends.spin_geometry import line_transforms
from proto import Pose3D, SpinningSweep

__all__ = [
    "Scene", "flat", "corridor", "open_field", "cast", "SpinLaser", "OdometryError", "Drive",
    "simulate_drive", "simulate_sweep", "trajectory", "tour", "min_clearance", "footprint_clearance", "FLAT_ROOMS",
    "OBSTACLE_HEIGHT",
]

WALL = 0.1       # wall and slab thickness, m
CEILING = 2.6    # m
_CHUNK = 1 << 18  # ray-box pairs per block of the vectorized loops (bounds memory to a few MB)
_EPS_DIR = 1e-12  # direction components below this are treated as this (no 0 * inf = NaN)
OBSTACLE_HEIGHT = 1.2  # boxes starting below this block the robot (its body and laser are under it)

# --------------------------------------------------------------------------- scenes


@dataclass(frozen=True, eq=False)
class Scene:
    """Solid axis-aligned boxes. sky: no ceiling, space above the boxes is open (planes())."""

    boxes: np.ndarray            # (M, 6) [xmin, ymin, zmin, xmax, ymax, zmax]
    names: tuple[str, ...]       # one per box: "wall", "floor", "ceiling", "table", "chair", ...
    sky: bool = False

    def __post_init__(self):
        b = np.array(self.boxes, dtype=np.float64).reshape(-1, 6)
        if len(self.names) != len(b) or not (b[:, 3:] > b[:, :3]).all():
            raise ValueError("need one name per box and xmax > xmin etc. for every box")
        b.flags.writeable = False
        object.__setattr__(self, "boxes", b)
        object.__setattr__(self, "names", tuple(self.names))

    def __len__(self) -> int:
        return len(self.names)

    def select(self, name: str) -> np.ndarray:
        """Boolean mask of the boxes called name."""
        return np.array([n == name for n in self.names], dtype=bool)

    def moved(self, name: str, dx: float, dy: float) -> "Scene":
        """The scene with every box called name shifted (e.g. the chair moved between passes)."""
        mask = self.select(name)
        if not mask.any():
            raise KeyError(f"no box called {name!r}")
        b = self.boxes.copy()
        b[mask] += [dx, dy, 0.0, dx, dy, 0.0]
        return replace(self, boxes=b)

    def nearest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance to the nearest box surface, index of that box) of each point (N, 3)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        centre = (self.boxes[:, :3] + self.boxes[:, 3:]) / 2
        half = (self.boxes[:, 3:] - self.boxes[:, :3]) / 2
        dist, idx = np.empty(len(p)), np.empty(len(p), dtype=np.intp)
        step = max(1, _CHUNK // max(len(self), 1))
        for s in range(0, len(p), step):
            q = np.abs(p[s:s + step, None, :] - centre) - half       # (n, M, 3)
            outside = np.linalg.norm(np.maximum(q, 0.0), axis=2)
            inside = np.minimum(q.max(axis=2), 0.0)                   # <= 0 inside the box
            d = np.abs(outside + inside)                              # |signed distance| = to the surface
            idx[s:s + step] = d.argmin(axis=1)
            dist[s:s + step] = d[np.arange(len(d)), idx[s:s + step]]
        return dist, idx

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) distance of each point to the nearest box surface."""
        return self.nearest(points)[0]

    def planes(self, min_area: float = 0.0) -> list[tuple[np.ndarray, float, np.ndarray, np.ndarray]]:
        """Ground-truth planar faces (normal, offset, bbox_min, bbox_max), normal . x + offset = 0.

        Normals point out of the box, into free space (towards a sensor that sees the face).
        A face counts as visible if a 5 x 5 grid of points just in front of it has one
        point in free space: not inside a box and inside the scene's bounds (so the outer
        sides of the outer walls and the underside of the floor are left out). The bbox is
        the whole face even where part of it is covered (e.g. the floor under the walls).
        """
        lo_b, hi_b = self.boxes[:, :3].min(axis=0), self.boxes[:, 3:].max(axis=0)
        if self.sky:
            hi_b = hi_b + [0.0, 0.0, np.inf]
        out = []
        g = (np.arange(5) + 0.5) / 5
        for box in self.boxes:
            lo, hi = box[:3], box[3:]
            for axis in range(3):
                u, v = [k for k in range(3) if k != axis]
                area = (hi[u] - lo[u]) * (hi[v] - lo[v])
                for sign, at in ((-1.0, lo[axis]), (1.0, hi[axis])):
                    if area < min_area:
                        continue
                    pts = np.empty((25, 3))
                    pts[:, u] = np.repeat(lo[u] + g * (hi[u] - lo[u]), 5)
                    pts[:, v] = np.tile(lo[v] + g * (hi[v] - lo[v]), 5)
                    pts[:, axis] = at + sign * 1e-6
                    if not self._free(pts, lo_b, hi_b).any():
                        continue
                    n = np.zeros(3)
                    n[axis] = sign
                    fmin, fmax = lo.copy(), hi.copy()
                    fmin[axis] = fmax[axis] = at
                    out.append((n, float(-sign * at), fmin, fmax))
        return out

    def _free(self, pts: np.ndarray, lo_b: np.ndarray, hi_b: np.ndarray) -> np.ndarray:
        inside_any = ((pts[:, None, :] >= self.boxes[:, :3]) & (pts[:, None, :] <= self.boxes[:, 3:])).all(2).any(1)
        in_bounds = ((pts > lo_b) & (pts < hi_b)).all(axis=1)
        return in_bounds & ~inside_any


def _box(x0, y0, z0, x1, y1, z1) -> list[float]:
    return [x0, y0, z0, x1, y1, z1]


def _room_shell(x0: float, y0: float, x1: float, y1: float, height: float) -> tuple[list, list]:
    """Floor, ceiling and four walls (outside the interior [x0, x1] x [y0, y1])."""
    t = WALL
    boxes = [
        _box(x0 - t, y0 - t, -t, x1 + t, y1 + t, 0.0),
        _box(x0 - t, y0 - t, height, x1 + t, y1 + t, height + t),
        _box(x0 - t, y0 - t, 0.0, x1 + t, y0, height),
        _box(x0 - t, y1, 0.0, x1 + t, y1 + t, height),
        _box(x0 - t, y0, 0.0, x0, y1, height),
        _box(x1, y0, 0.0, x1 + t, y1, height),
    ]
    return boxes, ["floor", "ceiling", "wall", "wall", "wall", "wall"]


def _table(x0, y0, x1, y1, height=0.75) -> list[list[float]]:
    top = _box(x0, y0, height - 0.04, x1, y1, height)
    legs = [_box(x, y, 0.0, x + 0.05, y + 0.05, height - 0.04)
            for x in (x0 + 0.05, x1 - 0.1) for y in (y0 + 0.05, y1 - 0.1)]
    return [top] + legs


def _chair(x0, y0, back_south: bool = True) -> list[list[float]]:
    """A 0.45 m chair: seat at 0.45 m, a backrest up to 0.95 m, four legs."""
    s = 0.45
    seat = _box(x0, y0, 0.43, x0 + s, y0 + s, 0.47)
    by = y0 if back_south else y0 + s - 0.05
    back = _box(x0, by, 0.47, x0 + s, by + 0.05, 0.95)
    legs = [_box(x, y, 0.0, x + 0.04, y + 0.04, 0.43) for x in (x0, x0 + s - 0.04) for y in (y0, y0 + s - 0.04)]
    return [seat, back] + legs


def _shelves(x0, y0, x1, y1, height=2.0, boards=5) -> list[list[float]]:
    """Open shelves: two side panels (along the longer horizontal axis' ends) and boards."""
    along_x = (x1 - x0) >= (y1 - y0)
    if along_x:
        sides = [_box(x0, y0, 0.0, x0 + 0.02, y1, height), _box(x1 - 0.02, y0, 0.0, x1, y1, height)]
    else:
        sides = [_box(x0, y0, 0.0, x1, y0 + 0.02, height), _box(x0, y1 - 0.02, 0.0, x1, y1, height)]
    zs = np.linspace(0.05, height - 0.02, boards)
    return sides + [_box(x0, y0, z, x1, y1, z + 0.02) for z in zs]


# Interiors of the two rooms of flat(), [xmin, ymin, xmax, ymax]; the door joins them at y in DOOR_Y.
FLAT_ROOMS = ((0.0, 0.0, 5.95, 5.0), (6.05, 0.0, 12.0, 5.0))
DOOR_Y = (1.9, 3.1)
DOOR_HEIGHT = 2.1


def flat(seed: int = 0) -> Scene:
    """Two furnished rooms (about 6 x 5 m) joined by a 1.2 m door; 2.6 m ceiling.

    seed shifts each piece of furniture by up to 0.1 m (along its wall for pieces against
    one), always keeping tour()'s 0.5 m clearance.
    """
    rng = np.random.default_rng(seed)
    boxes, names = _room_shell(0.0, 0.0, 12.0, 5.0, CEILING)
    # the dividing wall at x = 6 with its door and lintel
    boxes += [_box(5.95, 0.0, 0.0, 6.05, DOOR_Y[0], CEILING), _box(5.95, DOOR_Y[1], 0.0, 6.05, 5.0, CEILING),
              _box(5.95, DOOR_Y[0], DOOR_HEIGHT, 6.05, DOOR_Y[1], CEILING)]
    names += ["wall"] * 3

    def add(name: str, parts: list, free_x: bool = True, free_y: bool = True) -> None:
        dx, dy = rng.uniform(-0.1, 0.1, 2) * [free_x, free_y]
        boxes.extend([[b[0] + dx, b[1] + dy, b[2], b[3] + dx, b[4] + dy, b[5]] for b in parts])
        names.extend([name] * len(parts))

    # room A (x < 6): table by the north wall, its chair, a cabinet on the south wall, shelves on the west wall
    add("table", _table(0.8, 3.85, 2.4, 4.65))
    add("chair", _chair(1.4, 3.35))
    add("cabinet", [_box(2.5, 0.0, 0.0, 3.7, 0.55, 1.9)], free_y=False)
    add("shelves", _shelves(0.0, 0.3, 0.35, 2.1), free_x=False)
    # room B (x > 6): a table in the middle, shelves on the north wall, a low cabinet on the east wall
    add("table", _table(8.3, 2.3, 9.7, 2.9))
    add("shelves", _shelves(9.0, 4.65, 11.0, 5.0), free_y=False)
    add("cabinet", [_box(11.45, 2.0, 0.0, 12.0, 3.2, 1.2)], free_x=False)
    return Scene(np.array(boxes), tuple(names))


def corridor(length: float = 40.0, width: float = 2.0, height: float = 2.6) -> Scene:
    """A long featureless corridor along x, centred on the origin, open at both ends (degenerate along x)."""
    x0, x1, y0, y1, t = -length / 2, length / 2, -width / 2, width / 2, WALL
    boxes = [
        _box(x0, y0 - t, -t, x1, y1 + t, 0.0),
        _box(x0, y0 - t, height, x1, y1 + t, height + t),
        _box(x0, y0 - t, 0.0, x1, y0, height),
        _box(x0, y1, 0.0, x1, y1 + t, height),
    ]
    return Scene(np.array(boxes), ("floor", "ceiling", "wall", "wall"))


def open_field() -> Scene:
    """Most beams get no return: a 5 x 5 m patch of ground round the origin and one wall 20 m ahead.

    Why a patch and not a plain: this sensor's beams crowd round its spin axis, which points
    20 deg down, so on an endless floor ~60 % of the beams would return. The patch stands in
    for dark ground that returns nothing beyond a few metres at grazing incidence.
    """
    boxes = [_box(-2.5, -2.5, -WALL, 2.5, 2.5, 0.0), _box(20.0, -5.0, 0.0, 20.0 + WALL, 5.0, 3.0)]
    return Scene(np.array(boxes), ("floor", "wall"), sky=True)


# --------------------------------------------------------------------------- ray casting


def cast(scene: Scene, origins: np.ndarray, dirs: np.ndarray, max_range: float = np.inf) -> np.ndarray:
    """(N,) distance along each unit direction to the first box surface; inf if none within max_range.

    Slab method over rays x boxes, in blocks of _CHUNK pairs. A ray starting inside a box
    ignores that box (its entry lies behind the origin).
    """
    d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    o = np.broadcast_to(np.asarray(origins, dtype=np.float64), d.shape).reshape(-1, 3)
    out = _cast_boxes(scene.boxes, o, d)
    out[out > max_range] = np.inf
    return out


def _cast_boxes(boxes: np.ndarray, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    out = np.full(len(d), np.inf)
    if not len(boxes):
        return out
    d = np.where(np.abs(d) < _EPS_DIR, np.where(d < 0, -_EPS_DIR, _EPS_DIR), d)
    inv = 1.0 / d
    oi = o * inv                                  # (N, 3): slab t = bound * inv - o * inv
    lo, hi = boxes[:, :3], boxes[:, 3:]
    step = max(1, _CHUNK // len(boxes))
    for s in range(0, len(d), step):
        out[s:s + step] = _cast_block(lo, hi, inv[s:s + step], oi[s:s + step])
    return out


def _cast_block(lo: np.ndarray, hi: np.ndarray, inv: np.ndarray, oi: np.ndarray) -> np.ndarray:
    near = far = None
    for k in range(3):  # per axis on (n, M) planes: no (n, M, 3) temporaries
        t1 = np.multiply.outer(inv[:, k], lo[:, k])
        t1 -= oi[:, k, None]
        t2 = np.multiply.outer(inv[:, k], hi[:, k])
        t2 -= oi[:, k, None]
        tn, tf = np.minimum(t1, t2), np.maximum(t1, t2, out=t1)
        if near is None:
            near, far = tn, tf
        else:
            np.maximum(near, tn, out=near)
            np.minimum(far, tf, out=far)
    near[(near > far) | (near <= 0.0)] = np.inf
    return near.min(axis=1)


# --------------------------------------------------------------------------- the sensor


@dataclass(frozen=True)
class SpinLaser:
    """The seed's sensor: a Hokuyo (1081 beams over 270 deg) spinning about an axis 20 deg below horizontal."""

    beams: int = 1081
    fov_deg: float = 270.0
    lines_per_sweep: int = 60
    sweep_period: float = 1.4        # s, one half revolution = one full 3D sweep
    tilt_deg: float = 20.0           # spin axis below horizontal (points forward and down)
    mount_xyz: tuple = (0.1, 0.0, 1.0)
    range_noise: float = 0.01        # m, Gaussian truncated at 3 sigma
    range_min: float = 0.1
    range_max: float = 30.0

    def mount_pose(self) -> Pose3D:
        x, y, z = self.mount_xyz
        return Pose3D(x=x, y=y, z=z, pitch=math.radians(self.tilt_deg))

    @property
    def angle_min(self) -> float:
        return -math.radians(self.fov_deg) / 2

    @property
    def angle_increment(self) -> float:
        return math.radians(self.fov_deg) / (self.beams - 1)

    @property
    def line_period(self) -> float:
        return self.sweep_period / self.lines_per_sweep

    def encoder_angle(self, line: np.ndarray) -> np.ndarray:
        """Encoder angle of global scanline k, wrapped to [0, 2 pi) as a real encoder reports it."""
        return np.mod(np.asarray(line) * (math.pi / self.lines_per_sweep), 2 * math.pi)

    def beam_angles(self) -> np.ndarray:
        return self.angle_min + np.arange(self.beams) * self.angle_increment


def _base_matrices(poses: np.ndarray) -> np.ndarray:
    """(n, 4, 4) base_link -> world of planar poses (x, y, theta), z = 0."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    m = np.zeros((len(poses), 4, 4))
    m[:, 0, 0], m[:, 0, 1], m[:, 1, 0], m[:, 1, 1] = c, -s, s, c
    m[:, 2, 2] = m[:, 3, 3] = 1.0
    m[:, 0, 3], m[:, 1, 3] = poses[:, 0], poses[:, 1]
    return m


def _cast_lines(scene: Scene, laser: SpinLaser, poses: np.ndarray, angles: np.ndarray,
                rng: np.random.Generator) -> np.ndarray:
    """(L, B) float32 measured ranges of scanlines shot from robot poses (L, 3); 0 = no return.

    Each scanline is cast from one pose: the ~23 ms a line takes is ignored (the robot
    moves < 1 cm and turns < 1 deg in it); the motion between lines is simulated.
    """
    t = _base_matrices(poses) @ line_transforms(angles, laser.mount_pose().matrix())   # (L, 4, 4)
    a = laser.beam_angles()
    dirs = t[:, None, :3, 0] * np.cos(a)[None, :, None] + t[:, None, :3, 1] * np.sin(a)[None, :, None]
    r = np.empty(dirs.shape[:2])
    crossed = _boxes_crossing_planes(scene.boxes, t[:, :3, 2], t[:, :3, 3])
    for i in range(len(t)):  # per line, only the boxes its plane crosses: ~1/3 of a room's
        r[i] = _cast_boxes(scene.boxes[crossed[i]], np.broadcast_to(t[i, :3, 3], dirs[i].shape), dirs[i])
    r[r > laser.range_max] = np.inf
    noise = np.clip(rng.standard_normal(r.shape), -3.0, 3.0) * laser.range_noise
    r = np.maximum(r + noise, 0.0)
    r[~(r <= laser.range_max)] = 0.0  # no return (inf, or pushed beyond range by the noise)
    return r.astype(np.float32)


def _boxes_crossing_planes(boxes: np.ndarray, normals: np.ndarray, origins: np.ndarray) -> np.ndarray:
    """(L, M) True where box m meets the plane through origins[l] with normal normals[l]."""
    centre, half = (boxes[:, :3] + boxes[:, 3:]) / 2, (boxes[:, 3:] - boxes[:, :3]) / 2
    off = np.abs(normals @ centre.T - np.einsum("lk,lk->l", normals, origins)[:, None])
    return off <= np.abs(normals) @ half.T + 1e-9


def simulate_sweep(scene: Scene, pose=(0.0, 0.0, 0.0), *, laser: SpinLaser = SpinLaser(), seed: int = 0,
                   t0: float = 1000.0, seq: int = 0) -> SpinningSweep:
    """One sweep from a robot standing still at pose (x, y, theta); its first scanline at t0."""
    k = np.arange(laser.lines_per_sweep)
    stamps = t0 + k * laser.line_period
    poses = np.tile(np.asarray(pose, dtype=np.float64), (len(k), 1))
    ranges = _cast_lines(scene, laser, poses, laser.encoder_angle(k), np.random.default_rng(seed))
    return _message(laser, seq, laser.encoder_angle(k), stamps, ranges)


def _message(laser: SpinLaser, seq: int, angles, stamps, ranges) -> SpinningSweep:
    return SpinningSweep(stamp=float(stamps[-1]), seq=seq, mount=laser.mount_pose(), angle_min=laser.angle_min,
                         angle_increment=laser.angle_increment, range_min=laser.range_min,
                         range_max=laser.range_max, line_angles=angles, line_stamps=stamps, ranges=ranges)


# --------------------------------------------------------------------------- driving


@dataclass(frozen=True)
class OdometryError:
    """Wheel odometry that over-estimates rotation, as on the seed's robot."""

    rotation_scale: float = 1.08
    translation_scale: float = 1.0
    translation_noise: float = 0.005   # m per sqrt(m) travelled, per axis
    rotation_noise: float = 0.002      # rad per sqrt(rad) turned
    rate_hz: float = 50.0


def _interp_poses(stamps: np.ndarray, poses: np.ndarray, t) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    th = np.unwrap(poses[:, 2])  # theta is continuous already; unwrap guards hand-made arrays
    return np.stack([np.interp(t, stamps, poses[:, 0]), np.interp(t, stamps, poses[:, 1]),
                     np.interp(t, stamps, th)], axis=-1)


@dataclass
class Drive:
    """A simulated drive: the sweeps as the robot sends them, its odometry, and the truth."""

    scene: Scene
    sweeps: list[SpinningSweep]
    sweep_truth: np.ndarray     # (S, 3) true (x, y, theta) at each sweep's stamp
    truth_stamps: np.ndarray    # (T,) 200 Hz
    truth_poses: np.ndarray     # (T, 3), theta continuous
    odom_stamps: np.ndarray     # (K,) at OdometryError.rate_hz
    odom_poses: np.ndarray      # (K, 3) the erroneous odometry, starting at the true start pose
    second_pass_scene: Scene | None = None
    second_pass_from: float | None = None   # absolute time from which second_pass_scene was cast

    def truth_at(self, t) -> np.ndarray:
        """(3,) or (n, 3) true pose at time(s) t, interpolated (clamped outside the drive)."""
        return _interp_poses(self.truth_stamps, self.truth_poses, t)

    def odom_at(self, t) -> np.ndarray:
        """(3,) or (n, 3) odometry pose at time(s) t, interpolated (clamped outside the stream)."""
        return _interp_poses(self.odom_stamps, self.odom_poses, t)

    @property
    def duration(self) -> float:
        return float(self.truth_stamps[-1] - self.truth_stamps[0])


TRUTH_HZ = 200.0
ARC_BELOW = math.radians(20.0)   # heading errors below this are steered out while driving (arcs)
ARC_GAIN = 2.0                   # 1/s, turn rate per rad of heading error while driving
REACHED = 0.02                   # m


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def trajectory(waypoints, speed: float = 0.4, turn_rate: float = 0.6, max_seconds: float = 3600.0) -> np.ndarray:
    """(T, 3) truth at TRUTH_HZ: turn in place towards each waypoint, then drive to it.

    The last ARC_BELOW of each turn is done while driving, so every corner ends in an arc:
    turning while moving, which is what distorts sweeps. Exact unicycle steps.
    """
    dt = 1.0 / TRUTH_HZ
    wp = np.asarray(waypoints, dtype=np.float64)
    x, y = wp[0]
    th = math.atan2(wp[1, 1] - y, wp[1, 0] - x) if len(wp) > 1 else 0.0
    out = [(x, y, th)]
    for tx, ty in wp[1:]:
        while True:
            dist = math.hypot(tx - x, ty - y)
            e = _wrap(math.atan2(ty - y, tx - x) - th)
            if dist < REACHED or (dist < 0.1 and abs(e) > ARC_BELOW):  # there, or just past it
                break
            if abs(e) > ARC_BELOW:
                v, w = 0.0, math.copysign(turn_rate, e)
            else:
                v, w = min(speed, dist / dt), max(-turn_rate, min(turn_rate, ARC_GAIN * e))
            if abs(w) > 1e-9:
                x += v / w * (math.sin(th + w * dt) - math.sin(th))
                y -= v / w * (math.cos(th + w * dt) - math.cos(th))
            else:
                x += v * math.cos(th) * dt
                y += v * math.sin(th) * dt
            th += w * dt
            out.append((x, y, th))
            if len(out) > max_seconds * TRUTH_HZ:
                raise RuntimeError(f"the drive takes longer than {max_seconds} s: unreachable waypoints?")
    return np.array(out)


def _odometry(truth_at, t: np.ndarray, err: OdometryError, rng: np.random.Generator) -> np.ndarray:
    """(K, 3) odometry at stamps t: the true increments, scaled and noisy, integrated from the true start."""
    p = truth_at(t)
    dth = np.diff(p[:, 2])
    c, s = np.cos(p[:-1, 2]), np.sin(p[:-1, 2])
    dxy = np.diff(p[:, :2], axis=0)
    local = np.stack([c * dxy[:, 0] + s * dxy[:, 1], -s * dxy[:, 0] + c * dxy[:, 1]], axis=1)
    dist = np.linalg.norm(local, axis=1, keepdims=True)
    local = err.translation_scale * local + rng.standard_normal(local.shape) * err.translation_noise * np.sqrt(dist)
    dth = err.rotation_scale * dth + rng.standard_normal(dth.shape) * err.rotation_noise * np.sqrt(np.abs(dth))
    th = p[0, 2] + np.concatenate([[0.0], np.cumsum(dth)])
    c, s = np.cos(th[:-1]), np.sin(th[:-1])
    step = np.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1]], axis=1)
    xy = p[0, :2] + np.concatenate([np.zeros((1, 2)), np.cumsum(step, axis=0)])
    return np.column_stack([xy, th])


def simulate_drive(scene: Scene, waypoints, *, laser: SpinLaser = SpinLaser(), odometry: OdometryError = OdometryError(),
                   speed: float = 0.4, turn_rate: float = 0.6, seed: int = 0, t0: float = 1000.0,
                   second_pass_scene: Scene | None = None, second_pass_from: float | None = None) -> Drive:
    """Drive through waypoints (W, 2) on the floor (z = 0), sweeping all the way.

    The robot starts at waypoints[0] facing waypoints[1]; the laser starts at encoder
    angle 0 at t0 and the sweeps are consecutive half revolutions (the encoder angle
    continues from one to the next, wrapped to [0, 2 pi)). second_pass_from is in
    seconds after t0: scanlines from then on see second_pass_scene (e.g. the chair moved).
    """
    rng_laser, rng_odom = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    poses = trajectory(np.asarray(waypoints, dtype=np.float64), speed, turn_rate)
    stamps = t0 + np.arange(len(poses)) / TRUTH_HZ
    truth_at = lambda t: _interp_poses(stamps, poses, t)  # noqa: E731

    n_sweeps = int((stamps[-1] - t0) / laser.sweep_period + 1e-9)
    switch = None if second_pass_scene is None or second_pass_from is None else t0 + second_pass_from
    sweeps = []
    for s in range(n_sweeps):
        k = s * laser.lines_per_sweep + np.arange(laser.lines_per_sweep)
        t = t0 + k * laser.line_period
        sweeps.append(_message(laser, s, laser.encoder_angle(k), t,
                               _cast_sweep(scene, second_pass_scene, switch, laser, truth_at(t),
                                           laser.encoder_angle(k), t, rng_laser)))
    odom_t = t0 + np.arange(int((stamps[-1] - t0) * odometry.rate_hz + 1e-9) + 1) / odometry.rate_hz
    sweep_stamps = np.array([m.stamp for m in sweeps])
    return Drive(scene=scene, sweeps=sweeps, sweep_truth=truth_at(sweep_stamps).reshape(-1, 3),
                 truth_stamps=stamps, truth_poses=poses, odom_stamps=odom_t,
                 odom_poses=_odometry(truth_at, odom_t, odometry, rng_odom),
                 second_pass_scene=second_pass_scene, second_pass_from=switch)


def _cast_sweep(scene, second, switch, laser, poses, angles, t, rng) -> np.ndarray:
    if switch is None or t[-1] < switch:
        return _cast_lines(scene, laser, poses, angles, rng)
    if t[0] >= switch:
        return _cast_lines(second, laser, poses, angles, rng)
    late = t >= switch
    r = np.empty((len(t), laser.beams), dtype=np.float32)
    r[~late] = _cast_lines(scene, laser, poses[~late], angles[~late], rng)
    r[late] = _cast_lines(second, laser, poses[late], angles[late], rng)
    return r


# --------------------------------------------------------------------------- the tour of flat()

# One lap of flat(): room A's south side, through the door, a loop round room B's table
# (with gentle zig-zags: arcs), back through the door, round room A's free north-east
# corner and along its middle.
_LAP = np.array([
    (1.2, 1.2), (4.6, 1.2), (4.6, 2.5), (7.2, 2.5), (7.2, 1.2), (9.0, 1.5), (10.8, 1.2),
    (10.8, 3.7), (9.0, 3.9), (7.2, 3.7), (7.2, 2.5), (4.6, 2.5), (4.8, 4.0), (3.2, 4.2),
    (3.0, 2.6), (1.2, 2.45), (1.2, 1.2),
])


def tour(scene: Scene, passes: int = 2) -> np.ndarray:
    """Waypoints (W, 2) of `passes` laps through both rooms of flat(), every other one reversed.

    Each lap takes about 1.8 minutes at the default speeds. Raises ValueError if a leg comes
    within 0.5 m of an obstacle of scene (e.g. after moving the chair into the way).
    """
    laps = [_LAP if p % 2 == 0 else _LAP[::-1] for p in range(passes)]
    wp = np.concatenate([laps[0]] + [lap[1:] for lap in laps[1:]])
    near = min_clearance(scene, wp)
    if near < 0.5:
        raise ValueError(f"the tour comes within {near:.2f} m of an obstacle")
    return wp


def min_clearance(scene: Scene, path: np.ndarray, step: float = 0.02) -> float:
    """Smallest horizontal distance from the polyline path (W, 2) to a box the robot could hit."""
    p = np.asarray(path, dtype=np.float64)
    pts = [p[:1]]
    for a, b in zip(p[:-1], p[1:]):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / step)))
        pts.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return footprint_clearance(scene, np.concatenate(pts))


def footprint_clearance(scene: Scene, xy: np.ndarray) -> float:
    """Smallest horizontal distance from points (N, 2) to the footprint of an obstacle box."""
    b = scene.boxes[(scene.boxes[:, 2] < OBSTACLE_HEIGHT) & (scene.boxes[:, 5] > 0.0)]
    q = np.asarray(xy, dtype=np.float64)[:, None, :2]
    gap = np.maximum(np.maximum(b[:, :2] - q, q - b[:, 3:5]), 0.0)
    return float(np.linalg.norm(gap, axis=2).min()) if len(b) else math.inf
