"""Z-locked registration of turntable scans (issue 6, Project 88) and 6-DoF GICP on the bunny.

Synthetic rooms: floor, four walls, furniture boxes against the walls, floor clutter and
an optional tilted table top, cast with tests/sim3d.py's slab ray caster from a
turntable scanner (1 deg azimuth steps, image rows uniform in tan(elevation), so the
density falls with range like the real scanner's), 1 cm range noise, a little speckle.
"""

from __future__ import annotations

import numpy as np
import pytest

from frontends.cloud_clean import floor_snap, remove_outliers, voxel_down
from frontends.registration3d import (OdometryNoise, ZLockConfig, odometry_covariance_se2, project_se2,
    register_gicp, register_zlock, se2_matrix)
from proto.se2 import between, compose, inverse, tangent_error, wrap
from tests.sim3d import Scene, cast

SCANNER_HEIGHT = 0.12         # m: the camera on the robot (the seed's robot is desk-toy sized)
RANGE = (0.2, 3.0)            # m: the seed's boom design (sec. 5.2.1)
ELEVATION = (-35.0, 25.0)     # deg: the camera's vertical field of view around the horizon
ROWS, STEPS = 120, 360        # samples per laser line, turntable stops: ~40,000 points a scan

# --------------------------------------------------------------------------- synthetic rooms


