"""Continuous-time sweep matching on synthetic sweeps with exact ground truth.

Points are sampled on box faces and each is given to a random scanline, then seen from
the true pose at that line's time: every line is rigid, the sweep as a whole is bent by
the motion, and odometry that over-estimates rotation bends it wrongly (the seed's case).
(The ray-cast simulator, tests/sim3d.py, drives the end-to-end tests.)
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from frontends.ct_match import CTMatchConfig, TimedCloud, match_sweeps, matrix_to_se2, se2_to_matrix, transform_lines
from proto.se2 import between

ROOM = np.array([[-3, -2.5, -0.1, 3, 2.5, 0], [-3, -2.5, 2.6, 3, 2.5, 2.7], [-3.1, -2.5, 0, -3, 2.5, 2.6],
                 [3, -2.5, 0, 3.1, 2.5, 2.6], [-3, -2.6, 0, 3, -2.5, 2.6], [-3, 2.5, 0, 3, 2.6, 2.6],
                 [1, 1, 0, 2, 1.8, 0.75], [-2.5, -2.5, 0, -1.9, -1.3, 1.9]], float)
# a corridor: floor, ceiling, two long walls and nothing along x
CORRIDOR = np.array([[-20, -1, -0.1, 20, 1, 0], [-20, -1, 2.6, 20, 1, 2.7], [-20, -1.1, 0, 20, -1, 2.6],
                     [-20, 1, 0, 20, 1.1, 2.6]], float)


def surface_points(boxes, n, rng, inside):
    """n points on the box faces (area-weighted), kept where ``inside`` says they are visible."""
    faces = []
    for b in boxes:
        lo, hi = b[:3], b[3:]
        for ax in range(3):
            o = [i for i in range(3) if i != ax]
            for side in (lo[ax], hi[ax]):
                faces.append((ax, side, lo, hi, o, (hi[o[0]] - lo[o[0]]) * (hi[o[1]] - lo[o[1]])))
    area = np.array([f[5] for f in faces])
    counts = rng.multinomial(n, area / area.sum())
    out = []
    for (ax, side, lo, hi, o, _), c in zip(faces, counts):
        p = np.empty((c, 3))
        p[:, ax] = side
        for i in o:
            p[:, i] = rng.uniform(lo[i], hi[i], c)
        out.append(p)
    p = np.concatenate(out)
    return p[inside(p)]


def room_inside(p):
    e = 1e-4
    return (np.abs(p[:, 0]) <= 3 + e) & (np.abs(p[:, 1]) <= 2.5 + e) & (p[:, 2] >= -e) & (p[:, 2] <= 2.6 + e)


def corridor_inside(p):
    e = 1e-4
    return (np.abs(p[:, 1]) <= 1 + e) & (p[:, 2] >= -e) & (p[:, 2] <= 2.6 + e) & (np.abs(p[:, 0]) < 12)


def arc(t, v=0.3, w=0.6, scale=1.0):
    """(x, y, theta) on a circular arc; ``scale`` over-states the turn rate (odometry's error)."""
    th = w * scale * t
    ws = w * scale
    return np.stack([-1 + v / ws * np.sin(th), -0.5 + v / ws * (1 - np.cos(th)), th], -1)


def sweep(boxes, inside, truth, t0, rng, n=60000, lines=60, period=1.4, noise=0.01):
    stamps = t0 + np.arange(1, lines + 1) * period / lines
    p = surface_points(boxes, n, rng, inside)
    line = rng.integers(0, lines, p.shape[0])
    Tinv = np.linalg.inv(se2_to_matrix(truth(stamps)))[line]
    pb = np.einsum("nij,nj->ni", Tinv[:, :3, :3], p) + Tinv[:, :3, 3] + rng.normal(0, noise, p.shape)
    order = np.argsort(line, kind="stable")
    return TimedCloud(pb[order], line[order], stamps)


def box_distance(boxes, p):
    d = np.full(p.shape[0], np.inf)
    for b in boxes:
        lo, hi = b[:3], b[3:]
        out = np.linalg.norm(np.maximum(np.maximum(lo - p, p - hi), 0), axis=1)
        inner = np.min(np.minimum(p - lo, hi - p), axis=1)
        d = np.minimum(d, np.where(out > 0, out, np.abs(inner)))
    return d


def _pair(seed=1, truth=arc, odom=lambda t: arc(t, scale=1.08), boxes=ROOM, inside=room_inside):
    rng = np.random.default_rng(seed)
    a, b = sweep(boxes, inside, truth, 0.0, rng), sweep(boxes, inside, truth, 1.4, rng)
    return a, b, se2_to_matrix(odom(a.line_stamps)), se2_to_matrix(odom(b.line_stamps))


def test_recovers_the_relative_pose_under_rotation_overestimating_odometry():
    a, b, la, lb = _pair()
    r = match_sweeps(a, la, b, lb)
    truth = between(arc(a.stamp), arc(b.stamp))
    odom = between(arc(a.stamp, scale=1.08), arc(b.stamp, scale=1.08))
    err = r.relative_se2 - truth
    assert np.degrees(abs(odom[2] - truth[2])) > 3.0          # the odometry is really off
    assert np.hypot(*err[:2]) < 0.01 and np.degrees(abs(err[2])) < 0.3
    assert not r.degenerate and r.pairs > 100
    # the covariance is of the size of the error, not wildly off either way
    sig = np.sqrt(np.diag(r.covariance))
    assert (sig > 1e-4).all() and (np.abs(err) < 6 * sig + 2e-3).all()


def test_deskews_the_second_sweep():
    a, b, la, lb = _pair(seed=3)
    r = match_sweeps(a, la, b, lb)
    # B's points in the world, by the matched poses anchored at the true pose of A's end
    def world(lines, A_est):
        pts, _ = transform_lines(b, lines)
        M = se2_to_matrix(arc(a.stamp)) @ np.linalg.inv(A_est)
        return pts @ M[:3, :3].T + M[:3, 3]
    corrected = box_distance(ROOM, world(r.b_lines, r.a_lines[-1]))
    raw = box_distance(ROOM, world(lb, la[-1]))
    assert np.percentile(corrected, 90) < 0.6 * np.percentile(raw, 90)
    assert np.median(corrected) < 0.012          # range noise is 1 cm


def test_static_sweeps_stay_put():
    still = lambda t: np.zeros(np.shape(t) + (3,))   # noqa: E731
    a, b, la, lb = _pair(seed=4, truth=still, odom=still)
    r = match_sweeps(a, la, b, lb)
    assert np.hypot(*r.relative_se2[:2]) < 0.005 and np.degrees(abs(r.relative_se2[2])) < 0.1


def test_corridor_is_flagged_degenerate_along_its_axis():
    line = lambda t: np.stack([0.3 * np.asarray(t), 0 * np.asarray(t), 0 * np.asarray(t)], -1)   # noqa: E731
    a, b, la, lb = _pair(seed=5, truth=line, odom=lambda t: line(t) * 0.97, boxes=CORRIDOR, inside=corridor_inside)
    r = match_sweeps(a, la, b, lb)
    assert r.degenerate
    along = r.degenerate_directions[:, 0]
    assert np.max(np.abs(along)) > 0.9                      # the degenerate direction is x
    var = np.diag(r.covariance)
    assert var[0] > 20 * var[1]                             # along the axis >> across
    assert abs(r.relative_se2[1]) < 0.01 and np.degrees(abs(r.relative_se2[2])) < 0.3   # the rest is found


def test_a_floor_alone_fixes_nothing_of_the_ground_pose():
    rng = np.random.default_rng(6)
    floor = np.c_[rng.uniform(-5, 5, (40000, 2)), rng.normal(0, 0.01, 40000)]
    c = TimedCloud(floor, np.zeros(len(floor), np.int64), np.array([0.0]))
    # ten seconds apart: odometry alone leaves centimetres and degrees open, and the floor closes none
    d = TimedCloud(floor[::-1] + [0.05, 0, 0], np.zeros(len(floor), np.int64), np.array([10.0]))
    r = match_sweeps(c, np.eye(4)[None], d, np.eye(4)[None], CTMatchConfig(samples_per_sweep=1))
    assert r.degenerate and len(r.degenerate_directions) == 3


def test_nothing_to_match_is_reported_not_guessed():
    c = TimedCloud(np.zeros((0, 3)), np.zeros(0, np.int64), np.array([0.0]))
    r = match_sweeps(c, np.eye(4)[None], c, np.eye(4)[None], CTMatchConfig(samples_per_sweep=1))
    assert r.pairs == 0 and r.degenerate and np.allclose(r.relative, np.eye(4))


def test_six_dof_rigid_registration():
    rng = np.random.default_rng(7)
    pts = surface_points(ROOM, 60000, rng, room_inside)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [1.0, -1.5, 4.0], degrees=True).as_matrix()
    T[:3, 3] = [0.15, -0.1, 0.05]
    b = np.linalg.inv(T)
    moved = pts @ b[:3, :3].T + b[:3, 3] + rng.normal(0, 0.01, pts.shape)
    ca = TimedCloud(pts + rng.normal(0, 0.01, pts.shape), np.zeros(len(pts), np.int64), np.array([0.0]))
    cb = TimedCloud(moved, np.zeros(len(pts), np.int64), np.array([1.0]))
    cfg = CTMatchConfig(ground=False, samples_per_sweep=1)
    r = match_sweeps(ca, np.eye(4)[None], cb, np.eye(4)[None], cfg)
    d = np.linalg.inv(T) @ r.relative
    assert np.linalg.norm(d[:3, 3]) < 0.01
    assert np.degrees(np.linalg.norm(Rotation.from_matrix(d[:3, :3]).as_rotvec())) < 0.2
    assert r.covariance.shape == (6, 6)


def test_se2_matrix_round_trip():
    p = np.array([[1.0, -2.0, 0.3], [0.0, 0.5, -3.0]])
    assert np.allclose(matrix_to_se2(se2_to_matrix(p)), p)
    with pytest.raises(Exception):
        CTMatchConfig(samples_per_sweep=0)
