"""Plane-based global localization on synthetic planes: box faces seen from a pose."""

import numpy as np
import pytest
from pydantic import ValidationError

from frontends.plane_localize import (PlaneLocalizer, PlaneLocalizerConfig, PlaneMap, PlaneMapConfig,
                                      place_plane, plane_from_face)
from proto.se2 import inverse, tangent_to_world, wrap

SENSOR_HEIGHT = 1.2
MAX_RANGE = 8.0


def box(lo, hi, inward=False, skip=()):
    """The six faces (normal, offset, bbox_min, bbox_max) of an axis-aligned box; normals outward
    (inward: a room's walls, floor and ceiling). skip: faces left out, e.g. ("-z",)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    faces = []
    for k, axis in enumerate("xyz"):
        for sign, at in ((1.0, hi[k]), (-1.0, lo[k])):
            if f"{'+' if sign > 0 else '-'}{axis}" in skip:
                continue
            n = np.zeros(3)
            n[k] = sign
            f_lo, f_hi = lo.copy(), hi.copy()
            f_lo[k] = f_hi[k] = at
            d = -sign * at
            faces.append((-n, -d, f_lo, f_hi) if inward else (n, d, f_lo, f_hi))
    return faces


def room():
    """6 x 5 m, 2.6 m high: a pure rectangle (symmetric under a half turn about its centre)."""
    return box((0, 0, 0), (6, 5, 2.6), inward=True)


def furnished():
    """The room with a table top and a free-standing cabinet, both off-centre."""
    table = box((3.6, 0.8, 0.72), (5.2, 1.7, 0.75), skip=("-z", "+x", "-x", "+y", "-y"))
    cabinet = box((0.3, 3.9, 0.0), (1.3, 4.5, 1.8), skip=("-z",))
    return room() + table + cabinet


def corridor():
    """40 m x 2 m: from its middle the ends are out of range."""
    return box((0, 0, 0), (40, 2, 2.6), inward=True)


def observe(faces, pose, rng, max_range=MAX_RANGE, offset_noise=0.005, tilt_noise=np.radians(0.2)):
    """The faces a robot at pose sees (its side, within range, what is left is big enough), in its
    base frame, with a little noise on each plane's offset and normal."""
    o = np.array([pose[0], pose[1], SENSOR_HEIGHT])
    out = []
    for n, d, lo, hi in faces:
        n = np.asarray(n, float)
        if n @ o + d <= 0.05:
            continue
        lo, hi = np.maximum(lo, o - max_range), np.minimum(hi, o + max_range)
        if np.any(lo > hi):
            continue
        p = plane_from_face(n, d, lo, hi, n_points=5000, rms=0.01)
        if p.area < 0.1:
            continue
        p = place_plane(p, inverse(np.asarray(pose, float)))
        tilt = rng.normal(0, tilt_noise, 3)
        nn = p.normal + np.cross(tilt, p.normal)
        nn /= np.linalg.norm(nn)
        out.append(type(p)(nn, float(-nn @ p.centroid + rng.normal(0, offset_noise)), p.centroid, p.n_points,
                           p.area, p.extent_min, p.extent_max, p.rms, p.voxels))
    rng.shuffle(out)
    return out


def error(pose, truth):
    return float(np.hypot(pose[0] - truth[0], pose[1] - truth[1])), float(np.degrees(abs(wrap(pose[2] - truth[2]))))


def world_cov(result):
    B = tangent_to_world(float(result.pose[2]))
    return B @ result.covariance @ B.T


POSES = [(2.0, 1.5, 0.3), (4.5, 3.2, -2.0), (1.2, 2.5, 2.9), (3.0, 2.6, -0.7), (5.2, 4.1, 1.6)]


@pytest.fixture(scope="module")
def furnished_localizer():
    return PlaneLocalizer(PlaneMap.from_faces(furnished()))


@pytest.mark.parametrize("truth", POSES)
def test_finds_the_pose_from_a_uniform_prior(furnished_localizer, truth):
    rng = np.random.default_rng(7)
    r = furnished_localizer.localize(observe(furnished(), truth, rng))
    assert r.success, r.reason
    dxy, dth = error(r.pose, truth)
    assert dxy < 0.05 and dth < 1.0, (dxy, dth)
    assert r.confidence > 0.1 and r.explained > 0.9
    # the covariance is small and consistent with the error made
    cov = world_cov(r)
    assert np.sqrt(np.linalg.eigvalsh(cov[:2, :2])[-1]) < 0.05
    e = np.array([r.pose[0] - truth[0], r.pose[1] - truth[1], wrap(r.pose[2] - truth[2])])
    assert e @ np.linalg.solve(cov, e) < 30.0


