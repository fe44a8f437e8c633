"""Camera + line-laser triangulation (issue 6): equations, stripe finding, frames, design helpers."""

import numpy as np
import pytest

from frontends.scanner_design import boom_design, falloff, falloff_png, mount_height, scan_range
from frontends.triangulation import (CalibratedScanner, OPENCV_TO_CAMERA, ScannerConfig, StripeSettings, Stripe,
                                     extract_stripe, frame_points, laser_twist, project, stripe_image,
                                     to_scanner_frame, to_world, triangulate)

CFG = ScannerConfig()


def sheet_point(cfg, s, z):
    """Points on the laser sheet: s along the sheet from the laser at (-a, 0, 0), height z."""
    L = cfg.laser_angle
    s, z = np.broadcast_arrays(np.asarray(s, float), np.asarray(z, float))
    return np.stack([-cfg.boom + s * np.cos(L), s * np.sin(L), z], axis=-1)


# ---------------------------------------------------------------- equations

def test_straight_ahead_is_a_tan_L():
    p = triangulate([CFG.pu / 2], [CFG.pv / 2], CFG)
    assert p.shape == (1, 3)
    np.testing.assert_allclose(p[0], [0.0, 0.175 * np.tan(np.radians(65.0)), 0.0], atol=1e-12)


def test_hand_computed_points_match_line_intersection():
    # The ray of column iu and the laser line, intersected by a 2x2 solve (not the sine rule).
    iu = np.array([0.0, 100.0, 486.0, 900.0, 971.0])
    iv = np.array([0.0, 300.0, 648.0, 1000.0, 1295.0])
    p = triangulate(iu, iv, CFG)
    L = CFG.laser_angle
    for k in range(iu.size):
        phi = np.pi / 2 + (iu[k] / 972 - 0.5) * np.radians(47.0)
        t, s = np.linalg.solve([[np.cos(phi), -np.cos(L)], [np.sin(phi), -np.sin(L)]], [-0.175, 0.0])
        x, y = t * np.cos(phi), t * np.sin(phi)
        z = y * np.tan((0.5 - iv[k] / 1296) * np.radians(62.2))
        np.testing.assert_allclose(p[k], [x, y, z], rtol=1e-12, atol=1e-12)
    # near edge (iu = pu) sees the laser side: x < 0, close; far edge (iu = 0): x > 0, far
    assert p[-1, 0] < 0 < p[0, 0] and p[-1, 1] < 0.25 < 5.0 < p[0, 1]


def test_round_trip_sheet_points():
    rng = np.random.default_rng(0)
    s = rng.uniform(0.25, 3.0, 500)
    pts = sheet_point(CFG, s, 0.0)
    pts[:, 2] = pts[:, 1] * np.tan(rng.uniform(-0.5, 0.5, 500) * CFG.qv)  # inside the vertical FOV
    iu, iv = project(pts, CFG)
    inside = (iu >= 0) & (iu <= CFG.pu)
    assert inside.sum() > 300
    back = triangulate(iu[inside], iv[inside], CFG)
    np.testing.assert_allclose(back, pts[inside], atol=1e-9, rtol=0)


def test_rows_beyond_the_geometry_dropped_or_nan():
    cfg = CFG.model_copy(update={"laser_angle_deg": 70.0})  # far edge looks at 66.5 deg < L: parallel or behind
    iu = np.array([0.0, np.nan, 486.0])
    p = triangulate(iu, np.zeros(3), cfg)
    assert p.shape == (1, 3)
    full = triangulate(iu, np.zeros(3), cfg, keep_nan=True)
    assert full.shape == (3, 3) and np.isnan(full[:2]).all() and np.isfinite(full[2]).all()


