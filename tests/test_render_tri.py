"""The line-laser triangulation renderer (tests/render_tri.py): contract geometry, truth, effects."""

import dataclasses
import math

import numpy as np
import pytest

from tests.render_tri import (
    MAT, MIRROR, STAIRWELL, Ambient, Camera, SceneBuilder, cam_to_scanner, camera_pose, flat_scene,
    render_frame, render_stripes, room_scene, scan, scanner_to_world, turntable_frame,
)

SMALL = Camera(pu=243, pv=324)
CAM = Camera()
MAT_VIEW = ((6.0, 1.4, 0.0), 0.0)          # in room B, looking across the black mat at the white freezer
MIRROR_VIEW = ((5.6, 1.0, -math.pi / 2), 0.0)  # facing the mirror on the south wall, 1 m away
BOUNCE_VIEW = ((5.0, 1.0, -math.pi / 2 + 0.5), 0.0)


def stripe_of(img: np.ndarray, channel: int = 1, threshold: float = 20.0) -> np.ndarray:
    """A minimal colour-selective extractor (independent of frontends/): sub-pixel column per row or NaN."""
    im = img.astype(np.float64)
    s = np.clip(im[..., channel] - np.delete(im, channel, axis=2).max(axis=2), 0.0, None)
    j = s.argmax(axis=1)
    rows = np.arange(len(s))
    cols = np.clip(j[:, None] + np.arange(-2, 3), 0, s.shape[1] - 1)
    w = s[rows[:, None], cols]
    w = np.clip(w - w.min(axis=1, keepdims=True), 0.0, None)
    with np.errstate(invalid="ignore"):
        iu = (w * cols).sum(axis=1) / w.sum(axis=1)
    return np.where(s[rows, j] >= threshold, iu, np.nan)


def image_points(img, pose, theta, camera, **kw) -> np.ndarray:
    """World points of an image's stripe by the contract (the renderer's own inverse)."""
    iu = stripe_of(img, **kw)
    ok = np.isfinite(iu)
    p_cam = camera.sheet_point(iu[ok], np.flatnonzero(ok))
    return scanner_to_world(cam_to_scanner(p_cam, theta, camera), pose)


def test_deterministic():
    a, ta = render_frame(flat_scene(3), (1.0, 1.2, 0.4), 1.0, SMALL, seed=5)
    b, tb = render_frame(flat_scene(3), (1.0, 1.2, 0.4), 1.0, SMALL, seed=5)
    c, _ = render_frame(flat_scene(3), (1.0, 1.2, 0.4), 1.0, SMALL, seed=6)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    np.testing.assert_array_equal(ta.iu, tb.iu)
    assert not np.array_equal(flat_scene(3).geom.boxes, flat_scene(4).geom.boxes)
    s1 = [st.iu for _, st, _ in scan(flat_scene(0), (2.0, 2.0, 0.0), SMALL, steps=4, images=False, jitter=0.2)]
    s2 = [st.iu for _, st, _ in scan(flat_scene(0), (2.0, 2.0, 0.0), SMALL, steps=4, images=False, jitter=0.2)]
    np.testing.assert_array_equal(np.array(s1), np.array(s2))


def test_contract_round_trip():
    rng = np.random.default_rng(0)
    iu, iv = rng.uniform(0, CAM.pu - 1, 1000), rng.uniform(0, CAM.pv - 1, 1000)
    u, v = CAM.project(CAM.ray(iu, iv) * rng.uniform(0.1, 10.0, (1000, 1)))
    assert np.abs(u - iu).max() < 1e-9 and np.abs(v - iv).max() < 1e-9
    # sheet_point: on the ray's pixel and on the sheet through (-a, 0, 0) along (cos L, sin L, 0)
    p = CAM.sheet_point(iu, iv)
    u, v = CAM.project(p)
    assert np.abs(u - iu).max() < 1e-9 and np.abs(v - iv).max() < 1e-9
    n = np.array([-math.sin(CAM.L), math.cos(CAM.L), 0.0])
    assert np.abs((p - (-CAM.a, 0.0, 0.0)) @ n).max() < 1e-9
    # frames: at theta = 0 the camera looks along base_link +x, from h above the floor
    np.testing.assert_allclose(cam_to_scanner([0.0, 1.0, 0.0], 0.0, CAM), [1.0, 0.0, CAM.h], atol=1e-12)
    np.testing.assert_allclose(cam_to_scanner([0.0, 1.0, 0.0], math.pi / 2, CAM), [0.0, 1.0, CAM.h], atol=1e-12)
    R, C = camera_pose((1.0, 2.0, math.pi / 2), 0.0, CAM)
    np.testing.assert_allclose(R @ [0.0, 1.0, 0.0] + C, [1.0, 3.0, CAM.h], atol=1e-12)


