"""frontends.triangulation on rendered frames (tests/render_tri.py): accuracy, falloff, lamps."""

import math

import numpy as np
import pytest

from frontends.scanner_design import falloff
from frontends.triangulation import ScannerConfig, extract_stripe, to_scanner_frame, to_world, triangulate
from tests.render_tri import Camera, flat_scene, render_frame, room_scene

CAM = Camera()


def config_of(camera: Camera, **kw) -> ScannerConfig:
    kw = {"laser_colour": "green", "row_step": 1, **kw}
    return ScannerConfig(pu=camera.pu, pv=camera.pv, qu_deg=camera.qu_deg, qv_deg=camera.qv_deg, boom=camera.a,
                         laser_angle_deg=camera.L_deg, mount_height=camera.h, **kw)


def frame_points(img, theta, cfg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, iu, scanner-frame points) of the extracted stripe, one per valid row."""
    st = extract_stripe(img, cfg)
    ok = st.valid
    rows, iu = st.rows[ok], st.iu[ok]
    return rows, iu, to_scanner_frame(triangulate(iu, rows, cfg, keep_nan=True), theta, cfg)


def test_within_1cm_at_83cm():
    # the seed measured 82.95 cm at 83 cm; here the east wall of room_scene, 0.83 m ahead
    d = 0.83
    cfg = config_of(CAM)
    img, tr = render_frame(room_scene(), (1.5 - d, 0.0, 0.0), 0.0, CAM, seed=11)
    rows, iu, pts = frame_points(img, 0.0, cfg)
    wall = np.isclose(tr.world[rows, 0], 1.5)
    assert wall.sum() > 0.4 * CAM.pv
    err = np.linalg.norm(pts[wall] - tr.scanner[rows[wall]], axis=1)
    assert err.max() < 0.01 and np.median(err) < 0.001
    assert abs(np.median(pts[wall, 0]) - d) < 0.001
    assert np.abs(iu[wall] - tr.iu[rows[wall]]).max() < 0.5


@pytest.mark.parametrize("pose,theta", [((1.0, 1.2, 0.3), 0.5), ((3.0, 2.0, 2.0), 1.0), ((5.0, 2.0, -1.0), 2.5),
                                        ((1.0, 1.3, math.pi / 2), 0.3)])
def test_flat_frames_accuracy(pose, theta):
    scene = flat_scene(0)
    cfg = config_of(CAM)
    img, tr = render_frame(scene, pose, theta, CAM, seed=12)
    rows, iu, pts = frame_points(img, theta, cfg)
    own = tr.lit[rows] & ~np.isin(rows, tr.spurious.iv)     # rows showing only their own laser hit
    assert own.sum() > 0.25 * CAM.pv                        # (beyond ~2.5 m the stripe is below threshold)
    err = np.linalg.norm(pts[own] - tr.scanner[rows[own]], axis=1)
    rng = np.hypot(tr.scanner[rows[own], 0], tr.scanner[rows[own], 1])
    near = rng < 1.5
    assert near.sum() > 100 and np.percentile(err[near], 95) < 0.01
    # in the world every extracted point of those rows lies on a true surface (edges smear a few)
    world = to_world(pts[own], pose)
    assert np.percentile(scene.distance(world[near]), 95) < 0.01


@pytest.mark.parametrize("depth", [0.3, 0.5, 0.83, 1.5, 2.5])
def test_error_per_pixel_follows_the_analytic_falloff(depth):
    """Depth change per pixel of stripe motion, from renders of the wall at depth and 2 % further."""
    cfg = config_of(CAM)
    cols, noise_ratio = [], None
    for d in (depth, depth * 1.02):
        # a laser just below saturation at each depth: a clipped flat top rounds to half pixels
        img, tr = render_frame(room_scene(), (1.5 - d, 0.0, 0.0), 0.0, CAM, seed=13, laser_power=300.0 * d * d)
        rows, iu, pts = frame_points(img, 0.0, cfg)
        wall = np.isclose(tr.world[rows, 0], 1.5)
        assert wall.sum() > 100
        cols.append(np.median(iu[wall]))
        if noise_ratio is None:  # the same from the noise: depth error over column error, row by row
            du = iu[wall] - tr.iu[rows[wall]]
            dy = pts[wall, 0] - tr.scanner[rows[wall], 0]
            big = np.abs(du) > 1e-3
            noise_ratio = np.median(np.abs(dy[big] / du[big]))
    measured = 0.02 * depth / abs(cols[1] - cols[0])
    expected = float(falloff(cfg, [depth * 1.01]).dy[0])
    assert 1 / 1.03 < measured / expected < 1.03
    assert 1 / 1.01 < noise_ratio / float(falloff(cfg, [depth]).dy[0]) < 1.01


def _explained(iu, rows, tr, tol=1.0) -> np.ndarray:
    """True where an extracted column is the row's laser hit or one of its spurious spots."""
    own = np.abs(iu - tr.iu[rows]) < tol
    sp = tr.spurious
    if len(sp):
        d = np.abs(iu[:, None] - sp.iu[None, :])
        own |= ((d < tol) & (rows[:, None] == sp.iv[None, :])).any(axis=1)
    return own


def test_lamps_give_no_points_with_colour_selective_detection():
    scene = room_scene(lamps=True)
    img, tr = render_frame(scene, (0.0, 0.0, 0.0), 0.0, CAM, seed=14)
    assert len(tr.lamps) == 2
    lamp_rows = np.unique(np.concatenate([np.arange(int(v) - 10, int(v) + 11) for _, _, v in tr.lamps]))
    st = extract_stripe(img, config_of(CAM))
    assert np.isfinite(st.iu[lamp_rows]).all() and _explained(st.iu[lamp_rows], lamp_rows, tr).all()
    # the seed's plain-channel argmax takes the lamps: the red channel (its red laser) and the green one
    for colour in ("red", "green"):
        plain = extract_stripe(img, config_of(CAM, laser_colour=colour, selectivity=0.0))
        ok = np.isfinite(plain.iu[lamp_rows])
        assert (~_explained(plain.iu[lamp_rows][ok], lamp_rows[ok], tr)).sum() > 10


@pytest.mark.parametrize("pose", [(2.6, 1.9, 0.0), (3.0, 1.9, 0.0)])
def test_flat_lamps_and_mirror_leave_only_laser_points(pose):
    """Over a coarse turn in room A (lamps in view at some angles) every point is the laser's."""
    scene = flat_scene(0)
    cfg = config_of(CAM)
    seen_lamps = 0
    for k in range(12):
        theta = 2 * math.pi * k / 12
        img, tr = render_frame(scene, pose, theta, CAM, seed=100 + k)
        seen_lamps += len(tr.lamps)
        st = extract_stripe(img, cfg)
        ok = st.valid
        assert _explained(st.iu[ok], st.rows[ok], tr, tol=1.5).mean() > 0.995
    assert seen_lamps >= 2
