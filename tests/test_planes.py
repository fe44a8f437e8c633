"""Plane segmentation of 3D sweeps: probabilistic region growing over voxel features
(Achim, section 2) and the RANSAC baseline."""

from __future__ import annotations

import time

import numpy as np
import pytest
from pydantic import ValidationError

from frontends.planes import (Plane, RegionGrowConfig, neighbour_lookup, plane_quality, ransac_planes,
                              segment_planes)
from frontends.voxel_features import voxel_features

# A box room about the sensor (sensor at the origin, 1.2 m above the floor) and a table top.
LO = np.array([-3.0, -2.5, -1.2])
HI = np.array([5.0, 3.5, 1.8])
TABLE_Z, TABLE_X, TABLE_Y = -0.45, (1.0, 2.6), (-1.5, -0.6)


def room_truth() -> list[tuple[np.ndarray, float, np.ndarray, np.ndarray]]:
    """(normal, offset, bbox_min, bbox_max) of the 6 room faces and the table top."""
    faces = []
    for ax in range(3):
        for val in (LO[ax], HI[ax]):
            n = np.zeros(3)
            n[ax] = 1.0
            lo, hi = LO.copy(), HI.copy()
            lo[ax] = hi[ax] = val
            faces.append((n, -float(val), lo, hi))
    faces.append((np.array([0.0, 0.0, 1.0]), -TABLE_Z, np.array([TABLE_X[0], TABLE_Y[0], TABLE_Z]),
                  np.array([TABLE_X[1], TABLE_Y[1], TABLE_Z])))
    return faces