@pytest.mark.parametrize("camera", [CAM, SMALL], ids=["full", "small"])
def test_wall_stripe_where_the_contract_says(camera):
    # the east wall of room_scene is at x = 1.5: 0.83 m in front of the camera
    d = 0.83
    img, tr = render_frame(room_scene(), (1.5 - d, 0.0, 0.0), 0.0, camera, seed=1)
    expected = (math.atan2(d, -camera.a + d / math.tan(camera.L)) - math.pi / 2) / camera.qu * camera.pu + camera.pu / 2
    wall = np.isclose(tr.world[:, 0], 1.5)
    assert wall.sum() > 0.4 * camera.pv
    assert np.abs(tr.iu[wall] - expected).max() < 1e-9
    np.testing.assert_allclose(tr.scanner[wall, 0], d, atol=1e-12)
    iu = stripe_of(img)
    assert np.nanmedian(np.abs(iu[wall] - expected)) < 0.1 and np.nanmax(np.abs(iu[wall] - expected)) < 0.3


@pytest.mark.parametrize("pose,theta", [((1.0, 1.2, 0.3), 0.5), ((3.0, 2.0, 2.0), 1.0), ((6.0, 1.4, 0.0), 0.0),
                                        ((5.0, 2.0, -1.0), 2.5), ((2.0, 1.5, 0.0), 0.0)])
def test_lit_points_on_the_sheet_and_the_surface(pose, theta):
    scene = flat_scene(1)
    _, tr = render_frame(scene, pose, theta, SMALL)
    lit = tr.lit
    assert lit.sum() > 0.5 * SMALL.pv
    R, C = camera_pose(pose, theta, SMALL)
    p_cam = (tr.world[lit] - C) @ R
    n = np.array([-math.sin(SMALL.L), math.cos(SMALL.L), 0.0])
    assert np.abs((p_cam - (-SMALL.a, 0.0, 0.0)) @ n).max() < 1e-9
    assert scene.distance(tr.world[lit]).max() < 1e-9
    # the contract's triangulation of the true stripe gives the point back
    np.testing.assert_allclose(SMALL.sheet_point(tr.iu[lit], tr.iv[lit]), p_cam, atol=1e-9)
    np.testing.assert_allclose(scanner_to_world(tr.scanner[lit], pose), tr.world[lit], atol=1e-12)


def _post_scene(on_laser: bool):
    """A wall at x = 1.5 and a thin post at x = 1.0: on the laser's line or on the camera's line of sight."""
    b = SceneBuilder()
    b.box("floor", "floor", (-1.0, -2.0, -0.1), (1.6, 2.0, 0.0))
    b.box("wall", "white", (1.5, -2.0, 0.0), (1.6, 2.0, 2.4))
    y = -0.291 if on_laser else -0.349          # the sheet / the camera->stripe line at x = 1.0
    b.box("post", "wood", (0.99, y - 0.015, 0.0), (1.01, y + 0.015, 0.6))
    return b.build()


def test_occlusion_by_a_post():
    # on the camera's line of sight: the laser reaches the wall behind, the camera cannot see it there
    scene = _post_scene(on_laser=False)
    wall, post = int(np.flatnonzero(scene.select("wall"))[0]), int(np.flatnonzero(scene.select("post"))[0])
    _, tr = render_frame(scene, (0.0, 0.0, 0.0), 0.0, SMALL)
    hidden = (tr.obj == wall) & ~tr.lit
    assert hidden.sum() > 20 and not (tr.obj == post).any()
    assert tr.world[tr.lit & (tr.obj == wall), 2].min() > 0.6       # seen over the post's top only
    R, C = camera_pose((0.0, 0.0, 0.0), 0.0, SMALL)
    iu, _ = SMALL.project((tr.world[tr.lit] - C) @ R)
    assert np.abs(iu - tr.iu[tr.lit]).max() < 1e-9
    # in the laser's way: the post is lit and the wall behind it is dark
    scene = _post_scene(on_laser=True)
    _, tr = render_frame(scene, (0.0, 0.0, 0.0), 0.0, SMALL)
    on_post = tr.lit & (tr.obj == post)
    assert on_post.sum() > 20 and on_post.sum() == (tr.obj == post).sum()
    np.testing.assert_allclose(tr.world[on_post, 0], 0.99, atol=1e-9)
    assert tr.world[tr.lit & (tr.obj == wall), 2].min() > 0.6        # the wall is lit only above the post