def test_scanner_and_world_frames():
    cam = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.5]])            # ahead; right of the camera, up
    np.testing.assert_allclose(to_scanner_frame(cam, 0.0, CFG), [[1, 0, 0.13], [0, -1, 0.63]], atol=1e-12)
    np.testing.assert_allclose(to_scanner_frame(cam, np.pi / 2, CFG), [[0, 1, 0.13], [1, 0, 0.63]], atol=1e-12)
    per_point = to_scanner_frame(cam, np.array([0.0, np.pi / 2]), CFG)
    np.testing.assert_allclose(per_point, [[1, 0, 0.13], [1, 0, 0.63]], atol=1e-12)
    w = to_world(np.array([[1.0, 0.0, 0.2]]), (1.0, 2.0, np.pi / 2))
    np.testing.assert_allclose(w, [[1.0, 3.0, 0.2]], atol=1e-12)


def test_frame_points_checks_portrait_shape_and_matches_the_stripe_path():
    with pytest.raises(ValueError):
        frame_points(np.zeros((972, 1296, 3), np.uint8), 0.0, CFG)
    img = gaussian_stripe_image(CFG.pv, CFG.pu, 400.0 + 30 * np.sin(np.arange(CFG.pv) / 90.0), channel=0)  # red laser
    st = extract_stripe(img, CFG)
    a = frame_points(img, 0.3, CFG)
    b = frame_points(st, 0.3, CFG)
    np.testing.assert_allclose(a, b, atol=1e-12)
    np.testing.assert_allclose(stripe_image(img, CFG), triangulate(st.iu, st.rows, CFG), atol=1e-12)
    assert a.shape == (CFG.pv // CFG.row_step, 3)


# ---------------------------------------------------------------- stripe extraction

def gaussian_stripe_image(h, w, centre, amp=200.0, sigma=1.5, channel=1, background=10):
    cols = np.arange(w)
    g = amp * np.exp(-0.5 * ((cols[None, :] - np.asarray(centre)[:, None]) / sigma) ** 2)
    img = np.full((h, w, 3), background, np.uint8)
    img[..., channel] = np.clip(np.round(background + g), 0, 255).astype(np.uint8)
    return img


@pytest.mark.parametrize("subpixel,tol", [("gaussian", 0.05), ("parabolic", 0.08)])
def test_subpixel_accuracy_on_a_gaussian_stripe(subpixel, tol):
    rng = np.random.default_rng(1)
    h, w = 400, 972
    true = 300 + 200 * rng.uniform(size=h)
    img = gaussian_stripe_image(h, w, true)
    st = extract_stripe(img, StripeSettings(laser_colour="green", row_step=1, subpixel=subpixel))
    assert st.valid.all()
    assert np.abs(st.iu - true).max() < tol


def test_subpixel_on_a_float_single_channel_image():
    true = np.linspace(100.3, 600.7, 50)
    img = gaussian_stripe_image(50, 800, true)[..., 1].astype(np.float64)
    st = extract_stripe(img, StripeSettings(row_step=1))
    assert np.abs(st.iu - true).max() < 0.02


def test_white_and_red_lamps_do_not_beat_a_green_laser():
    h, w = 64, 640
    true = np.full(h, 420.3)
    img = gaussian_stripe_image(h, w, true, amp=150, background=20)
    img[:, 100:130] = 255                # white lamp, saturated
    img[:, 200:230] = (255, 40, 40)      # red lamp
    img[:, 260:300, :] += np.uint8(60)   # ambient grey light
    cfg = StripeSettings(laser_colour="green", row_step=1)
    st = extract_stripe(img, cfg)
    assert np.abs(st.iu - true).max() < 0.1
    # the seed's plain-channel argmax is fooled by the white lamp
    plain = extract_stripe(img, cfg.model_copy(update={"selectivity": 0.0}))
    assert np.all((plain.iu >= 100) & (plain.iu < 130))


def test_gate_finds_an_overexposed_white_core_not_a_white_lamp():
    # A real overexposed stripe: white core (all channels saturate), wide asymmetric green halo.
    h, w = 32, 640
    cols = np.arange(w)
    core, lamp = 300.4, 100.0
    img = np.full((h, w, 3), 15.0)
    halo = np.exp(-0.5 * ((cols - core - 3.0) / 9.0) ** 2)       # halo off-centre (scatter, JPEG chroma)
    img[..., 1] += 150 * halo
    white = 400 * np.exp(-0.5 * ((cols - core) / 1.2) ** 2)
    img += white[None, :, None]
    img[:, int(lamp) - 3:int(lamp) + 4] = 255.0                  # a white lamp, no halo
    img = np.clip(np.round(img), 0, 255).astype(np.uint8)
    gated = extract_stripe(img, StripeSettings(laser_colour="green", row_step=1, threshold=100, gate=6))
    assert np.abs(gated.iu - core).max() < 0.3
    halo_only = extract_stripe(img, StripeSettings(laser_colour="green", row_step=1, threshold=20))
    assert np.abs(halo_only.iu - core).min() > 1.0                # colour alone lands in the halo


def test_threshold_and_nan_rows():
    h, w = 40, 300
    true = np.full(h, 150.2)
    amp = np.where(np.arange(h) < 20, 150.0, 20.0)               # upper half bright, lower half dim
    img = np.full((h, w, 3), 10, np.uint8)
    g = amp[:, None] * np.exp(-0.5 * ((np.arange(w)[None, :] - true[:, None]) / 1.5) ** 2)
    img[..., 1] = np.round(10 + g).astype(np.uint8)
    img[30:] = 10                                                # no laser at all
    st = extract_stripe(img, StripeSettings(laser_colour="green", row_step=1, threshold=30))
    assert st.valid[:20].all() and not st.valid[20:].any()
    np.testing.assert_allclose(st.peak[:20], 150, atol=1.0)
    assert (st.peak[30:] == 0).all()
    cfg = ScannerConfig(pu=w, pv=h, row_step=1, laser_colour="green", threshold=30)
    assert triangulate(st.iu, st.rows, cfg).shape == (20, 3)
    assert np.isnan(triangulate(st.iu, st.rows, cfg, keep_nan=True)[20:]).all()


def test_row_step_keeps_every_nth_row():
    img = gaussian_stripe_image(100, 200, np.full(100, 80.0))
    st = extract_stripe(img, StripeSettings(laser_colour="green", row_step=8))
    np.testing.assert_array_equal(st.rows, np.arange(0, 100, 8))


def test_twist():
    rows = np.arange(0, 1296, 8)
    assert laser_twist(Stripe(rows, 400 + 0.01 * rows, np.full(rows.size, 99.0))) == pytest.approx(0.01)


# ---------------------------------------------------------------- calibrated form

K = np.array([[620.0, 0.0, 322.9], [0.0, 618.6, 239.4], [0.0, 0.0, 1.0]])
DIST = np.array([0.1137, -0.1937, -0.00111, -0.00216, -0.0352])


def test_calibrated_round_trip_through_distortion():
    plane = np.array([-0.9, 0.1, -0.4, 0.17])
    sc = CalibratedScanner(K, DIST, plane)
    rng = np.random.default_rng(2)
    # points on the plane in front of the camera
    u0, v0 = rng.uniform(20, 620, 300), rng.uniform(20, 460, 300)
    truth = sc.triangulate(u0, v0, keep_nan=True)
    front = np.isfinite(truth[:, 0])
    assert 200 < front.sum() < 300                                # some rays meet the plane behind the camera
    truth, u0, v0 = truth[front], u0[front], v0[front]
    np.testing.assert_allclose(truth @ sc.plane[:3] + sc.plane[3], 0.0, atol=1e-12)
    u, v = sc.project(truth)
    np.testing.assert_allclose(np.c_[u, v], np.c_[u0, v0], atol=1e-6)
    back = sc.triangulate(u, v)
    np.testing.assert_allclose(back, truth, atol=1e-8)


def test_calibrated_undistort_matches_opencv():
    import cv2
    sc = CalibratedScanner(K, DIST, [1, 0, 0, -0.1])
    uv = np.random.default_rng(3).uniform([0, 0], [640, 480], (200, 2))
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, DIST, criteria=(cv2.TERM_CRITERIA_COUNT, 20, 0)).reshape(-1, 2)
    x, y = sc.undistort(uv[:, 0], uv[:, 1])
    np.testing.assert_allclose(np.c_[x, y], ref, atol=1e-6)


