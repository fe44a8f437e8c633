"""PLY / PCD clouds (formats/clouds.py) and ``zenloc register`` on the real bunny scans and a
synthetic room pair."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from service.cli import app
from formats.clouds import load_cloud, read_cloud, write_cloud
from proto.errors import BadInput, DataError
from formats.rosbag import write_cloud_bag
from tests.test_registration_zlock import errors, pose_difference, read_conf, room_pair

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_clouds_round_trip(tmp_path, suffix):
    pts = np.random.default_rng(1).normal(size=(500, 3)) * [3.0, 2.0, 0.5]
    back = read_cloud(write_cloud(tmp_path / f"c{suffix}", pts))
    assert back.dtype == np.float64 and back.shape == (500, 3)
    np.testing.assert_allclose(back, pts, rtol=0, atol=1e-6)  # open3d may store float32


def test_unreadable_clouds_are_data_errors(tmp_path):
    with pytest.raises(DataError, match="not found"):
        read_cloud(tmp_path / "missing.ply")
    junk = tmp_path / "junk.pcd"
    junk.write_text("this is no point cloud\n")
    with pytest.raises(DataError, match="cannot read point cloud"):
        read_cloud(junk)
    (tmp_path / "c.xyz").write_text("1 2 3\n2 3 4\n")
    np.testing.assert_allclose(read_cloud(tmp_path / "c.xyz"), [[1, 2, 3], [2, 3, 4]])   # x y z per line
    (tmp_path / "c.las").write_text("1 2 3\n")
    with pytest.raises(DataError, match=r"\.ply, \.pcd"):
        read_cloud(tmp_path / "c.las")
    with pytest.raises(DataError, match=r"\.ply, \.pcd\)"):
        write_cloud(tmp_path / "c.xyz", np.zeros((4, 3)))
    with pytest.raises(BadInput, match=r"\(N, 3\)"):
        write_cloud(tmp_path / "bad.ply", np.zeros((4, 2)))
    res = invoke("register", junk, tmp_path / "missing.ply")
    assert res.exit_code == 6 and "cannot read point cloud" in res.output


@pytest.mark.realdata
def test_register_bunny_045_onto_000_agrees_with_bun_conf(data_dir, tmp_path):
    d = data_dir / "registration"
    conf = read_conf(d / "bun.conf")
    truth = np.linalg.inv(conf["bun000.ply"]) @ conf["bun045.ply"]
    assert pose_difference(truth, np.eye(4))[1] > 30  # the start (identity) is 34 deg off
    out = tmp_path / "reg.json"
    res = invoke("register", d / "bun045.ply", d / "bun000.ply", "--max-distance", 0.01, "--json", out)
    assert res.exit_code == 0, res.output
    reg = json.loads(out.read_text())
    dt, dr = pose_difference(truth, np.array(reg["transform"]))
    print(f"\nbun045 -> bun000: {dt * 1e3:.3f} mm, {dr:.4f} deg, fitness {reg['fitness']:.3f}, {reg['seconds']:.2f} s")
    assert dt <= 0.002 and dr <= 0.5  # tests/test_registration_zlock.py's bunny tolerances
    cov = np.array(reg["covariance"])
    assert cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(cov) > 0) and reg["axes"][3:] == ["x", "y", "z"]
    assert reg["fitness"] > 0.5 and "covariance" in res.output


def test_register_zlock_on_a_room_pair_through_a_bag(tmp_path):
    source, target, truth, guess = room_pair(200)
    write_cloud(tmp_path / "source.pcd", source)
    write_cloud_bag(tmp_path / "target", [(1.0, "scanner", target)], topic="/cloud")
    np.testing.assert_allclose(load_cloud(f"{tmp_path / 'target'}:/cloud"), target, atol=1e-6)  # float32
    out = tmp_path / "reg.json"
    res = invoke("register", tmp_path / "source.pcd", f"{tmp_path / 'target'}:/cloud", "--zlock",
                 "--guess", ",".join(f"{v:.6f}" for v in guess), "--json", out)
    assert res.exit_code == 0, res.output
    reg = json.loads(out.read_text())
    T = np.array(reg["transform"])
    est = np.array([T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])
    pos, head = errors(est, truth)
    assert reg["rejected"] == "" and np.array(reg["covariance"]).shape == (3, 3)
    assert errors(guess, truth)[0] > 0.03 and pos < 0.01 and head < 0.2, (pos, head)
    assert invoke("register", tmp_path / "source.pcd", tmp_path / "source.pcd", "--guess", "1,2").exit_code == 2


@pytest.mark.realdata
def test_a_3dtk_scan_reads_as_a_cloud_in_metres(data_dir):
    from formats.uos import read_uos_points

    path = data_dir / "nodding3d" / "scan000.3d"
    pts = read_cloud(path)
    np.testing.assert_array_equal(pts, read_uos_points(path))
    assert pts.shape == (81360, 3) and 1.0 < np.ptp(pts[:, 0]) < 100.0     # metres, not centimetres
    np.testing.assert_array_equal(load_cloud(str(path)), pts)