def room_cloud(n: int = 65000, noise: float = 0.01, seed: int = 0) -> np.ndarray:
    """Rays in random directions from the origin, hitting the room or the table, 1 cm noise."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, HI / d, LO / d).min(axis=1)
        tt = TABLE_Z / d[:, 2]
    p = d * tt[:, None]
    table = ((tt > 0) & (tt < t) & (p[:, 0] >= TABLE_X[0]) & (p[:, 0] <= TABLE_X[1])
             & (p[:, 1] >= TABLE_Y[0]) & (p[:, 1] <= TABLE_Y[1]))
    t = np.where(table, tt, t)
    return d * t[:, None] + rng.normal(0.0, noise, (n, 3))


@pytest.fixture(scope="module")
def room():
    pts = room_cloud()
    return pts, voxel_features(pts, 0.3)


def _matches(planes: list[Plane], n: np.ndarray, d: float, angle_deg: float = 2.0, offset: float = 0.02):
    """Planes agreeing with the true plane n . x + d = 0 (either sign)."""
    out = []
    for p in planes:
        s = 1.0 if p.normal @ n >= 0 else -1.0
        ang = np.degrees(np.arccos(np.clip(s * p.normal @ n, -1, 1)))
        if ang <= angle_deg and abs(p.offset - s * d) <= offset:
            out.append(p)
    return out


def test_room_each_true_plane_found_once(room):
    pts, f = room
    seg = segment_planes(f, rng=np.random.default_rng(0))
    assert len(seg.planes) == 7, [(p.normal.round(3), round(p.offset, 3), p.voxels.size) for p in seg.planes]
    for n, d, _, _ in room_truth():
        found = _matches(seg.planes, n, d)
        assert len(found) == 1, (n, d)
    for p in seg.planes:           # normals towards the sensor: its side of the plane is positive
        assert p.offset > 0 and p.normal @ (np.zeros(3) - p.centroid) > 0


def test_plane_fields_are_consistent(room):
    pts, f = room
    seg = segment_planes(f, rng=np.random.default_rng(1))
    sizes = [p.voxels.size for p in seg.planes]
    assert sizes == sorted(sizes, reverse=True)
    assert seg.labels.shape == (len(f),)
    for i, p in enumerate(seg.planes):
        assert np.array_equal(np.flatnonzero(seg.labels == i), p.voxels)
        assert f.planar[p.voxels].all()
        assert p.n_points == int(f.count[p.voxels].sum())
        assert p.area == pytest.approx(p.voxels.size * 0.09)
        assert 0.007 < p.rms < 0.013            # 1 cm noise
        assert np.linalg.norm(p.normal) == pytest.approx(1.0)
        assert p.normal @ p.centroid + p.offset == pytest.approx(0.0, abs=1e-9)
        assert np.all(p.extent_min <= p.centroid) and np.all(p.centroid <= p.extent_max)
        assert np.linalg.eigvalsh(p.scatter)[0] == pytest.approx(p.rms ** 2)
        # the pooled scatter is the points' own: refit from the raw points agrees
        own = pts[np.isin(f.point_voxel, p.voxels)]
        c = own.mean(axis=0)
        assert np.allclose(p.centroid, c, atol=1e-9)
        assert np.allclose(p.scatter, (own - c).T @ (own - c) / len(own), atol=1e-9)
    assert seg.seconds > 0


def test_quality_on_the_room(room):
    pts, f = room
    seg = segment_planes(f, rng=np.random.default_rng(0))
    q = plane_quality(pts, seg.point_labels(f.point_voxel), seg.planes, room_truth())
    assert np.all(q.fragments == 1)
    assert sorted(q.match.tolist()) == list(range(7))
    assert np.all(q.purity > 0.97)
    assert np.all(q.coverage[q.seen] > 0.6)
    assert np.nanmax(q.angle_deg) < 1.0 and np.nanmax(q.offset_err) < 0.01


def test_sphere_and_noise_give_no_planes():
    rng = np.random.default_rng(3)
    d = rng.normal(size=(65000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    sphere = 2.0 * d + rng.normal(0, 0.01, d.shape)
    assert len(segment_planes(voxel_features(sphere, 0.3)).planes) <= 1
    noise = rng.uniform(-3, 3, (65000, 3))
    assert segment_planes(voxel_features(noise, 0.3)).planes == []


def test_deterministic_with_a_fixed_rng(room):
    _, f = room
    a = segment_planes(f, rng=np.random.default_rng(7))
    b = segment_planes(f, rng=np.random.default_rng(7))
    assert np.array_equal(a.labels, b.labels) and a.seeds_tried == b.seeds_tried
    for p, q in zip(a.planes, b.planes):
        assert np.array_equal(p.normal, q.normal) and p.offset == q.offset
    # no rng: the config's seed
    c = segment_planes(f, RegionGrowConfig(seed=5))
    d = segment_planes(f, RegionGrowConfig(seed=5))
    assert np.array_equal(c.labels, d.labels)
    # another draw: the same planes (the grown regions may differ at their rims)
    e = segment_planes(f, rng=np.random.default_rng(8))
    assert len(e.planes) == len(a.planes)
    for p in a.planes:
        assert len(_matches(e.planes, p.normal, p.offset, 0.5, 0.005)) == 1


def test_tilted_plane_grows_over_edge_and_corner_neighbours():
    # normal (1, 1, 1): voxels of the plane touch by edges and corners, seldom by faces
    rng = np.random.default_rng(4)
    n = np.ones(3) / np.sqrt(3)
    u = np.cross(n, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    w = np.cross(n, u)
    ab = rng.uniform(-3, 3, (60000, 2))
    pts = np.array([1.0, 2.0, 3.0]) + ab[:, :1] * u + ab[:, 1:] * w + rng.normal(0, 0.005, (60000, 1)) * n
    f = voxel_features(pts, 0.3)
    seg = segment_planes(f)
    assert len(seg.planes) == 1
    p = seg.planes[0]
    assert p.voxels.size >= 0.9 * f.planar.sum()
    assert np.degrees(np.arccos(abs(p.normal @ n))) < 0.5
    assert p.normal @ p.centroid < 0           # towards the origin


def _floor(side: float, rng) -> np.ndarray:
    k = int(side * side / 0.09 * 12)
    return np.c_[rng.uniform(-side / 2, side / 2, (k, 2)), rng.normal(-1.0, 0.01, k)]


def test_many_voxels_do_not_degrade():
    # 16 times the voxels: the time per voxel must not grow (a per-voxel or quadratic
    # region growth would); best of 3, generous bound for a shared machine
    rng = np.random.default_rng(5)
    per_voxel = []
    for side in (10.0, 40.0):
        f = voxel_features(_floor(side, rng), 0.3)
        seg = segment_planes(f)
        assert len(seg.planes) == 1 and seg.planes[0].voxels.size >= 0.95 * f.planar.sum()
        best = min(segment_planes(f).seconds for _ in range(3))
        per_voxel.append(best / len(f))
    assert per_voxel[1] < 2.0 * per_voxel[0], per_voxel


def test_small_patch_below_min_voxels_is_no_plane():
    rng = np.random.default_rng(6)
    pts = np.c_[rng.uniform(0.0, 0.6, (3000, 2)), rng.normal(1.05, 0.005, 3000)]   # 2 x 2 voxels
    f = voxel_features(pts, 0.3)
    assert 0 < f.planar.sum() < 6
    assert segment_planes(f).planes == []
    assert len(segment_planes(f, RegionGrowConfig(min_voxels=1, seed_min_distance=0.05,
                                                  seed_max_distance=0.1)).planes) == 1


def test_empty_features_and_grouped_features():
    f = voxel_features(np.zeros((0, 3)), 0.3)
    seg = segment_planes(f)
    assert seg.planes == [] and seg.labels.shape == (0,)
    pts = room_cloud(5000)
    g = voxel_features(pts, 0.3, groups=(np.arange(5000) % 2))
    with pytest.raises(ValueError, match="unique"):
        segment_planes(g)


def test_config_is_typed_and_frozen():
    with pytest.raises(ValidationError):
        RegionGrowConfig(grow_angel_deg=5.0)
    with pytest.raises(ValidationError):
        RegionGrowConfig(min_voxels=0)
    cfg = RegionGrowConfig()
    with pytest.raises(ValidationError):
        cfg.min_voxels = 3
    with pytest.raises(ValueError):
        segment_planes(voxel_features(room_cloud(2000), 0.3),
                       RegionGrowConfig(seed_min_distance=1.0, seed_max_distance=0.5))


def test_neighbour_lookup():
    keys = np.array([[0, 0, 0], [1, 1, 1], [-1, 0, 0], [5, 5, 5]])
    look = neighbour_lookup(keys)
    nb = look.neighbours(np.array([0, 3]))
    assert nb.shape == (2, 26)
    assert set(nb[0][nb[0] >= 0].tolist()) == {1, 2}
    assert (nb[1] == -1).all()


def test_ransac_finds_the_same_big_planes(room):
    pts, f = room
    rs = ransac_planes(pts, distance=0.03, max_planes=8, min_points=500)
    assert rs.labels.shape == (len(pts),)
    rg = segment_planes(f, rng=np.random.default_rng(0))
    for n, d, _, _ in room_truth()[:6]:       # the room's faces; the table top is below min_points
        assert len(_matches(rs.planes, n, d)) >= 1, (n, d)
        assert len(_matches(rg.planes, n, d)) == 1
    for i, p in enumerate(rs.planes):
        inl = pts[rs.labels == i]
        assert p.n_points == len(inl)
        assert np.all(np.abs(inl @ p.normal + p.offset) <= 0.06)
        assert p.offset > 0 and p.voxels.size == 0
    sizes = [p.n_points for p in rs.planes]
    assert sizes == sorted(sizes, reverse=True)


def test_flat_scene_sweep():
    # a static sweep of the simulator's flat (base_link: origin on the floor, sensor at the mount)
    import frontends.spin_geometry as spin
    import tests.sim3d as sim3d
    scene = sim3d.flat(0)
    pose = (1.2, 1.2, 0.3)
    msg = sim3d.simulate_sweep(scene, pose, seed=1)
    sp = spin.from_message(msg)
    view = msg.mount.matrix()[:3, 3]
    f = voxel_features(sp.points, 0.3)
    seg = segment_planes(f, RegionGrowConfig(viewpoint=tuple(view)))
    T = np.eye(4)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = pose[:2]
    q = plane_quality(sp.points, seg.point_labels(f.point_voxel), seg.planes, scene.planes(), pose=T)
    assert len(seg.planes) >= 5
    assert np.all(q.match >= 0) and np.all(q.purity > 0.9)
    assert np.nanmax(q.angle_deg) < 1.0 and np.nanmax(q.offset_err) < 0.02
    # floor and ceiling: the two biggest, found once, most of their points covered
    faces = scene.planes()
    floor = q.surface_of_face[next(k for k, x in enumerate(faces) if x[0][2] == 1 and x[1] == 0.0)]
    ceiling = q.surface_of_face[next(k for k, x in enumerate(faces) if x[0][2] == -1 and x[1] == 2.6)]
    assert set(q.match[:2].tolist()) == {floor, ceiling}
    assert q.fragments[floor] == 1 and q.fragments[ceiling] == 1
    assert q.coverage[floor] > 0.7 and q.coverage[ceiling] > 0.7
    for p in seg.planes:
        assert p.rms < 0.02 and p.normal @ (view - p.centroid) > 0


def test_viewpoint_orients_normals_when_the_frame_origin_is_on_the_floor(room):
    # base_link-like frame: origin on the floor, the sensor 1.2 m above it
    pts, _ = room
    up = np.array([0.0, 0.0, 1.2])
    f = voxel_features(pts + up, 0.3)
    seg = segment_planes(f, RegionGrowConfig(viewpoint=tuple(up)))
    floor = _matches(seg.planes, np.array([0.0, 0.0, 1.0]), 0.0)
    assert len(floor) == 1 and floor[0].normal[2] > 0.999
    for p in seg.planes:
        assert p.normal @ (up - p.centroid) > 0
    rs = ransac_planes(pts + up, max_planes=3, viewpoint=up)
    for p in rs.planes:
        assert p.normal @ (up - p.centroid) > 0


def test_grow_nonplanar_covers_more_of_a_sweep_and_stays_pure():
    import frontends.spin_geometry as spin
    import tests.sim3d as sim3d
    scene = sim3d.flat(0)
    pose = (4.6, 2.5, np.pi)
    msg = sim3d.simulate_sweep(scene, pose, seed=2)
    sp = spin.from_message(msg)
    view = tuple(msg.mount.matrix()[:3, 3])
    f = voxel_features(sp.points, 0.3)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(pose[2]), -np.sin(pose[2])], [np.sin(pose[2]), np.cos(pose[2])]]
    T[:2, 3] = pose[:2]
    cov = {}
    for on in (False, True):
        seg = segment_planes(f, RegionGrowConfig(viewpoint=view, grow_nonplanar=on))
        q = plane_quality(sp.points, seg.point_labels(f.point_voxel), seg.planes, scene.planes(), pose=T,
                          min_extent=0.5)
        assert np.all(q.purity > 0.9) and np.nanmax(q.angle_deg) < 2.0
        got = np.nan_to_num(q.coverage[q.seen])
        cov[on] = (got * q.truth_points[q.seen]).sum() / q.truth_points[q.seen].sum()
        members = np.concatenate([p.voxels for p in seg.planes])
        assert f.planar[members].all() != on          # the option takes non-planar voxels too
    assert cov[True] > cov[False] + 0.05, cov


def test_grow_nonplanar_on_the_room(room):
    _, f = room
    seg = segment_planes(f, RegionGrowConfig(grow_nonplanar=True), rng=np.random.default_rng(0))
    assert len(seg.planes) == 7
    for n, d, _, _ in room_truth():
        assert len(_matches(seg.planes, n, d)) == 1, (n, d)
