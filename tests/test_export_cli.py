"""The map in other tools' formats: `zenloc map export` of a real Intel map (g2o, TUM, KITTI,
occupancy PNG), `zenloc plot`, and the service answering map?format=png (2D lasers) and
map?format=ply (sweeps, turntable scans)."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from formats.g2o import read_g2o
from proto.posegraph import yaw
from service.cli import app
from formats.trajectories import read_kitti, read_tum
from tests.intel_segment import intel_segment, write_segment_map

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.mark.realdata
def test_map_export_of_a_real_map(tmp_path, data_dir):
    from pipelines.records import map_occupancy, map_trajectory

    _, m, _ = intel_segment(data_dir)
    path = write_segment_map(data_dir, tmp_path / "intel.zlmap")
    out = {k: tmp_path / f"intel.{k}" for k in ("png", "g2o", "tum", "kitti")}
    res = invoke("map", "export", path, "--png", out["png"], "--g2o", out["g2o"], "--tum", out["tum"],
                 "--kitti", out["kitti"], "--no-progress")
    assert res.exit_code == 0, res.output
    # the graph: every keyframe at its estimate, every factor with information = covariance^-1
    g = read_g2o(out["g2o"])
    assert g.num_poses == len(m.keyframes) and g.num_edges == len(m.factors) - len(m.removed)
    np.testing.assert_allclose(np.column_stack([g.translations, yaw(g.rotations)]), m.poses(), atol=1e-9)
    f = m.factors[0]
    assert (g.ids[g.i[0]], g.ids[g.j[0]]) == (f.from_key, f.to_key)
    np.testing.assert_allclose(g.information[0] @ f.covariance, np.eye(3), atol=1e-6)
    assert (~g.odometry).sum() > 0                       # loop / Lu-Milios factors are in there too
    # the trajectory: one pose per scan, the same in TUM and KITTI
    stamps, poses = map_trajectory(m)
    st, tum = read_tum(out["tum"])
    assert len(st) == len(m.scans) and np.all(np.diff(st) >= 0)
    np.testing.assert_allclose(tum[:, :2], poses[:, :2], atol=1e-8)
    np.testing.assert_allclose(read_kitti(out["kitti"])[:, :2], poses[:, :2], rtol=1e-8, atol=1e-8)
    # the PNG: what graph/occupancy makes of the map; map_server's YAML beside it
    assert out["png"].read_bytes() == map_occupancy(m).to_png()
    assert "resolution: 0.05" in (tmp_path / "intel.yaml").read_text()
    # the plot of the exported trajectory over the exported map
    res = invoke("plot", out["tum"], "--map", out["png"], "--reference", out["kitti"], "--out",
                 tmp_path / "p.png", "--size", "6", "--dpi", "100")
    assert res.exit_code == 0, res.output
    from PIL import Image

    with Image.open(tmp_path / "p.png") as im:
        assert im.size == (600, 600)


def test_plot_draws_the_trajectory_where_it_is(tmp_path):
    from PIL import Image

    from maps.occupancy import occupancy_grid
    from evaluation.plot import TRAJECTORY_RGB, map_image_of_grid, plot_png
    from tests.test_occupancy import _room_scan

    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.3]])
    grid = occupancy_grid(poses, [_room_scan(p[:2], p[2]) for p in poses])
    x = np.linspace(-3.0, 3.0, 200)
    traj = np.column_stack([x, 1.2 + 0.25 * x + 0.3 * np.sin(2 * x), np.zeros_like(x)])   # no symmetry
    px = plot_png(tmp_path / "p.png", traj, map_image=map_image_of_grid(grid), size=(5, 4), dpi=120)
    with Image.open(tmp_path / "p.png") as im:
        assert im.size == (600, 480)
        rgb = np.asarray(im.convert("RGB")).astype(int)
    at = rgb[np.clip(px[:, 1].round().astype(int), 0, 479), np.clip(px[:, 0].round().astype(int), 0, 599)]
    near = np.abs(at - np.array(TRAJECTORY_RGB)).max(1) < 60
    assert np.mean(near) > 0.9                              # the line is where its poses are
    # and the map is underneath: free (white) and unknown (grey) pixels inside the axes
    inside = rgb[60:420, 80:560].reshape(-1, 3)
    assert np.mean((inside == 254).all(1) | (inside == 255).all(1)) > 0.2
    assert np.mean((inside == 205).all(1)) > 0.02
    # the CLI refuses a PNG without a georeference
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(tmp_path / "plain.png")
    (tmp_path / "t.tum").write_text("1 0 0 0 0 0 0 1\n2 1 0 0 0 0 0 1\n")
    res = invoke("plot", tmp_path / "t.tum", "--map", tmp_path / "plain.png", "--out", tmp_path / "o.png")
    assert res.exit_code == 6 and "georeference" in res.output


def test_map_export_needs_an_output_and_a_map(tmp_path):
    assert invoke("map", "export", tmp_path / "x.zlmap").exit_code == 2
    assert invoke("map", "export", tmp_path / "x.zlmap", "--png", tmp_path / "x.png").exit_code == 6


@pytest.mark.integration
def test_service_answers_png_for_a_2d_robot(tmp_path):
    from PIL import Image

    from proto import keys, wire
    from proto.models import ErrorReply
    from pipelines.records import map_occupancy
    from service.server import ZenlocService
    from client.session import loopback_pair, open_session
    from service.store import read_map
    from tests.test_service_support import odom, scan, wait_until

    service_settings, robot_settings = loopback_pair()
    with ZenlocService(service_settings) as service, open_session(robot_settings) as session:
        for i in range(12):
            session.put(keys.odom("room"), wire.encode(odom(i, x=0.15 * i)))
            session.put(keys.scan("room", "laser"), wire.encode(scan(i, x=0.15 * i)))
        assert wait_until(lambda: "room" in service.robots and service.robot_status("room").scans_processed == 12,
                          timeout=30)

        def get(fmt):
            return [r for r in session.get(keys.map("room") + f"?format={fmt}", timeout=20)]

        png = [r.ok.payload.to_bytes() for r in get("png") if r.ok is not None]
        file_ = [r.ok.payload.to_bytes() for r in get("file") if r.ok is not None]
        ply = get("ply")
    assert png and file_
    (tmp_path / "room.zlmap").write_bytes(file_[0])
    m = read_map(tmp_path / "room.zlmap")
    grid = map_occupancy(m)
    with Image.open(io.BytesIO(png[0])) as im:
        grey = np.asarray(im.convert("L"))
    np.testing.assert_array_equal(grey, grid.to_grey())
    assert (grey == 0).sum() > 200 and (grey == 254).sum() > 5000      # the room's walls, its floor
    assert len(ply) == 1 and ply[0].ok is None
    err = wire.decode(ply[0].err.payload.to_bytes(), expected=ErrorReply)
    assert "2D laser" in err.message


def test_ply_of_sweeps_and_turntable_scans(tmp_path):
    from proto.models import parse_map_query
    from formats.clouds import read_cloud
    from proto.errors import BadInput, NotReady
    from service.workers import PipelineSettings, RobotHost
    from tests.render_tri import Camera, render_stripes, room_scene, turntable_frame
    from tests.sim3d import flat, simulate_sweep

    assert parse_map_query("format=ply").format == "ply"
    # a spinning laser: two sweeps, the second 0.3 m on
    sweeps = RobotHost("spin", PipelineSettings())
    with pytest.raises(NotReady, match="no scan yet"):       # no sweep yet: no pipeline, no map
        sweeps.map_reply("ply")
    scene = flat(0)
    for i, x in enumerate((1.2, 1.5)):
        t0 = 1000.0 + 5 * i
        sweeps.add_odometry(t0 - 0.5, x, 1.2, 0.0)
        msg = simulate_sweep(scene, (x, 1.2, 0.0), seed=i, t0=t0, seq=i)
        sweeps.add_odometry(msg.stamp + 0.01, x, 1.2, 0.0)
        sweeps.add(msg)
    (tmp_path / "spin.ply").write_bytes(sweeps.map_reply("ply"))
    pts = read_cloud(tmp_path / "spin.ply")
    world = sweeps.pipeline.world_points()
    assert len(pts) == len(world) > 1000
    np.testing.assert_allclose(pts, world.astype(np.float32), atol=1e-6)
    assert np.ptp(pts[:, 2]) > 1.0                            # a 3D cloud: floor to ceiling
    with pytest.raises(BadInput, match="ply"):
        sweeps.map_reply("png")
    # a turntable scanner: one 360-deg scan of 45 frames
    tt = RobotHost("p88", PipelineSettings())
    cam, room = Camera(), room_scene()
    t = 100.0
    for k in range(45):
        theta = 2 * math.pi * k / 45
        stripes, _ = render_stripes(room, (-0.5, -0.5, 0.0), theta, cam, jitter=0.1, seed=k)
        tt.add_odometry(t, -0.5, -0.5, 0.0)
        t += 0.02
        if k == 0:
            with pytest.raises(NotReady):
                tt.map_reply("ply")
        tt.add(turntable_frame(stripes, theta, cam, stamp=t, seq=k, scan_id=0, step=k, steps=45))
        if k == 0:
            with pytest.raises(NotReady):                     # a turntable robot without a whole scan
                tt.map_reply("ply")
    (tmp_path / "tt.ply").write_bytes(tt.map_reply("ply"))
    pts = read_cloud(tmp_path / "tt.ply")
    np.testing.assert_allclose(pts, tt.pipeline.world_points().astype(np.float32), atol=1e-6)
    assert len(pts) > 500
    assert tt.map_reply("png")[:8] == b"\x89PNG\r\n\x1a\n"     # the traversability PNG, as before