def room(seed: int = 0, size=(5.0, 4.0), tilted_table: float | None = None, walls: bool = True):
    """(axis-aligned Scene, [(4x4 box-to-world, (6,) box in its own frame)]) of a room with
    corner (0, 0); tilted_table: a 1.4 x 0.8 m table top at 0.7 m, tilted by that many deg;
    walls=False: the floor alone (nothing to register against)."""
    rng = np.random.default_rng(seed)
    X, Y = size
    t, h = 0.1, 2.5
    boxes = [[-t, -t, -t, X + t, Y + t, 0.0]]                                    # floor slab
    if walls:
        boxes += [[-t, -t, 0, 0, Y + t, h], [X, -t, 0, X + t, Y + t, h],          # walls
                  [-t, -t, 0, X + t, 0, h], [-t, Y, 0, X + t, Y + t, h]]
        for _ in range(4):                                                        # cabinets against walls
            w, d, z = rng.uniform(0.5, 1.2), rng.uniform(0.3, 0.6), rng.uniform(0.4, 2.0)
            side = rng.integers(4)
            a = rng.uniform(0.2, (X if side < 2 else Y) - w - 0.2)
            boxes.append([[a, 0, 0, a + w, d, z], [a, Y - d, 0, a + w, Y, z],
                          [0, a, 0, d, a + w, z], [X - d, a, 0, X, a + w, z]][side])
        for _ in range(12):                                                       # clutter: bins, legs, boxes
            c = rng.uniform([0.3, 0.3], [X - 0.3, Y - 0.3])
            if np.all(np.abs(c - [X / 2, Y / 2]) < [1.2, 1.1]):
                continue                                                          # keep the robot's area free
            e = rng.uniform([0.03, 0.03, 0.05], [0.25, 0.25, 0.6])
            boxes.append([c[0] - e[0], c[1] - e[1], 0, c[0] + e[0], c[1] + e[1], 2 * e[2]])
    tilted = []
    if tilted_table is not None:
        a = np.radians(tilted_table)
        T = np.eye(4)
        T[:3, :3] = [[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]
        T[:3, 3] = [X / 2 - 0.3, Y - 1.0, 0.7]
        tilted.append((T, np.array([-0.7, -0.4, -0.02, 0.7, 0.4, 0.02])))
    return Scene(np.array(boxes, float), tuple("box" for _ in boxes)), tilted


def scan(scene, pose, seed: int = 0, noise: float = 0.01, speckle: float = 0.005) -> np.ndarray:
    """One turntable scan at robot pose (x, y, theta): (N, 3) in the robot frame, floor at z = 0."""
    boxes, tilted = scene
    rng = np.random.default_rng(seed)
    az = np.radians(np.arange(STEPS) * 360.0 / STEPS) + pose[2]
    el = np.arctan(np.linspace(*np.tan(np.radians(ELEVATION)), ROWS))
    A, E = np.meshgrid(az, el, indexing="ij")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    o = np.array([pose[0], pose[1], SCANNER_HEIGHT])
    r = cast(boxes, o, d)
    for T, box in tilted:                            # oriented boxes: cast in their own frame
        R = T[:3, :3]
        r = np.minimum(r, cast(Scene(box[None], ("tilted",)), (o - T[:3, 3]) @ R, d @ R))
    keep = (r >= RANGE[0]) & (r <= RANGE[1])
    world = o + d[keep] * (r[keep] + rng.normal(0.0, noise, keep.sum()))[:, None]
    n_out = int(speckle * len(world))               # reflections, stray light: the cleaning's work
    world = np.vstack([world, o + rng.normal(0, 1.0, (n_out, 3)) * [1, 1, 0.3]])
    c, s = np.cos(pose[2]), np.sin(pose[2])
    local = world - [pose[0], pose[1], 0.0]
    return local @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def odometry_guess(delta, rng, slip=(0.05, 3.0), linear=0.005, angular=0.007) -> np.ndarray:
    """What the stepper odometry reports for a turn-drive-turn move: the seed's systematic
    overshoot (linear, angular shares) plus a wheel slip of the given size (m, deg) in a
    random direction."""
    d = np.hypot(delta[0], delta[1])
    t1 = np.arctan2(delta[1], delta[0])
    t2 = wrap(delta[2] - t1)
    d, t1, t2 = d * (1 + linear), t1 * (1 + angular), t2 * (1 + angular)
    odo = np.array([d * np.cos(t1), d * np.sin(t1), t1 + t2])
    a = rng.uniform(0, 2 * np.pi)
    return compose(odo, [slip[0] * np.cos(a), slip[0] * np.sin(a), np.radians(slip[1]) * rng.choice([-1, 1])])


def room_pair(seed: int, tilted_table_source: float | None = None, slip=(0.05, 3.0), clean: bool = True):
    """(source, target, truth delta, odometry guess): target scanned near the room's middle,
    source 0.3-0.6 m and 10-30 deg away."""
    rng = np.random.default_rng(1000 + seed)
    scene = room(seed)
    a = np.array([2.5 + rng.uniform(-0.4, 0.4), 2.0 + rng.uniform(-0.3, 0.3), rng.uniform(-np.pi, np.pi)])
    heading = rng.uniform(-np.pi, np.pi)
    step = rng.uniform(0.3, 0.6) * np.array([np.cos(heading), np.sin(heading)])
    b = np.array([a[0] + step[0], a[1] + step[1], a[2] + np.radians(rng.uniform(10, 30)) * rng.choice([-1, 1])])
    target = scan(scene, a, seed=2 * seed)
    src_scene = scene if tilted_table_source is None else (scene[0], room(seed, tilted_table=tilted_table_source)[1])
    source = scan(src_scene, b, seed=2 * seed + 1)
    if clean:
        source, target = remove_outliers(source)[0], remove_outliers(target)[0]
    truth = between(a, b)
    return source, target, truth, odometry_guess(truth, rng, slip)


def errors(estimate, truth) -> tuple[float, float]:
    """(position error m, heading error deg) of a relative pose."""
    e = between(truth, estimate)
    return float(np.hypot(e[0], e[1])), float(np.degrees(abs(e[2])))


def is_planar(T: np.ndarray) -> bool:
    """No z, roll or pitch in a 4x4: exactly."""
    return bool(np.all(T[2, :4] == [0, 0, 1, 0]) and np.all(T[:2, 2] == 0))


@pytest.fixture(scope="module")
def pairs():
    return [room_pair(seed) for seed in range(4)]


# --------------------------------------------------------------------------- cleaning


def test_remove_outliers_drops_speckle_and_keeps_surfaces():
    rng = np.random.default_rng(0)
    surface = np.c_[rng.uniform(0, 1, (5000, 2)), rng.normal(0, 0.002, 5000)]
    speckle = rng.uniform([-1, -1, 0.3], [2, 2, 1.0], (50, 3))
    kept, mask = remove_outliers(np.vstack([surface, speckle]))
    assert mask[:5000].mean() > 0.97 and mask[5000:].mean() < 0.1
    assert np.array_equal(kept, np.vstack([surface, speckle])[mask])
    assert remove_outliers(surface[:5])[1].all()              # too few to judge: nothing dropped


def test_floor_snap_flattens_the_band_and_swallows_low_obstacles():
    pts = np.array([[0, 0, -0.008], [1, 0, 0.004], [2, 0, 0.009], [3, 0, 0.3]])   # 9 mm: a cable
    out = floor_snap(pts, band=(-0.01, 0.01))
    assert np.allclose(out[:3, 2], 0.0) and out[3, 2] == 0.3 and pts[0, 2] == -0.008   # a copy
    assert np.allclose(floor_snap(pts, band=(0.0, 0.01))[1:3, 2], 0.005)


def test_voxel_down_keeps_one_centroid_per_voxel():
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.51, 0.0, 0.0]])
    out = voxel_down(pts, 0.1)
    assert len(out) == 2 and np.allclose(sorted(out[:, 0]), [0.02, 0.51])


