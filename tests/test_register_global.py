"""``zenloc register`` without a guess (frontends/registration3d.register_global through
frontends/cloud_registration.register_clouds): the right answer from the identity on the real bunny
pairs, and FAILED rather than a wrong answer where there is none."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from frontends.global_registration import GlobalConfig, register_global
from service.cli import app
from frontends.cloud_registration import register_clouds
from formats.clouds import write_cloud
from tests.test_registration_zlock import pose_difference, read_bunny, read_conf

runner = CliRunner()
BUNNY = ("bun000.ply", "bun045.ply", "bun090.ply")
ORDERED = [(s, t) for s in BUNNY for t in BUNNY if s != t]


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def bunny(data_dir):
    d = data_dir / "registration"
    conf = read_conf(d / "bun.conf")
    return conf, {name: read_bunny(d / name) for name in BUNNY}


def _truth(conf, source, target):
    return np.linalg.inv(conf[target]) @ conf[source]


def _random_pose(rng) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-0.2, 0.2, 3)
    return T


# --------------------------------------------------------------------------- real bunny pairs


@pytest.mark.realdata
@pytest.mark.parametrize("source,target", ORDERED)
def test_every_bunny_pair_from_the_identity(bunny, source, target):
    conf, clouds = bunny
    truth = _truth(conf, source, target)
    reg = register_clouds(clouds[source], clouds[target])
    dt, dr = pose_difference(truth, reg.transform)
    q = reg.quality
    print(f"\n{source} -> {target}: {dt * 1e3:.3f} mm {dr:.3f} deg, {reg.reason or 'ok'}, overlap "
          f"{q['overlap_source']:.2f}/{q['overlap_target']:.2f}, sharpness {q['sharpness']:.2f}, "
          f"agreement {q['agreement']}/{q['hypotheses']}, {reg.seconds:.1f} s")
    assert reg.success, reg.reason
    assert dt <= 0.002 and dr <= 0.5, (dt, dr)
    assert reg.covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(reg.covariance) > 0)


@pytest.mark.realdata
def test_a_randomly_turned_source_is_found_as_well(bunny):
    conf, clouds = bunny
    rng = np.random.default_rng(3)
    for source, target in (("bun090.ply", "bun000.ply"), ("bun000.ply", "bun045.ply")):
        turn = _random_pose(rng)
        moved = clouds[source] @ turn[:3, :3].T + turn[:3, 3]
        reg = register_clouds(moved, clouds[target])
        dt, dr = pose_difference(_truth(conf, source, target) @ np.linalg.inv(turn), reg.transform)
        assert reg.success and dt <= 0.002 and dr <= 0.5, (source, dt, dr, reg.reason)


@pytest.mark.realdata
def test_cli_bun090_onto_bun045_from_the_identity(bunny, data_dir, tmp_path):
    """The shared pair that came out 21 mm / 63 deg off (fitness 1.000) from the identity."""
    conf, _ = bunny
    d = data_dir / "registration"
    truth = _truth(conf, "bun090.ply", "bun045.ply")
    assert pose_difference(truth, np.eye(4))[1] > 40
    out = tmp_path / "reg.json"
    res = invoke("register", d / "bun090.ply", d / "bun045.ply", "--json", out)
    assert res.exit_code == 0, res.output
    reg = json.loads(out.read_text())
    assert reg["success"] is True and reg["reason"] == ""
    dt, dr = pose_difference(truth, np.array(reg["transform"]))
    assert dt <= 0.002 and dr <= 0.5, (dt, dr)
    q = reg["quality"]
    assert q["overlap_source"] > 0.4 and q["sharpness"] > 0.8 and q["agreement"] >= 2
    assert np.array(reg["covariance"]).shape == (6, 6) and "overlap" in res.output and "sharpness" in res.output


@pytest.mark.realdata
def test_bunny_against_a_sphere_is_failed_not_good(bunny, tmp_path):
    """No true overlap: a sphere of the bunny's size and point spacing. The CLI says FAILED,
    exits 4 and the JSON has no transform."""
    _, clouds = bunny
    bun = clouds["bun000.ply"]
    rng = np.random.default_rng(0)
    v = rng.normal(size=(30_000, 3))
    sphere = bun.mean(axis=0) + 0.06 * v / np.linalg.norm(v, axis=1, keepdims=True)
    write_cloud(tmp_path / "sphere.ply", sphere)
    write_cloud(tmp_path / "bunny.ply", bun)
    out = tmp_path / "reg.json"
    res = invoke("register", tmp_path / "sphere.ply", tmp_path / "bunny.ply", "--json", out)
    assert res.exit_code == 4, res.output
    assert "FAILED" in res.output
    reg = json.loads(out.read_text())
    assert reg["success"] is False and reg["reason"] and reg["transform"] is None and reg["covariance"] is None
    assert np.array(reg["candidate"]).shape == (4, 4)


@pytest.mark.realdata
def test_a_far_shifted_half_of_the_bunny_is_failed(bunny):
    """bun000's left half against its right half moved 0.5 m: they share no surface (only
    the cut), and whatever pose the search finds touches the other half loosely."""
    _, clouds = bunny
    bun = clouds["bun000.ply"]
    left = bun[:, 0] < np.median(bun[:, 0])
    reg = register_clouds(bun[left], bun[~left] + [0.5, 0.0, 0.0])
    assert not reg.success and reg.reason, reg.quality


@pytest.mark.realdata
def test_a_guess_keeps_the_local_refinement_and_its_checks(bunny):
    """--guess: surfels + GICP from it as before, then checked like the global result: bun090
    -> bun045 from the identity (GICP within 0.1 m slides 34 mm / 54 deg off) is FAILED; from
    the turntable angle it is right."""
    from tests.test_registration_zlock import turntable_guess

    conf, clouds = bunny
    s, t = clouds["bun090.ply"], clouds["bun045.ply"]
    truth = _truth(conf, "bun090.ply", "bun045.ply")
    bad = register_clouds(s, t, guess=(0.0, 0.0, 0.0))
    assert not bad.success and bad.reason
    assert pose_difference(truth, bad.transform)[0] > 0.01          # it was wrong, and said so
    good = register_clouds(s, t, guess=turntable_guess(s, t, 45.0))
    dt, dr = pose_difference(truth, good.transform)
    assert good.success and dt <= 0.002 and dr <= 0.5, (dt, dr, good.reason)
    assert "guess" in good.method


# --------------------------------------------------------------------------- synthetic


def _terrain(rng, bumps: int = 12):
    c = rng.uniform(0, 1, (bumps, 2))
    a = rng.uniform(-0.08, 0.12, bumps)
    w = rng.uniform(0.05, 0.2, bumps)

    def height(xy):
        return (a * np.exp(-((xy[:, None, :] - c[None]) ** 2).sum(-1) / w ** 2)).sum(1)

    return height


def _view(rng, height, x0: float, x1: float, n: int, scale: float = 0.3, noise: float = 3e-4) -> np.ndarray:
    xy = np.c_[rng.uniform(x0, x1, n), rng.uniform(0, 1, n)]
    p = np.c_[xy, height(xy)] * scale
    return p + rng.normal(0, noise, p.shape)


@pytest.mark.parametrize("seed", [0, 3])
def test_synthetic_terrain_with_known_truth(seed):
    """Two overlapping views (46 % shared) of a bumpy 30 cm terrain, sampled independently
    with 0.3 mm noise, the source turned and moved at random: the pose comes back."""
    rng = np.random.default_rng(seed)
    height = _terrain(rng)
    source, target = _view(rng, height, 0.0, 0.65, 25_000), _view(rng, height, 0.35, 1.0, 25_000)
    turn = _random_pose(rng)
    r = register_global(source @ turn[:3, :3].T + turn[:3, 3], target)
    dt, dr = pose_difference(np.linalg.inv(turn), r.transform)
    assert r.success, r.reason
    assert dt < 0.001 and dr < 0.1, (dt, dr)
    assert 0.35 < r.quality.overlap_source < 0.6 and r.quality.sharpness > 0.85
    assert r.agreement >= 2 and r.sigma < r.quality.spacing


def test_a_sphere_cap_on_a_sphere_is_failed():
    """A cap fits a sphere anywhere: whatever the search returns must not be called good."""
    rng = np.random.default_rng(1)
    v = rng.normal(size=(40_000, 3))
    sphere = 0.1 * v / np.linalg.norm(v, axis=1, keepdims=True)
    cap = sphere[sphere[:, 2] > 0.05] + rng.normal(0, 1e-4, (int((sphere[:, 2] > 0.05).sum()), 3))
    r = register_global(cap, sphere)
    assert not r.success and r.reason


def test_no_overlap_is_failed_with_the_reason():
    """Two terrains with nothing in common."""
    rng = np.random.default_rng(5)
    a = _view(rng, _terrain(rng), 0.0, 1.0, 20_000)
    b = _view(rng, _terrain(rng), 0.0, 1.0, 20_000)
    r = register_global(a, b)
    assert not r.success and r.reason


def test_fpfh_of_negated_normals_is_the_mirrored_histograms():
    """What lets the search try the other normal sign without recomputing features."""
    import open3d as o3d

    from frontends.global_registration import _flipped

    rng = np.random.default_rng(2)
    pts = _view(rng, _terrain(rng), 0.0, 1.0, 3000)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(15))
    param = o3d.geometry.KDTreeSearchParamHybrid(radius=0.05, max_nn=100)
    f = np.asarray(o3d.pipelines.registration.compute_fpfh_feature(pcd, param).data).T
    pcd.normals = o3d.utility.Vector3dVector(-np.asarray(pcd.normals))
    g = np.asarray(o3d.pipelines.registration.compute_fpfh_feature(pcd, param).data).T
    np.testing.assert_allclose(_flipped(f), g, atol=1e-9)
    assert np.abs(f - g).max() > 1.0


def test_register_clouds_input_checks():
    from proto.errors import BadInput

    pts = np.random.default_rng(0).normal(size=(500, 3))
    with pytest.raises(BadInput, match="too few"):
        register_clouds(pts[:5], pts)
    with pytest.raises(BadInput, match="guess"):
        register_clouds(pts, pts, guess=(1.0, 2.0))
    with pytest.raises(BadInput, match="max-distance"):
        register_clouds(pts, pts, max_distance=0.0)
    assert GlobalConfig().inlier_distance == 1.5


def test_a_refused_zlock_registration_exits_4(tmp_path):
    """--zlock keeps its own gates; a refusal (a room scan against a bare floor) is now a
    FAILED result like any other: exit 4, success false, the gate's reason."""
    from tests.test_registration_zlock import room_pair

    source = room_pair(200)[0]
    floor = np.c_[np.random.default_rng(0).uniform(-3, 3, (20_000, 2)), np.zeros(20_000)]
    write_cloud(tmp_path / "room.pcd", source)
    write_cloud(tmp_path / "floor.pcd", floor)
    out = tmp_path / "reg.json"
    res = invoke("register", tmp_path / "room.pcd", tmp_path / "floor.pcd", "--zlock", "--json", out)
    assert res.exit_code == 4, res.output
    reg = json.loads(out.read_text())
    assert reg["success"] is False and reg["rejected"] and reg["reason"] == reg["rejected"]
    assert reg["transform"] is None and np.allclose(reg["candidate"], np.eye(4))   # the guess, as before