def test_black_floor_is_dark_and_puts_points_below_the_floor():
    scene = flat_scene(0)
    mat = int(np.flatnonzero(scene.select("mat"))[0])
    plain = dataclasses.replace(scene, albedo=np.where(scene.select("mat"), scene.albedo[0], scene.albedo),
                                specular=np.zeros(len(scene)))
    pose, theta = MAT_VIEW
    img, tr = render_frame(scene, pose, theta, CAM, seed=2)
    img0, tr0 = render_frame(plain, pose, theta, CAM, seed=2)
    on_mat = tr.lit & (tr.obj == mat)
    assert on_mat.sum() > 50
    assert (tr.peak[on_mat] < 0.1 * tr0.peak[on_mat]).all()                 # the diffuse part is weak
    bright = on_mat & (tr0.peak > 40)                  # where a plain floor gives a clear stripe
    found = lambda im: np.abs(stripe_of(im)[bright] - tr.iu[bright]) < 1.0    # noqa: E731
    assert bright.sum() > 50 and found(img0).mean() > 0.95
    assert found(img).mean() < 0.4                                            # most of the mat's stripe is lost
    # the camera sees the lit freezer mirrored in the mat: apparent points below the floor
    refl = tr.spurious.kind == 2
    assert refl.sum() > 100 and (tr.spurious.world[refl, 2] < -0.01).all()
    below = image_points(img, pose, theta, CAM)
    assert (below[:, 2] < -0.05).sum() > 100
    assert (image_points(img0, pose, theta, CAM)[:, 2] < -0.02).sum() == 0


def test_mirror_gives_no_point_on_itself():
    scene = flat_scene(0)
    mirror = int(np.flatnonzero(scene.select("mirror"))[0])
    frames = {view: render_frame(scene, *view, CAM, seed=3) for view in (MIRROR_VIEW, BOUNCE_VIEW)}
    for (pose, theta), (img, tr) in frames.items():
        on_mirror = tr.obj == mirror
        assert on_mirror.sum() > 200
        assert tr.peak[on_mirror].max() < 5.0                        # too faint to stand out
        pts = image_points(img, pose, theta, CAM)
        near = (np.abs(pts[:, 1] - 0.01) < 0.02) & (pts[:, 0] > MIRROR[0]) & (pts[:, 0] < MIRROR[1])
        assert (near & (pts[:, 2] > 0.06)).sum() == 0          # (below 0.05 m: the wall under the mirror)
    # at an angle the mirrored laser lands on the floor, seen as a spurious stripe off the sheet
    sp = frames[BOUNCE_VIEW][1].spurious
    bounce = sp.world[sp.kind == 1]
    assert len(bounce) > 20
    assert scene.distance(bounce).max() < 1e-9                   # a real lit point ...
    R, C = camera_pose(*BOUNCE_VIEW, CAM)
    n = np.array([-math.sin(CAM.L), math.cos(CAM.L), 0.0])
    assert np.abs(((bounce - C) @ R - (-CAM.a, 0.0, 0.0)) @ n).min() > 0.05   # ... off the sheet: triangulates wrong
    # facing it, the camera sees the floor's stripe mirrored: apparent points behind the mirror
    sp = frames[MIRROR_VIEW][1].spurious
    assert (sp.kind == 2).any() and (sp.world[sp.kind == 2, 1] < 0).all()


def test_cliff_no_floor_beyond_the_edge():
    scene = flat_scene(0)
    x0, y0, x1, y1 = STAIRWELL
    pose = (x0 - 0.4, 0.5 * (y0 + y1), 0.0)
    pts = np.concatenate([tr.world[tr.lit] for _, _, tr in scan(scene, pose, SMALL, steps=24, images=False)])
    e = 1e-6
    over = (pts[:, 0] > x0 + e) & (pts[:, 0] < x1 - e) & (pts[:, 1] > y0 + e) & (pts[:, 1] < y1 - e)
    assert over.sum() > 20
    assert pts[over, 2].max() < -0.17                 # the stairs down there, no floor-level point
    assert (scene.floor_height(pts[over, 0], pts[over, 1]) < -0.17).all()
    assert scene.floor_height(x0 - 0.1, y0 + 0.2) == 0.0 and scene.floor_height(x0 + 0.1, y0 + 0.2) < 0
    assert scene.floor_height(-5.0, 0.0) == -np.inf
    assert not scene.free([[x0 - 0.1, y0 + 0.4]])[0] and scene.free([[x0 - 0.3, y0 + 0.4]])[0]