# --------------------------------------------------------------------------- SE(2) pieces


def test_projection_to_se2_takes_the_yaw_of_a_tilted_rotation():
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [0.4, 0.03, -0.02]).as_matrix()
    T[:3, 3] = [1.0, -2.0, 0.05]
    x, y, th = project_se2(T)
    assert (x, y) == (1.0, -2.0) and abs(th - 0.4) < 1e-3
    assert np.allclose(project_se2(se2_matrix([0.3, 0.2, 3.1])), [0.3, 0.2, 3.1])


def test_odometry_covariance_follows_the_seeds_drift():
    n = OdometryNoise(slip_xy=0.0, slip_theta=0.0)
    straight = odometry_covariance_se2([2.0, 0.0, 0.0], n)
    assert np.allclose(np.sqrt(np.diag(straight)), [0.01, 0.0, 0.0])           # 0.5 % of 2 m
    spin = odometry_covariance_se2([0.0, 0.0, np.pi], n)
    assert np.isclose(np.sqrt(spin[2, 2]), 0.007 * np.pi) and np.allclose(spin[:2, :2], 0.0)
    turn_then_drive = odometry_covariance_se2([0.0, 1.0, np.pi / 2], n)        # first turn swings the line
    assert np.isclose(np.sqrt(turn_then_drive[0, 0]), 0.005) and turn_then_drive[1, 1] > 1e-4
    assert np.all(np.linalg.eigvalsh(odometry_covariance_se2([0.4, 0.1, 0.3], OdometryNoise())) > 0)


# --------------------------------------------------------------------------- synthetic rooms


def test_recovers_the_relative_pose_from_drifting_slipping_odometry(pairs):
    for source, target, truth, guess in pairs:
        assert errors(guess, truth)[0] > 0.03 and errors(guess, truth)[1] > 2.5     # the slip is in
        r = register_zlock(source, target, guess)
        assert not r.used_odometry, r.reason
        dxy, dth = errors(r.delta, truth)
        assert dxy <= 0.01 and dth <= 0.3, (dxy, dth)
        assert r.fitness > 0.8 and r.rmse < 0.015 and r.converged


def test_project_method_agrees(pairs):
    source, target, truth, guess = pairs[0]
    r = register_zlock(source, target, guess, ZLockConfig(method="project"))
    dxy, dth = errors(r.delta, truth)
    assert not r.used_odometry and dxy <= 0.01 and dth <= 0.3


def test_z_lock_keeps_a_tilted_table_from_tilting_the_result():
    # the table top was tilted 10 deg between the scans (a drafting table, a moved board)
    source, target, truth, guess = room_pair(2, tilted_table_source=10.0)
    r = register_zlock(source, target, guess)
    assert not r.used_odometry and is_planar(r.transform)
    dxy, dth = errors(r.delta, truth)
    assert dxy <= 0.01 and dth <= 0.3
    # free 6-DoF GICP does put z / roll / pitch in, but only hundredths of a degree: the
    # floor holds it (bench_registration: median tilt 0.02 deg), so x, y, yaw barely differ
    T, _, _ = register_gicp(source, target, se2_matrix(guess), distances=(0.5, 0.25, 0.1), voxel=0.05)
    assert not is_planar(T)


