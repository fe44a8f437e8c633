"""frontends.spin_geometry: a spinning-laser sweep to base_link points (issue 5)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from frontends.spin_geometry import SweepPoints, from_message, rotation_matrix, rx_matrices, sweep_points
from proto import Pose3D, SpinningSweep
from tests.sim3d import SpinLaser, corridor, flat, simulate_sweep
from tests.test_proto_samples import sweep_kwargs

TILT = math.radians(20.0)
MOUNT = Pose3D(x=0.1, z=1.0, pitch=TILT)


def base_to_world(pose, points: np.ndarray) -> np.ndarray:
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    return points @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1.0]]) + [x, y, 0.0]


def test_rotation_matrix_agrees_with_pose3d_and_broadcasts():
    rng = np.random.default_rng(4)
    rpy = rng.uniform(-math.pi, math.pi, size=(20, 3))
    many = rotation_matrix(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    assert many.shape == (20, 3, 3)
    for (r, p, y), m in zip(rpy, many):
        np.testing.assert_allclose(m, Pose3D(roll=r, pitch=p, yaw=y).matrix()[:3, :3], atol=1e-14)
    assert rotation_matrix(0.1, 0.2, 0.3).shape == (3, 3)
    np.testing.assert_allclose(rx_matrices([0.4])[0][:3, :3], rotation_matrix(0.4, 0.0, 0.0), atol=1e-15)


def test_hand_computed_points():
    # line 0 at encoder 0, line 1 at encoder 90 deg; r = 2 m on beams a = 0 and (line 1) a = 90 deg
    ranges = np.zeros((2, 11), np.float32)
    ranges[0, 0] = ranges[1, 0] = ranges[1, 10] = 2.0
    msg = SpinningSweep(**sweep_kwargs(lines=2, beams=11, angle_min=0.0, angle_increment=math.pi / 20,
                                       line_angles=[0.0, math.pi / 2], ranges=ranges, mount=MOUNT))
    pts = from_message(msg)
    c, s = math.cos(TILT), math.sin(TILT)
    expect = [
        (0.1 + 2 * c, 0.0, 1.0 - 2 * s),  # a = 0 runs along the spin axis: forward, 20 deg down
        (0.1 + 2 * c, 0.0, 1.0 - 2 * s),  # whatever the encoder angle
        (0.1 + 2 * s, 0.0, 1.0 + 2 * c),  # a = 90 deg at encoder 90 deg: laser y -> spin z -> up, tipped forward
    ]
    np.testing.assert_allclose(pts.points, expect, atol=1e-12)
    assert pts.line.tolist() == [0, 1, 1] and pts.line.dtype == np.int32
    assert pts.times.tolist() == [msg.line_stamps[0], msg.line_stamps[1], msg.line_stamps[1]]
    assert (pts.beams_total, pts.beams_valid, pts.stamp) == (22, 3, msg.stamp)
    np.testing.assert_allclose(pts.ranges, 2.0)


def test_laser_offset_inside_the_rotating_frame():
    # laser 5 cm off the axis along rotating y, yawed 90 deg: beam a = 0 points along rotating y
    laser = Pose3D(y=0.05, yaw=math.pi / 2)
    out = sweep_points([[1.0]], [math.pi / 2], [5.0], 0.0, 0.1, 0.1, 30.0, np.eye(4), laser.matrix())
    # Rx(90) takes rotating y to z: the point sits 1.05 m up the base z axis
    np.testing.assert_allclose(out.points, [[0.0, 0.0, 1.05]], atol=1e-12)
    assert out.stamp == 5.0  # defaults to the last line stamp


def test_matches_the_message_formula_everywhere():
    rng = np.random.default_rng(1)
    kw = sweep_kwargs(lines=7, beams=40, mount=Pose3D(x=0.2, y=-0.1, z=0.9, roll=0.05, pitch=0.3, yaw=0.2),
                      laser=Pose3D(x=0.01, y=0.03, z=-0.02, roll=0.1, pitch=-0.05, yaw=0.02),
                      line_angles=rng.uniform(0, 2 * math.pi, 7), ranges=rng.uniform(0.5, 20, (7, 40)))
    msg = SpinningSweep(**kw)
    pts = from_message(msg)
    a = msg.beam_angles()
    expect = []
    for i in range(msg.lines):  # the formula of proto.SpinningSweep, one point at a time
        for j in range(msg.beams):
            r = float(msg.ranges[i, j])
            beam = [r * math.cos(a[j]), r * math.sin(a[j]), 0.0, 1.0]
            expect.append((msg.mount.matrix() @ rx_matrices([msg.line_angles[i]])[0] @ msg.laser.matrix() @ beam)[:3])
    np.testing.assert_allclose(pts.points, expect, atol=1e-9)


def test_points_of_a_simulated_sweep_lie_on_the_scene():
    laser = SpinLaser()
    scene, pose = flat(), (3.0, 2.5, 0.4)
    msg = simulate_sweep(scene, pose, laser=laser, seed=3)
    pts = from_message(msg)
    assert pts.points.dtype == np.float64 and pts.points.shape == (pts.beams_valid, 3)
    assert pts.beams_total == 60 * 1081 and pts.beams_valid > 0.95 * pts.beams_total  # closed room
    d = scene.distance(base_to_world(pose, pts.points))
    assert d.max() < 4 * laser.range_noise
    assert np.median(d) < laser.range_noise  # and not just barely: the noise is along the beam


def test_times_follow_line_stamps():
    msg = simulate_sweep(corridor(), (0.0, 0.0, 0.0), t0=50.0)
    pts = from_message(msg)
    assert np.array_equal(pts.times, msg.line_stamps[pts.line])
    assert (np.diff(pts.times) >= 0).all() and (np.diff(pts.line) >= 0).all()
    assert np.array_equal(np.unique(pts.line), np.arange(60))
    assert pts.stamp == msg.stamp == msg.line_stamps[-1]
    assert np.array_equal(pts.line_stamps, msg.line_stamps)


def test_max_range_drops_far_points_and_no_returns():
    msg = simulate_sweep(corridor(), (0.0, 0.0, 0.0))
    full, near = from_message(msg), from_message(msg, max_range=5.0)
    assert full.ranges.max() > 10.0  # down the corridor
    assert near.ranges.max() <= 5.0 and 0 < near.beams_valid < full.beams_valid
    assert near.beams_total == full.beams_total
    keep = full.ranges <= 5.0
    np.testing.assert_array_equal(near.points, full.points[keep])
    np.testing.assert_allclose(np.linalg.norm(full.points - msg.mount.matrix()[:3, 3], axis=1), full.ranges)
    assert full.beams_valid == int(msg.valid_mask().sum())


def test_no_returns_and_bad_shapes():
    out = sweep_points(np.zeros((3, 5)), np.zeros(3), np.arange(3.0), -0.2, 0.1, 0.1, 30.0, np.eye(4))
    assert isinstance(out, SweepPoints) and out.points.shape == (0, 3) and out.times.shape == (0,)
    assert (out.beams_total, out.beams_valid, len(out), out.valid_fraction) == (15, 0, 0, 0.0)
    with pytest.raises(ValueError, match="must be"):
        sweep_points(np.zeros((3, 5)), np.zeros(2), np.arange(3.0), -0.2, 0.1, 0.1, 30.0, np.eye(4))
    with pytest.raises(ValueError, match="must be"):
        sweep_points(np.zeros(5), np.zeros(1), np.arange(1.0), -0.2, 0.1, 0.1, 30.0, np.eye(4))