def test_calibrated_points_from_an_image():
    # No distortion; sheet x = 0.05 + 0.2 z meets the wall z = 1 in the image column of x = 0.25.
    sc = CalibratedScanner(K, np.zeros(5), [1.0, 0.0, -0.2, -0.05],
                           StripeSettings(laser_colour="red", row_step=4, threshold=30))
    col = K[0, 0] * 0.25 + K[0, 2]
    img = gaussian_stripe_image(480, 640, np.full(480, col), channel=0)
    p = sc.points(img)
    assert p.shape == (120, 3)
    np.testing.assert_allclose(p[:, 0], 0.25, atol=1e-4)
    np.testing.assert_allclose(p[:, 2], 1.0, atol=1e-3)
    np.testing.assert_allclose(p[:, 1], (np.arange(0, 480, 4) - K[1, 2]) / K[1, 1], atol=1e-3)
    # OpenCV camera frame -> the seed's (x right, y forward, z up)
    np.testing.assert_allclose(OPENCV_TO_CAMERA @ [0.0, -1.0, 2.0], [0.0, 2.0, 1.0])


def test_calibrated_drops_rays_behind_or_parallel():
    sc = CalibratedScanner(K, np.zeros(5), [0.0, 0.0, 1.0, 1.0])    # z = -1: behind the camera
    assert sc.triangulate(np.array([300.0]), np.array([200.0])).shape == (0, 3)