def test_free_space():
    scene = flat_scene(0)
    assert scene.free([[2.0, 2.0], [6.1, 1.5], [4.05, 1.45]]).all()       # both rooms and the door
    assert not scene.free([[4.05, 0.5], [0.05, 1.5], [2.0, 1.5]]).any()   # the wall, next to it, the tape
    under_bridge = [[2.9, 0.9]]
    assert scene.free(under_bridge)[0] and not scene.free(under_bridge, robot_height=0.35)[0]
    assert scene.free([[2.5, 2.55]])[0]                                   # the cable can be driven over
    mx0, my0, mx1, my1 = MAT
    assert scene.free([[0.5 * (mx0 + mx1), 0.5 * (my0 + my1)]])[0]       # the mat is floor


def test_lamps_in_the_image_not_in_the_truth():
    scene = room_scene(lamps=True)
    img, tr = render_frame(scene, (0.0, 0.0, 0.0), 0.0, CAM, seed=4)
    assert {name for name, _, _ in tr.lamps} == {"white lamp", "amber lamp"}
    for name, iu, iv in tr.lamps:
        r, c = int(round(iv)), int(round(iu))
        assert img[r, c, 0] == 255                                        # saturated: a red-only argmax takes it
        assert abs(tr.iu[r] - iu) > 30 and len(tr.spurious) == 0          # no laser there
        assert np.abs(stripe_of(img)[r] - tr.iu[r]) < 0.5                 # the colour-selective stripe is the laser
        j = img[r, :, 0].argmax()                                         # the red channel's argmax: the lamp
        assert img[r, j, 0] == 255 and abs(j - tr.iu[r]) > 30
    dark, tr0 = render_frame(scene, (0.0, 0.0, 0.0), 0.0, CAM, ambient=Ambient(lamps=False), seed=4)
    np.testing.assert_array_equal(tr0.iu, tr.iu)
    assert tr0.lamps == [] and dark.max(axis=2).mean() < img.max(axis=2).mean()


def test_stripes_match_the_frame_truth():
    scene = flat_scene(2)
    pose, theta = (1.5, 1.0, 0.7), 0.9
    st, tr = render_stripes(scene, pose, theta, SMALL, threshold=0.0)
    own = st.source == 0
    np.testing.assert_allclose(st.iu[own], tr.iu[own], atol=1e-12)
    assert own.sum() > 0.9 * tr.lit.sum()
    st2, _ = render_stripes(scene, pose, theta, SMALL, threshold=0.0, jitter=0.3, seed=1)
    err = st2.iu[own] - tr.iu[own]
    assert 0.2 < err.std() < 0.4
    # a robot's stripe is the brightest spot of each row: where the mat's reflection outshines the mat
    st, tr = render_stripes(scene, *MAT_VIEW, CAM)
    assert (st.source == 2).sum() > 100 and np.isfinite(st.iu[st.source == 2]).all()


def test_scan_covers_a_turn_and_frames_go_on_the_wire():
    thetas = [th for th, _, _ in scan(room_scene(), (0.0, 0.0, 0.0), SMALL, steps=8, images=False)]
    np.testing.assert_allclose(thetas, np.arange(8) * math.pi / 4)
    th, img, tr = next(scan(room_scene(), (0.0, 0.0, 0.0), SMALL, steps=8))
    assert img.shape == (SMALL.pv, SMALL.pu, 3) and img.dtype == np.uint8
    assert turntable_frame(img, th, SMALL).image.shape == img.shape
    st, _ = render_stripes(room_scene(), (0.0, 0.0, 0.0), 0.3, SMALL)
    msg = turntable_frame(st, 0.3, SMALL, step=1, steps=8)
    assert msg.stripe_columns.shape == (SMALL.pv,) and (msg.stripe_columns >= 0).sum() == np.isfinite(st.iu).sum()
