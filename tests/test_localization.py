"""Localization on a saved map, on a real Intel segment: map it, then localize two more
passes with the odometry moved by up to 1 m / 20 deg (the full log and three passes run in
benchmarks/bench_localize.py)."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_localize  # noqa: E402

from formats.carmen import read_carmen  # noqa: E402
from evaluation.relations import load_relations, relation_error  # noqa: E402

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def mapped(tmp_path_factory, data_dir):
    log = read_carmen(data_dir / "carmen" / "intel.clf.bz2", max_seconds=200)
    path, written, poses = bench_localize.build_map(log, tmp_path_factory.mktemp("map") / "intel.zlmap")
    rel = load_relations(data_dir / "carmen" / "intel.relations")
    s = np.round(written, 6)
    rel = rel[np.isin(np.round(rel[:, 0], 6), s) & np.isin(np.round(rel[:, 1], 6), s)]
    return log, path, written, poses, rel


def test_two_perturbed_passes_match_the_mapping_run(mapped):
    log, path, written, poses, rel = mapped
    e_map = relation_error(written, poses, rel)
    pipe, passes, _ = bench_localize.localize_passes(path, log, passes=2, seed=3)
    for p in passes:
        assert np.hypot(*p["perturbation"][:2]) > 0.05 or abs(p["perturbation"][2]) > 0.02
        assert p["fixed"] > 0.99  # localized from the first keyframe on
        e = relation_error(p["written"], p["poses"], rel)
        assert e.trans.mean() <= 1.10 * e_map.trans.mean()
        assert e.rot_deg.mean() <= 1.10 * e_map.rot_deg.mean() + 0.01
        # the published covariance is honest against the real relation errors
        cc = bench_localize.covariance_check(p["written"], p["poses"], p["covs"], rel)
        assert 0.85 <= cc["inside_95"] <= 1.0 and 0.5 <= cc["nees_mean"] <= 6.0, cc
    assert len(pipe.window) <= pipe.window.config.size and pipe.window.marginalized > 0
    assert pipe.relocalizations == 2


def test_a_start_prior_that_is_wrong_is_not_believed(mapped):
    """Odometry 6 m off with a 1 m prior: the relocalizer must not place the robot inside the prior."""
    log, path, written, poses, rel = mapped
    from proto.se2 import compose
    from formats.carmen import OdomRecord
    from pipelines.localization2d import LaserLocalization
    from service.store import read_map

    pipe = LaserLocalization("x", read_map(path))
    T = np.array([6.0, -4.0, 0.3])
    n = 0
    for r in log.records:
        if isinstance(r, OdomRecord):
            pipe.add_odometry(r.stamp, compose(T, np.array([r.x, r.y, r.theta])))
        else:
            pipe.add_scan(r.stamp, bench_localize._points(r, 40.0), compose(T, np.asarray(r.odom)))
            n += 1
    # the prior failed lost_after keyframes in a row, then the whole map was searched
    assert pipe.relocalize_failures >= pipe.config.lost_after and pipe.localized
    _, traj = pipe.trajectory()
    assert np.hypot(*(traj[-1, :2] - poses[n - 1, :2])) < 0.3


def test_a_kidnapped_robot_is_found_again(mapped):
    """Carried 50 s further along the log while its odometry says it stood still: the map
    matches stop agreeing, the robot knows it is lost and finds itself on the whole map."""
    log, path, written, poses, rel = mapped
    from proto.se2 import between, compose
    from formats.carmen import OdomRecord
    from pipelines.localization2d import LaserLocalization
    from service.store import read_map

    pipe = LaserLocalization("k", read_map(path))
    t0 = log.records[0].stamp
    first = [r for r in log.records if r.stamp - t0 < 80]
    later = [r for r in log.records if r.stamp - t0 >= 130]
    # the later part's odometry continues from where the first part's ended
    last_odom = next(np.array([r.x, r.y, r.theta]) for r in reversed(first) if isinstance(r, OdomRecord))
    start_odom = next(np.array([r.x, r.y, r.theta]) for r in later if isinstance(r, OdomRecord))
    J = compose(last_odom, between(start_odom, np.zeros(3)))  # odom_later -> J o odom_later
    scan_rows = {round(w, 6): i for i, w in enumerate(written)}
    truth, est = [], []
    for part, T in ((first, np.zeros(3)), (later, J)):
        for r in part:
            if isinstance(r, OdomRecord):
                pipe.add_odometry(r.stamp, compose(T, np.array([r.x, r.y, r.theta])))
            else:
                o = pipe.add_scan(r.stamp, bench_localize._points(r, 40.0), compose(T, np.asarray(r.odom)))
                if part is later:
                    truth.append(poses[scan_rows[round(r.stamp_written, 6)]])
                    est.append(o.pose)
    assert pipe.relocalizations >= 2  # the start, and after the kidnapping
    _, traj = pipe.trajectory()
    err = np.hypot(*(traj[-len(truth):, :2] - np.asarray(truth)[:, :2]).T)
    assert np.median(err[len(err) // 2:]) < 0.05  # found again, and tracking