def test_swapping_source_and_target_gives_the_inverse(pairs):
    from proto.se2 import adjoint

    source, target, truth, guess = pairs[1]
    ab, ba = register_zlock(source, target, guess), register_zlock(target, source, inverse(guess))
    assert ab.swapped != ba.swapped                        # one of the two calls swapped internally
    assert np.allclose(between(ab.delta, inverse(ba.delta)), 0.0, atol=1e-9)
    A = adjoint(ba.delta)                                  # ba's tangent -> ab's: the same covariance
    assert np.allclose(ab.covariance, A @ ba.covariance @ A.T, rtol=1e-6, atol=1e-14)
    # registering in the other direction for real (no swap) lands on the same pose
    fixed = ZLockConfig(smaller_to_larger=False)
    direct = register_zlock(source, target, guess, fixed)
    reverse = register_zlock(target, source, inverse(guess), fixed)
    d = between(direct.delta, inverse(reverse.delta))
    assert np.hypot(d[0], d[1]) < 0.002 and np.degrees(abs(d[2])) < 0.05
    A = adjoint(reverse.delta)                             # and its covariance, moved over, agrees
    moved = A @ reverse.covariance @ A.T
    assert np.allclose(np.sqrt(np.diag(moved)), np.sqrt(np.diag(direct.covariance)), rtol=0.2)


def test_gate_falls_back_to_odometry_on_a_featureless_floor():
    floor = room(0, walls=False)
    a, b = np.array([2.5, 2.0, 0.3]), np.array([2.9, 2.2, 0.6])
    truth = between(a, b)
    guess = odometry_guess(truth, np.random.default_rng(0))
    r = register_zlock(remove_outliers(scan(floor, b, seed=1))[0], remove_outliers(scan(floor, a, seed=2))[0], guess)
    assert r.used_odometry and "featureless" in r.reason
    assert np.array_equal(r.delta, guess)
    assert np.allclose(r.covariance, odometry_covariance_se2(guess, ZLockConfig().odometry))
    f = r.factor(3, 4)
    assert (f.from_key, f.to_key, f.kind, f.source) == (3, 4, "odometry", "odometry")
    # against a map the guess is a map pose: the covariance comes from the move odometry measured
    far = compose([10.0, -4.0, 2.0], guess)
    m = register_zlock(scan(floor, b, seed=1), scan(floor, a, seed=2), far, odometry_delta=guess)
    assert m.used_odometry and np.array_equal(m.delta, far) and np.allclose(m.covariance, r.covariance)


@pytest.mark.parametrize("garbage", ["another room", "failed capture"])
def test_gate_falls_back_to_odometry_on_a_garbage_pair(pairs, garbage):
    source, target, truth, guess = pairs[2]
    if garbage == "another room":
        source = remove_outliers(scan(room(7, size=(3.5, 6.0)), (1.6, 3.2, 1.0), seed=5))[0]
    else:                                   # the seed's fig. 60: a clean room, an exceedingly noisy scan
        source = np.random.default_rng(0).uniform([-3, -3, 0], [3, 3, 2], (40000, 3))
    r = register_zlock(source, target, guess, ZLockConfig(max_odometry_nees=None))   # fit gates alone
    print(f"\n{garbage}: {r.reason}")
    assert r.used_odometry and r.reason and np.array_equal(r.delta, guess)


def test_gate_rejects_a_good_fit_far_from_odometry(pairs):
    # the same room shell with other furniture fits well half a metre from where odometry says
    source, target, truth, guess = pairs[2]
    source = scan(room(7), (2.4, 1.9, 1.0), seed=5)
    loose = register_zlock(source, target, guess, ZLockConfig(max_odometry_nees=None))
    assert not loose.used_odometry and errors(loose.delta, guess)[0] > 0.2
    r = register_zlock(source, target, guess)
    assert r.used_odometry and "odometry NEES" in r.reason


def test_factor_carries_the_registration(pairs):
    source, target, truth, guess = pairs[0]
    r = register_zlock(source, target, guess)
    f = r.factor(7, 8)
    assert (f.from_key, f.to_key, f.kind, f.source) == (7, 8, "scan", "zlock_gicp")
    assert np.array_equal(f.delta, r.delta) and np.all(np.linalg.eigvalsh(f.covariance) > 0)
    assert np.allclose(f.covariance, f.covariance.T)