def test_symmetric_room_is_ambiguous_up_to_a_half_turn():
    truth = np.array([1.5, 1.2, 0.4])
    loc = PlaneLocalizer(PlaneMap.from_faces(room()))
    r = loc.localize(observe(room(), truth, np.random.default_rng(1)))
    assert not r.success and "ambiguous" in r.reason
    assert r.margin > 0.95
    # the two best are the pose and its image under the half turn about the room's centre
    twin = np.array([6.0 - truth[0], 5.0 - truth[1], wrap(truth[2] + np.pi)])
    best2 = r.hypotheses[:2, :3]
    found = sorted(min(error(h, t)[0] + error(h, t)[1] / 10 for h in best2) for t in (truth, twin))
    assert found[-1] < 0.1, r.hypotheses[:3]


def test_prior_breaks_the_symmetry():
    truth = np.array([1.5, 1.2, 0.4])
    loc = PlaneLocalizer(PlaneMap.from_faces(room()))
    prior = (truth + [0.2, -0.15, np.radians(5)], np.diag([0.3 ** 2, 0.3 ** 2, np.radians(10) ** 2]))
    r = loc.localize(observe(room(), truth, np.random.default_rng(1)), prior)
    assert r.success, r.reason
    dxy, dth = error(r.pose, truth)
    assert dxy < 0.05 and dth < 1.0


def test_prior_restricts_the_search(furnished_localizer):
    truth = np.array([2.0, 1.5, 0.3])
    scan = observe(furnished(), truth, np.random.default_rng(2))
    near = furnished_localizer.localize(scan, (truth + [0.3, 0.2, 0.05], np.diag([0.25, 0.25, 0.01])))
    assert near.success and error(near.pose, truth)[0] < 0.05
    uniform = furnished_localizer.localize(scan)
    assert near.samples < uniform.samples
    # a prior that excludes the truth (other end of the room) finds nothing it believes
    far = furnished_localizer.localize(scan, (np.array([5.0, 4.0, 0.3]), np.diag([0.1, 0.1, 0.01])))
    assert not far.success


def test_corridor_covariance_is_long_along_the_axis():
    truth = np.array([20.0, 1.0, 0.3])
    loc = PlaneLocalizer(PlaneMap.from_faces(corridor()))
    r = loc.localize(observe(corridor(), truth, np.random.default_rng(3)))
    assert not r.success, "a corridor whose ends are out of range does not fix the position along it"
    assert "degenerate" in r.reason
    cov = world_cov(r)
    assert cov[0, 0] > 1e3 * cov[1, 1], cov
    # across and heading are fixed (the corridor's half turn aside)
    assert abs(r.pose[1] - truth[1]) < 0.05 and abs(wrap(2 * (r.pose[2] - truth[2]))) < np.radians(2)


def test_duplicates_from_several_sweeps_are_merged():
    rng = np.random.default_rng(4)
    faces = furnished()
    poses = [np.array(p) for p in POSES[:3]]
    sweeps = [(p, observe(faces, p, rng)) for p in poses]
    raw = sum(len(s) for _, s in sweeps)
    m = PlaneMap.from_sweeps(sweeps)
    # every face seen from some pose, once: 4 walls, floor, ceiling, table, cabinet sides and top
    seen = {i for p in poses for i, (n, d, lo, hi) in enumerate(faces)
            if n @ [p[0], p[1], SENSOR_HEIGHT] + d > 0.05}
    assert raw > len(m.planes) == len(seen)
    ok = PlaneLocalizer(m).localize(observe(faces, POSES[3], rng))
    assert ok.success and error(ok.pose, POSES[3])[0] < 0.05


def test_unoriented_faces_still_localize():
    truth = np.array([4.5, 3.2, -2.0])
    rng = np.random.default_rng(5)
    flipped = [(-n, -d, lo, hi) if i % 2 else (n, d, lo, hi) for i, (n, d, lo, hi) in enumerate(furnished())]
    loc = PlaneLocalizer(PlaneMap.from_faces(flipped, PlaneMapConfig(oriented=False)))
    r = loc.localize(observe(furnished(), truth, rng))
    assert r.success, r.reason
    assert error(r.pose, truth)[0] < 0.05


