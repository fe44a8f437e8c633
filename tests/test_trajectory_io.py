"""Trajectory files (TUM, KITTI): round trips, format choice, and evo reading them and
scoring a real trajectory the way we do."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from proto.se2 import between, wrap
from graph.batch import ate_rmse
from service.cli import app
from formats.trajectories import (format_of, kitti_rows, read_kitti, read_trajectory, read_tum, write_kitti,
    write_trajectory, write_tum)
from tests.intel_segment import intel_segment


def _poses(n=50, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-20, 20, (n, 2)), rng.uniform(-np.pi, np.pi, n)])


def test_tum_and_kitti_round_trip(tmp_path):
    stamps, poses = 1e9 + 0.25 * np.arange(50), _poses()
    write_tum(tmp_path / "a.tum", stamps, poses)
    write_kitti(tmp_path / "a.kitti", poses)
    st, p = read_tum(tmp_path / "a.tum")
    np.testing.assert_allclose(st, stamps, atol=1e-6)
    np.testing.assert_allclose(p[:, :2], poses[:, :2], atol=1e-9)
    np.testing.assert_allclose(wrap(p[:, 2] - poses[:, 2]), 0, atol=1e-8)
    k = read_kitti(tmp_path / "a.kitti")
    np.testing.assert_allclose(k[:, :2], poses[:, :2], rtol=1e-8)
    np.testing.assert_allclose(wrap(k[:, 2] - poses[:, 2]), 0, atol=1e-8)
    # 12 numbers a line, the 3x4 [R|t] of the z = 0 lift: R orthonormal, rotation about z
    rows = np.loadtxt(tmp_path / "a.kitti")
    assert rows.shape == (50, 12)
    R = rows.reshape(-1, 3, 4)[:, :, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-8)
    np.testing.assert_allclose(rows[:, [2, 6, 8, 9, 11]], 0, atol=1e-12)
    np.testing.assert_allclose(rows[:, 10], 1)


def test_format_from_extension_or_flag(tmp_path):
    assert format_of("x.tum") == format_of("x.txt") == format_of("x.traj") == "tum"
    assert format_of("x.KITTI") == "kitti" and format_of("x.tum", "KITTI") == "kitti"
    with pytest.raises(ValueError, match="unknown trajectory format"):
        format_of("x.tum", "csv")
    poses = _poses(5)
    assert write_trajectory(tmp_path / "t.kitti", np.arange(5.0), poses) == "kitti"
    assert np.loadtxt(tmp_path / "t.kitti").shape == (5, 12)
    st, p = read_trajectory(tmp_path / "t.kitti")
    np.testing.assert_array_equal(st, np.arange(5.0))           # no stamps in KITTI: rows numbered
    np.testing.assert_allclose(p[:, :2], poses[:, :2], rtol=1e-8)


@pytest.mark.realdata
def test_evo_reads_our_files_and_reports_our_ape_and_rpe(tmp_path, data_dir):
    from evo.core import metrics
    from evo.main_ape import ape
    from evo.main_rpe import rpe
    from evo.tools import file_interface

    pipe, _, _ = intel_segment(data_dir)
    stamps, ref = pipe.trajectory()                    # a real trajectory: Intel's first 120 s
    rng = np.random.default_rng(7)
    est = ref + np.column_stack([rng.normal(0, 0.05, (len(ref), 2)), rng.normal(0, 0.01, len(ref))])
    est[:, :2] += 0.02 * np.arange(len(ref))[:, None] / len(ref)   # and a slow drift
    write_tum(tmp_path / "ref.tum", stamps, ref)
    write_tum(tmp_path / "est.tum", stamps, est)
    write_kitti(tmp_path / "est.kitti", est)

    t_ref = file_interface.read_tum_trajectory_file(tmp_path / "ref.tum")
    t_est = file_interface.read_tum_trajectory_file(tmp_path / "est.tum")
    k_est = file_interface.read_kitti_poses_file(tmp_path / "est.kitti")
    assert t_ref.num_poses == t_est.num_poses == k_est.num_poses == len(ref)
    np.testing.assert_allclose(t_ref.timestamps, stamps, atol=1e-6)
    np.testing.assert_allclose(t_est.positions_xyz[:, :2], est[:, :2], atol=1e-8)
    np.testing.assert_allclose(k_est.positions_xyz, t_est.positions_xyz, atol=1e-8)
    np.testing.assert_allclose(np.array(k_est.poses_se3), np.array(t_est.poses_se3), atol=1e-8)
    # (no sync.associate_trajectories: the log has four scans under one stamp; rows match as written)

    d = est[:, :2] - ref[:, :2]
    ours_raw = float(np.sqrt(np.mean(np.sum(d * d, 1))))
    r = ape(t_ref, t_est, metrics.PoseRelation.translation_part)
    assert r.stats["rmse"] == pytest.approx(ours_raw, rel=1e-6)
    r = ape(t_ref, k_est, metrics.PoseRelation.translation_part, align=True)        # KITTI against TUM
    assert r.stats["rmse"] == pytest.approx(ate_rmse(ref[:, :2], est[:, :2]), rel=1e-5)
    assert r.stats["rmse"] < ours_raw
    r = ape(t_ref, t_est, metrics.PoseRelation.rotation_angle_deg)
    assert r.stats["mean"] == pytest.approx(np.degrees(np.abs(wrap(est[:, 2] - ref[:, 2]))).mean(), rel=1e-5)

    # RPE between consecutive poses: the translation of (ref_i^-1 ref_i+1)^-1 (est_i^-1 est_i+1)
    e = between(between(ref[:-1], ref[1:]), between(est[:-1], est[1:]))
    r = rpe(t_ref, t_est, metrics.PoseRelation.translation_part, delta=1, delta_unit=metrics.Unit.frames)
    assert r.stats["rmse"] == pytest.approx(float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, 1)))), rel=1e-5)


def test_trajectory_out_picks_the_format(tmp_path):
    from tests.test_cli_commands import write_carmen

    runner = CliRunner()
    log = tmp_path / "corridor.clf"
    write_carmen(log, scans=12)
    res = runner.invoke(app, ["run", str(log), "--trajectory-out", str(tmp_path / "t.kitti"), "--no-progress"])
    assert res.exit_code == 0, res.output
    rows = np.loadtxt(tmp_path / "t.kitti")
    assert rows.shape == (12, 12)
    np.testing.assert_allclose(rows, kitti_rows(read_kitti(tmp_path / "t.kitti")), atol=1e-8)
    assert rows[-1, 3] - rows[0, 3] > 0.4                # it drove 0.55 m along x
    # --format overrides the extension; a bad one is a usage error before any work
    bad = runner.invoke(app, ["run", str(log), "--trajectory-out", str(tmp_path / "t.tum"), "--format", "csv"])
    assert bad.exit_code == 2 and "unknown trajectory format" in bad.output
    orphan = runner.invoke(app, ["run", str(log), "--format", "kitti"])
    assert orphan.exit_code == 2 and "--trajectory-out" in orphan.output