def test_covariance_is_consistent_over_random_pairs():
    """NEES (chi-square, 3 dof: mean 3) over 20 pairs the scale was not calibrated on."""
    nees = []
    for seed in range(20, 40):
        source, target, truth, guess = room_pair(seed)
        r = register_zlock(source, target, guess)
        assert not r.used_odometry, (seed, r.reason)
        e = tangent_error(r.delta, truth)
        nees.append(float(e @ np.linalg.solve(r.covariance, e)))
    mean = float(np.mean(nees))
    print(f"\nNEES over {len(nees)} pairs: mean {mean:.2f}, median {np.median(nees):.2f}, max {max(nees):.1f}")
    assert 1.0 < mean < 6.0


# --------------------------------------------------------------------------- the Stanford bunny (6-DoF)


def read_conf(path) -> dict[str, np.ndarray]:
    """bun.conf's 'bmesh file tx ty tz qx qy qz qw' as 4x4 poses in bun000's frame. The
    quaternion is the conjugate of the rotation that brings the scan in (scanalyze's
    convention): only [R(q)^T | t] overlaps the scans (test_bunny_conf_convention)."""
    from scipy.spatial.transform import Rotation

    poses = {}
    for line in open(path):
        f = line.split()
        if f and f[0] == "bmesh":
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat(np.array(f[5:9], float)).as_matrix().T
            T[:3, 3] = np.array(f[2:5], float)
            poses[f[1]] = T
    return poses


def read_bunny(path) -> np.ndarray:
    import open3d as o3d  # reads the vertex element and skips range_grid (40256 vertices in bun000)

    return np.asarray(o3d.io.read_point_cloud(str(path)).points)


def turntable_guess(source: np.ndarray, target: np.ndarray, degrees: float) -> np.ndarray:
    """The scans' turntable angle (their names) about the vertical y axis, centroids matched:
    the turntable axis is not at the origin (bun045 sits 5 cm off it)."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("y", degrees, degrees=True).as_matrix()
    T[:3, 3] = target.mean(0) - T[:3, :3] @ source.mean(0)
    return T


def pose_difference(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) of A^-1 B."""
    from scipy.spatial.transform import Rotation

    d = np.linalg.inv(A) @ B
    angle = np.linalg.norm(Rotation.from_matrix(d[:3, :3]).as_rotvec())
    return float(np.linalg.norm(d[:3, 3])), float(np.degrees(angle))


# (source, target, turntable degrees between them)
BUNNY_PAIRS = (("bun045.ply", "bun000.ply", 45.0), ("bun090.ply", "bun000.ply", 90.0),
               ("bun090.ply", "bun045.ply", 45.0))


@pytest.fixture(scope="module")
def bunny(data_dir):
    d = data_dir / "registration"
    conf = read_conf(d / "bun.conf")
    return conf, {name: read_bunny(d / name) for name in conf}


@pytest.mark.realdata
def test_bunny_conf_convention(bunny):
    from frontends.registration3d import point_to_plane_rms

    conf, clouds = bunny
    assert len(clouds["bun000.ply"]) == 40256 and np.allclose(conf["bun000.ply"], np.eye(4))
    a, b = clouds["bun000.ply"], clouds["bun045.ply"]
    rms, overlap = point_to_plane_rms(a, b, conf["bun045.ply"], max_distance=0.002)
    assert rms < 0.0003 and overlap > 0.9
    T = conf["bun045.ply"].copy()
    T[:3, :3] = T[:3, :3].T                     # the quaternion read as the rotation itself
    assert point_to_plane_rms(a, b, T, max_distance=0.002)[1] < 0.05


@pytest.mark.realdata
@pytest.mark.parametrize("source,target,degrees", BUNNY_PAIRS)
def test_bunny_gicp_matches_bun_conf(bunny, source, target, degrees):
    conf, clouds = bunny
    truth = np.linalg.inv(conf[target]) @ conf[source]
    guess = turntable_guess(clouds[source], clouds[target], degrees)
    T, fitness, rmse = register_gicp(clouds[source], clouds[target], guess)
    dt, dr = pose_difference(truth, T)
    assert pose_difference(truth, guess)[0] > 0.02                 # the guess is centimetres off
    assert dt <= 0.002 and dr <= 0.5, (dt, dr)
    assert fitness > 0.4 and rmse < 0.001