def test_a_scan_without_walls_fails():
    loc = PlaneLocalizer(PlaneMap.from_faces(furnished()))
    floor_only = [p for p in observe(furnished(), POSES[0], np.random.default_rng(6)) if abs(p.normal[2]) > 0.9]
    r = loc.localize(floor_only)
    assert not r.success and "walls" in r.reason and np.isnan(r.pose).all()


def test_time_per_localization(furnished_localizer):
    scan = observe(furnished(), POSES[1], np.random.default_rng(8))
    r = furnished_localizer.localize(scan)
    assert r.success
    assert r.seconds < 2.0   # the budget on a room-sized map (a shared machine: generous)


def test_shared_heading_scoring_matches_the_per_pose_one(furnished_localizer):
    # the uniform search's shortcut (one product per heading) scores exactly as the general path
    loc = furnished_localizer
    scan = loc._scan(observe(furnished(), POSES[0], np.random.default_rng(9)))
    samples = loc._samples(loc._headings(scan), None, np.random.default_rng(0))
    shared = loc._wall_best(samples, scan, loc._search)
    each = np.zeros(shared.size)
    loc._wall_best_each(samples, np.arange(len(samples)), scan, loc._search, loc._pairs(scan), each)
    assert np.allclose(shared, each.reshape(shared.shape), atol=1e-12) and shared.max() > 0.9


def test_config_is_typed_and_frozen():
    with pytest.raises(ValidationError):
        PlaneLocalizerConfig(xy_stepp=0.1)
    with pytest.raises(ValidationError):
        PlaneLocalizerConfig(xy_step=-1)
    c = PlaneLocalizerConfig()
    with pytest.raises(ValidationError):
        c.xy_step = 0.3


# -- end to end: simulated sweeps of the flat, segmented ---------------------------------------

def _segmented(scene, pose, seed):
    from frontends.planes import RegionGrowConfig, segment_planes
    from frontends.spin_geometry import from_message
    from frontends.voxel_features import voxel_features
    from tests.sim3d import SpinLaser, simulate_sweep

    points = from_message(simulate_sweep(scene, pose, seed=seed)).points
    config = RegionGrowConfig(viewpoint=SpinLaser().mount_xyz)     # normals towards the laser
    return segment_planes(voxel_features(points, 0.3), config, np.random.default_rng(seed)).planes


def _free_poses(scene, n, rng):
    from tests.sim3d import FLAT_ROOMS, footprint_clearance

    out = []
    while len(out) < n:
        room = FLAT_ROOMS[rng.integers(len(FLAT_ROOMS))]
        xy = rng.uniform(room[:2], room[2:])
        if footprint_clearance(scene, xy[None]) >= 0.4:
            out.append(np.array([*xy, rng.uniform(-np.pi, np.pi)]))
    return out


def test_end_to_end_on_the_flat_never_wrong():
    from tests.sim3d import flat

    scene = flat(0)
    loc = PlaneLocalizer(PlaneMap.from_faces(scene.planes()))
    results = []
    for i, truth in enumerate(_free_poses(scene, 8, np.random.default_rng(21))):
        r = loc.localize(_segmented(scene, truth, 500 + i))
        results.append((r, truth))
        assert r.seconds < 2.0
        if r.success:
            dxy, dth = error(r.pose, truth)
            assert dxy < 0.05 and dth < 1.0, (truth, r.pose, r.margin)
        else:
            # the two rooms are alike: what fails says why, it does not guess
            assert "ambiguous" in r.reason or "degenerate" in r.reason, r.reason
    assert sum(r.success for r, _ in results) >= 3


def test_end_to_end_map_from_sweeps_with_a_prior():
    from tests.sim3d import flat, tour, trajectory

    scene = flat(1)
    path = trajectory(tour(scene, passes=1))
    stops = path[:: max(len(path) // 16, 1)]
    pmap = PlaneMap.from_sweeps([(p, _segmented(scene, p, 900 + i)) for i, p in enumerate(stops)])
    loc = PlaneLocalizer(pmap)
    rng = np.random.default_rng(5)
    cov = np.diag([0.5 ** 2, 0.5 ** 2, np.radians(10) ** 2])
    for i, truth in enumerate(_free_poses(scene, 4, rng)):
        prior = (truth + rng.multivariate_normal(np.zeros(3), cov), cov)
        r = loc.localize(_segmented(scene, truth, 700 + i), prior)
        assert r.success, r.reason
        dxy, dth = error(r.pose, truth)
        assert dxy < 0.05 and dth < 1.0