# ---------------------------------------------------------------- design helpers

def test_boom_design_seed_numbers():
    # the equations themselves: exact solution of the 20-300 cm, 47 deg design
    a, L = boom_design(300.0, 20.0, 47.0)
    assert L == pytest.approx(63.576, abs=1e-3) and a == pytest.approx(18.635, abs=1e-3)
    cfg = CFG.model_copy(update={"boom": a / 100, "laser_angle_deg": L})
    near, far = scan_range(cfg)
    assert near == pytest.approx(0.20) and far == pytest.approx(3.00)
    # the seed's built boom: L to a printable 5 deg, a keeping the centre column at 37.5 cm
    a5, L5 = boom_design(300.0, 20.0, 47.0, angle_step_deg=5.0)
    assert L5 == 65.0 and a5 == pytest.approx(17.5, abs=0.05)
    assert a5 * np.tan(np.radians(L5)) == pytest.approx(2 * 300 * 20 / 320)


def test_mount_height_seed():
    assert mount_height(20.0, 62.2) == pytest.approx(12.0, abs=0.1)
    near, _ = scan_range(CFG)
    assert mount_height(near, CFG.qv_deg) < CFG.mount_height   # the built 13 cm is above the optimum


def test_falloff_monotone_and_matches_one_pixel_of_triangulation():
    f = falloff(CFG)
    for e in (f.dx, f.dy, f.drange):
        assert np.all(np.diff(e) > 0)
    # finite difference: one pixel at a few columns
    iu = np.array([50.0, 200.0, 400.0, 700.0])
    p0 = triangulate(iu, np.full(4, 648.0), CFG)
    p1 = triangulate(iu + 1, np.full(4, 648.0), CFG)
    g = falloff(CFG, p0[:, 1])
    np.testing.assert_allclose(np.abs(p1[:, 1] - p0[:, 1]), g.dy, rtol=0.03)
    np.testing.assert_allclose(np.abs(p1[:, 0] - p0[:, 0]), g.dx, rtol=0.03)
    # seed 6.1.2: a distance of 83 cm read as 82.95 cm is well inside one pixel's error there
    assert 0.0005 < falloff(CFG, [0.83]).dy[0]


def test_falloff_png(tmp_path):
    import matplotlib  # noqa: F401
    out = tmp_path / "falloff.png"
    falloff_png(out, CFG)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
