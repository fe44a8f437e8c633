"""The spinning-laser frontend and pipeline on the ray-cast simulator (tests/sim3d.py)."""

import numpy as np
import pytest

from proto.se2 import between, wrap
from frontends.spin_geometry import from_message
from frontends.sweep3d import SweepFrontend
from proto.models import Odometry2D
from pipelines.sweeps import SweepMapping
from tests.sim3d import corridor, flat, open_field, simulate_drive, simulate_sweep


def run_frontend(drive):
    fe = SweepFrontend()
    out = []
    for i, msg in enumerate(drive.sweeps):
        r = fe.process(from_message(msg, max_range=fe.config.max_range), drive.odom_at)
        out.append(r)
    return out


def errors(drive, results):
    e = []
    for i, r in enumerate(results[1:], start=1):
        d = r.factor.delta - between(drive.sweep_truth[i - 1], drive.sweep_truth[i])
        d[2] = wrap(d[2])
        e.append(d)
    return np.array(e)


@pytest.fixture(scope="module")
def room_drive():
    # out of room A's corner, a turn towards the door and on: turns are what bend sweeps
    scene = flat(0)
    return simulate_drive(scene, np.array([(1.2, 1.2), (3.5, 1.2), (3.5, 2.5), (4.6, 2.5)]), seed=2)


@pytest.fixture(scope="module")
def room_results(room_drive):
    return run_frontend(room_drive)


def test_sweep_to_sweep_error_beats_odometry_by_far(room_drive, room_results):
    e = errors(room_drive, room_results)
    assert len(e) >= 10
    trans, rot = np.hypot(e[:, 0], e[:, 1]), np.degrees(np.abs(e[:, 2]))
    assert np.median(trans) < 0.01 and np.median(rot) < 0.2
    assert rot.max() < 1.0                          # odometry is 3-4 deg off on every turning sweep
    o = [wrap(between(room_drive.odom_at(a.stamp), room_drive.odom_at(b.stamp))[2]
              - between(room_drive.sweep_truth[i], room_drive.sweep_truth[i + 1])[2])
         for i, (a, b) in enumerate(zip(room_drive.sweeps[:-1], room_drive.sweeps[1:]))]
    assert np.degrees(np.max(np.abs(o))) > 3.0


def test_deskewed_sweeps_lie_on_the_true_surfaces(room_drive, room_results):
    med = []
    for r, T in zip(room_results, room_drive.sweep_truth):
        c, s = np.cos(T[2]), np.sin(T[2])
        world = r.deskewed @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + [T[0], T[1], 0]
        med.append(np.median(room_drive.scene.distance(world)))
    assert np.median(med) < 0.01 and max(med) < 0.03


def test_covariance_matches_the_spread_of_the_errors(room_drive, room_results):
    e = errors(room_drive, room_results)
    nees = np.array([x @ np.linalg.solve(r.factor.covariance, x) for x, r in zip(e, room_results[1:])])
    assert 0.3 < nees.mean() < 6.0                  # 3 for an honest covariance
    assert np.mean(nees < 7.815) > 0.8


def test_corridor_sweeps_are_flagged_degenerate_along_the_corridor():
    scene = corridor()
    drive = simulate_drive(scene, np.array([(-6.0, 0.0), (2.0, 0.0)]), seed=3)
    results = run_frontend(drive)[1:]
    flagged = [r for r in results if "degenerate" in r.flags]
    assert len(flagged) >= 0.8 * len(results)
    for r in flagged:
        var = np.diag(r.factor.covariance)
        assert var[0] > 10 * var[1]                  # x runs along the corridor
    e = errors(drive, [None] + results)
    assert np.median(np.abs(e[:, 1])) < 0.01         # across it the walls hold


def test_mostly_empty_sweep_is_flagged_sparse():
    msg = simulate_sweep(open_field(), (0.0, 0.0, 0.0))
    sp = from_message(msg)
    assert sp.valid_fraction < 0.5
    fe = SweepFrontend()
    r = fe.process(sp, lambda t: np.zeros(3))
    assert "sparse" in r.flags


def test_pipeline_keeps_the_trajectory_consistent(room_drive):
    pipe = SweepMapping("sim")
    msgs = [Odometry2D(stamp=float(t), x=float(p[0]), y=float(p[1]), theta=float(p[2]))
            for t, p in zip(room_drive.odom_stamps, room_drive.odom_poses)] + list(room_drive.sweeps)
    msgs.sort(key=lambda m: (m.stamp, not isinstance(m, Odometry2D)))
    for m in msgs:
        if isinstance(m, Odometry2D):
            pipe.add_odometry(m.stamp, (m.x, m.y, m.theta))
        else:
            out = pipe.add_sweep(m.stamp, from_message(m))
            assert out.keyframe is not None and np.isfinite(out.covariance).all()
    stamps, poses = pipe.trajectory()
    assert len(stamps) == len(room_drive.sweeps)
    truth = room_drive.truth_at(stamps)
    err = np.hypot(*(poses[:, :2] - truth[:, :2]).T)
    odo = np.hypot(*(room_drive.odom_at(stamps)[:, :2] - truth[:, :2]).T)
    assert np.sqrt(np.mean(err ** 2)) < 0.03 and err.max() < 0.2 * odo.max()
    # the published pose follows odometry between sweeps, with a covariance
    now = pipe.fused_pose()
    stamp, pose, cov = now.stamp, now.pose, now.covariance
    assert np.hypot(*(pose[:2] - room_drive.truth_at(stamp)[:2])) < 0.05 and np.all(np.linalg.eigvalsh(cov) > 0)
