"""The view without a browser: coalescing, map layers from the service's bytes (bad bytes
refused cleanly), the page's WebSocket, Foxglove's WebSocket protocol decoded with the
schemas it advertises, and `zenloc record`'s MCAP read back with the mcap library."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import threading
import time

import numpy as np
import pytest

from client.session import ZenohSettings
from maps.occupancy import OccupancyConfig, occupancy_grid
from proto.errors import DataError
from proto.models import PoseEstimate2D, TraversabilityMap
from service.view.app import Recorder, ViewProcess
from service.view.config import RecordConfig, SourceConfig, ViewConfig
from service.view.foxglove_bridge import FoxgloveChannels
from service.view.layers import cloud_layer, occupancy_layer, read_ply_points, traversability_layer
from service.view.state import Cursor, ViewState, ellipse95
from tests.test_service_support import Harness, odom, scan
from tests.view_support import FoxgloveClient, message_class, wait_for


def _est(stamp, x, y=0.0, theta=0.0, frame="map", sxx=0.01, syy=0.04):
    return PoseEstimate2D(stamp=stamp, x=x, y=y, theta=theta, covariance=np.diag([sxx, syy, 0.001]),
                          frame_id=frame, source="fused" if frame == "map" else "odometry")


def test_poses_are_coalesced_per_robot_and_per_consumer():
    state = ViewState(trail=100, trail_step=0.05)
    page, bridge = Cursor(), Cursor()
    for i in range(1000):
        state.set_pose("r1", _est(1.0 + i * 0.01, 0.001 * i))
        state.set_pose("r2", _est(1.0 + i * 0.01, -0.001 * i))
    ch = state.changes(page)
    assert sorted(n for n, _ in ch.poses) == ["r1", "r2"]          # one each, the newest
    assert dict(ch.poses)["r1"].x == pytest.approx(0.999)
    assert not state.changes(page)                                 # nothing new since
    assert len(state.changes(bridge).poses) == 2                   # another consumer has its own place
    state.set_pose("r1", _est(0.5, 9.0))                           # older than the newest: ignored
    assert not state.changes(page)
    assert 15 <= len(state.trail_of("r1")) <= 21                   # 1 m of motion at 5 cm steps
    state.set_pose("r1", _est(30.0, 5.0, frame="odom"))            # another frame: the trail restarts
    assert state.trail_of("r1") == [(5.0, 0.0)]


def test_robot_count_is_bounded():
    state = ViewState(max_robots=3)
    for i in range(10):
        state.set_pose(f"r{i}", _est(1.0, 0.0))
    assert len(state.names()) == 3 and state.refused_robots == 7


def test_95_percent_ellipse():
    a, b, ang = ellipse95(np.array([[4.0, 0.0], [0.0, 1.0]]))
    assert a == pytest.approx(2 * math.sqrt(5.991), rel=1e-3) and b == pytest.approx(math.sqrt(5.991), rel=1e-3)
    assert abs(math.sin(ang)) < 1e-9
    _, _, ang = ellipse95(np.array([[1.0, 0.9], [0.9, 1.0]]))
    assert abs(abs(ang) - math.pi / 4) < 1e-9


def test_layers_from_service_bytes_and_bad_bytes_refused():
    pts = [np.column_stack([np.linspace(-2, 2, 200), np.full(200, 1.5)])]
    grid = occupancy_grid(np.zeros((1, 3)), pts, OccupancyConfig(resolution=0.05))
    layer = occupancy_layer("r1", 3, grid.to_png())
    assert layer.kind == "occupancy" and layer.revision == 3 and layer.resolution == pytest.approx(0.05)
    assert (layer.cells == 100).sum() > 50 and (layer.cells == 0).sum() > 100
    assert layer.cells.shape == (layer.height, layer.width)
    # an occupied cell (row 0 = origin, y up) lies on the wall at y = 1.5
    rows, _ = np.nonzero(layer.cells == 100)
    assert abs(layer.origin[1] + (np.median(rows) + 0.5) * layer.resolution - 1.5) < 0.1
    for bad in (b"", b"\x89PNG\r\n\x1a\n garbage", grid.to_png()[:60], b"ply\n" * 10):
        with pytest.raises(DataError):
            occupancy_layer("r1", 1, bad)
    from formats.clouds import ply_bytes

    cloud = np.random.default_rng(1).uniform(-1, 1, (500, 3))
    assert np.allclose(read_ply_points(ply_bytes(cloud)), cloud, atol=1e-6)
    for bad in (b"", b"ply\nformat ascii 1.0\nend_header\n", ply_bytes(cloud)[:-4]):
        with pytest.raises(DataError):
            read_ply_points(bad)
    top = cloud_layer("s1", 1, ply_bytes(cloud))
    assert top.points.shape == (500, 3) and top.cells.dtype == np.int16 and top.png.startswith(b"\x89PNG")
    trav = traversability_layer("t1", 2, TraversabilityMap(robot="t1", stamp=1.0, origin_x=-1.0, origin_y=-2.0,
                                                           resolution=0.1, cells=np.full((20, 30), 7, np.uint8)))
    assert (trav.width, trav.height, trav.kind) == (30, 20, "traversability")


def _drive(h: Harness, robot: str, start: int, n: int, step: float = 0.3) -> None:
    for i in range(start, start + n):
        x = step * i
        h.send(robot, odom(i, x=x))
        h.send(robot, scan(i, x=x))


def _source(h: Harness) -> SourceConfig:
    return SourceConfig(zenoh=ZenohSettings(connect=list(h.service.settings.listen)), map_min_interval=0.2,
                        status_every=0.3)


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_page_websocket_sends_map_trail_frames_and_status():
    import websockets

    with contextlib.ExitStack() as stack:
        h = Harness(stack)
        view = stack.enter_context(ViewProcess(ViewConfig(source=_source(h), port=0, foxglove_port=None)))
        _drive(h, "r1", 0, 8)
        h.idle(r1=16)
        assert wait_for(lambda: view.state.robots.get("r1") and view.state.robots["r1"].map, 10)
        keyframes = h.service.robot_status("r1").keyframes
        assert keyframes >= 3
        assert wait_for(lambda: getattr(view.state.robots["r1"].status, "keyframes", -1) == keyframes, 5)
        got: dict[str, list] = {}

        async def read():
            async with websockets.connect(view.url.replace("http", "ws") + "ws") as ws:
                deadline = time.monotonic() + 3
                while time.monotonic() < deadline and not {"map", "trail", "frame", "status"} <= set(got):
                    msg = json.loads(await asyncio.wait_for(ws.recv(), 3))
                    got.setdefault(msg["t"], []).append(msg)

        asyncio.run(read())
        assert {"hello", "map", "trail", "frame", "status"} <= set(got), list(got)
        pose = got["frame"][-1]["poses"]["r1"]
        latest = view.state.robots["r1"].pose
        assert pose[:3] == [latest.x, latest.y, latest.theta] and pose[7] == "map"
        assert got["map"][0]["kind"] == "occupancy" and got["map"][0]["width"] > 10
        assert got["status"][-1]["rows"][0]["keyframes"] == keyframes
        # the view cost the service: one map query per revision it saw at most, and a bounded number of others
        assert view.source.map_queries <= view.state.robots["r1"].revision + 1


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_foxglove_websocket_channels_decode_with_their_schemas():
    with contextlib.ExitStack() as stack:
        h = Harness(stack)
        view = stack.enter_context(ViewProcess(ViewConfig(source=_source(h), port=0, foxglove_port=0)))
        _drive(h, "r1", 0, 4)
        h.idle(r1=8)
        client = FoxgloveClient(view.foxglove_port)
        stack.callback(client.close)
        want = {"/tf", "/r1/pose", "/r1/odometry", "/r1/trajectory", "/r1/map", "/r1/loops"}
        client.pump(1.0)
        assert wait_for(lambda: (client.pump(0.2), want <= {c["topic"] for c in client.channels.values()})[1], 10)
        assert all(c["encoding"] == "protobuf" and c["schemaName"].startswith("foxglove.")
                   for c in client.channels.values())
        client.subscribe_all()
        client.pump(0.5)
        _drive(h, "r1", 4, 6)   # new keyframes: a new map revision, new poses
        h.idle(r1=20)
        assert wait_for(lambda: (client.pump(0.3), want <= set(client.messages))[1], 30), sorted(client.messages)
        latest = view.state.robots["r1"].pose
        pose = client.messages["/r1/pose"][-1]
        assert pose.frame_id == "r1/map"
        assert abs(pose.pose.position.x - latest.x) < 1e-9 and abs(pose.pose.position.y - latest.y) < 1e-9
        od = client.messages["/r1/odometry"][-1]
        assert len(od.pose_covariance) == 36 and od.pose_covariance[0] > 0 and od.pose_covariance[35] > 0
        frames = {(t.parent_frame_id, t.child_frame_id) for m in client.messages["/tf"] for t in m.transforms}
        assert {("r1/map", "r1/odom"), ("r1/odom", "r1/base_link")} <= frames
        grid = client.messages["/r1/map"][-1]
        held = view.state.robots["r1"].map
        assert grid.column_count == held.width and len(grid.data) == held.width * held.height
        assert abs(grid.cell_size.x - held.resolution) < 1e-12 and grid.fields[0].name == "occupancy"
        traj = client.messages["/r1/trajectory"][-1].poses   # sampled at the frame rate: the bursts here give few
        # a snapshot every 2 s: points of the drive (y = 0, x up to where the robot is now)
        assert len(traj) >= 2 and all(abs(q.position.y) < 0.05 and -0.05 < q.position.x < latest.x + 0.05
                                      for q in traj)
        assert client.messages["/r1/loops"][-1].entities[0].id == "loop_closures"


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_record_writes_every_channel_and_every_message(tmp_path):
    from mcap.reader import make_reader

    out = tmp_path / "run.mcap"
    with contextlib.ExitStack() as stack:
        h = Harness(stack)
        rec = Recorder(RecordConfig(source=_source(h)), out)
        with rec:
            _drive(h, "r1", 0, 10)
            _drive(h, "r2", 0, 3, step=0.0)
            h.idle(r1=20, r2=6)
            assert wait_for(lambda: all(r.map is not None for r in rec.state.robots.values())
                            and len(rec.state.robots) == 2, 10)
            time.sleep(0.3)
        counts = rec.counts
    assert {"/tf", "/r1/pose", "/r1/odometry", "/r1/trajectory", "/r1/map", "/r1/loops", "/r2/pose",
            "/r2/map"} <= set(counts)
    read: dict[str, int] = {}
    classes = {}
    with open(out, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            if channel.id not in classes:
                assert schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
                classes[channel.id] = message_class(schema.name, schema.data)
            decoded = classes[channel.id].FromString(message.data)
            read[channel.topic] = read.get(channel.topic, 0) + 1
            if channel.topic == "/r1/pose":
                last_pose = decoded
        summary = reader.get_summary()
    assert read == counts, (read, counts)
    assert {c.topic for c in summary.channels.values()} == set(counts)  # no channel without messages
    final = rec.state.robots["r1"].pose
    assert abs(last_pose.pose.position.x - final.x) < 1e-9


def test_a_3d_robot_gets_a_point_cloud_channel(tmp_path):
    """FoxgloveChannels on a state holding a sweep robot's cloud (no network): PointCloud + Grid."""
    import foxglove
    from mcap.reader import make_reader

    from formats.clouds import ply_bytes

    state = ViewState()
    cloud = np.random.default_rng(2).uniform(-3, 3, (2000, 3)).astype(np.float32)
    state.set_map(cloud_layer("s1", 1, ply_bytes(cloud)))
    state.set_pose("s1", _est(5.0, 1.0))
    ctx = foxglove.Context()
    path = tmp_path / "cloud.mcap"
    writer = foxglove.open_mcap(str(path), context=ctx)
    channels = FoxgloveChannels(ctx, state, skip_unwatched=False)
    channels.publish(state.changes(Cursor()))
    writer.close()
    assert channels.counts["/s1/cloud"] == 1 and channels.counts["/s1/map"] == 1
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=["/s1/cloud"]):
            pc = message_class(schema.name, schema.data).FromString(message.data)
            assert pc.point_stride == 12 and [fl.name for fl in pc.fields] == ["x", "y", "z"]
            assert np.allclose(np.frombuffer(pc.data, "<f4").reshape(-1, 3), cloud)


def test_maps_are_wanted_only_after_a_revision_and_when_the_robot_may_be_asked():
    state = ViewState()
    state.set_pose("a", _est(1.0, 0.0))
    state.set_pose("b", _est(1.0, 0.0))
    assert state.wanted_maps(100.0, {}) == []                     # no revision announced: no query
    state.announce("a", 3, "laser2d")
    state.announce("b", 1, "turntable")
    nxt = {"a": 50.0, "b": 90.0}
    assert state.wanted_maps(100.0, nxt) == [("a", 3, "laser2d"), ("b", 1, "turntable")]  # longest waiting first
    assert state.wanted_maps(80.0, nxt) == [("a", 3, "laser2d")]  # b may not be asked yet
    state.mark_fetched("a", 3)
    assert state.wanted_maps(100.0, nxt) == [("b", 1, "turntable")]
    state.announce("a", 2, None)                                  # an older revision changes nothing
    assert [w[0] for w in state.wanted_maps(100.0, nxt)] == ["b"]


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_record_and_view_commands(tmp_path):
    """`zenloc record --seconds` writes a file MCAP can read; `zenloc view` that cannot reach
    a service in client mode exits 5 (unavailable); bad options exit 2."""
    from mcap.reader import make_reader
    from typer.testing import CliRunner

    from client.session import free_port
    from service.cli import app

    runner = CliRunner()
    out = tmp_path / "cli.mcap"
    with contextlib.ExitStack() as stack:
        h = Harness(stack)
        _drive(h, "r1", 0, 4)
        h.idle(r1=8)
        ep = h.service.settings.listen[0]
        sender = threading.Thread(target=lambda: [(_drive(h, "r1", i, 1, step=0.1), time.sleep(0.1))
                                                  for i in range(10, 30)],
                                  daemon=True)
        sender.start()
        r = runner.invoke(app, ["record", str(out), "--connect", ep, "--seconds", "2.5", "--map-interval", "0.2"])
        sender.join(10)
    assert r.exit_code == 0, r.output
    assert "messages on" in r.output
    with open(out, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert {"/tf", "/r1/pose", "/r1/odometry"} <= topics, topics
    r = runner.invoke(app, ["view", "--mode", "client", "--connect", f"tcp/127.0.0.1:{free_port()}", "--port", "0",
                            "--no-foxglove"])
    assert r.exit_code == 5, r.output
    r = runner.invoke(app, ["view", "--rate", "2", "--port", "0"])
    assert r.exit_code == 2, r.output


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_garbage_on_the_keys_the_view_follows_is_counted_and_ignored():
    """Bytes that are no message, a valid message of the wrong type, an oversized payload: the
    view counts them by kind, and the real robot's pose still reaches the page's state."""
    from proto import keys, wire
    from proto.models import Odometry2D

    with contextlib.ExitStack() as stack:
        h = Harness(stack)
        view = stack.enter_context(ViewProcess(ViewConfig(source=_source(h), port=0, foxglove_port=None)))
        # its status query answered: its subscribers, declared before, are known to the service
        assert wait_for(lambda: view.state.connected, 10)
        wrong_type = wire.encode(Odometry2D(stamp=1.0, x=0.0, y=0.0, theta=0.0))
        garbage = {"pose": ((keys.pose("evil"), b"\x00garbage"), (keys.pose("evil"), wrong_type),
                            (keys.pose("evil"), bytes(100_000)), ("zenloc/evil/pose", b"")),
                   "tf": ((keys.tf("evil"), b"ZL\x01"),), "revision": ((keys.revision("evil"), wrong_type),)}

        def put(kinds):
            # from the service's own session: the view's peer (the harness's client is not
            # routed on to it)
            for kind in kinds:
                for key, payload in garbage[kind]:
                    h.service.session.put(key, payload)

        put(garbage)
        _drive(h, "r1", 0, 3)
        h.idle(r1=6)
        # the oversized pose at once; of the undecodable poses those a frame found (the newest
        # at least; older ones coalesced away unread are never decoded); the tf, the revision.
        # A kind not counted yet is sent again (on a loaded machine the view's subscriber may
        # reach the service's session after the first puts), so the counts are lower bounds.
        def missing() -> set:
            bad = dict(view.state.bad_by_kind)
            return (set(garbage) - set(bad)) | ({"pose"} if bad.get("pose", 0) < 2 else set())

        deadline = time.monotonic() + 30
        while missing() and time.monotonic() < deadline:
            time.sleep(1.0)
            put(missing())
        bad = dict(view.state.bad_by_kind)
        assert set(bad) == set(garbage) and bad["pose"] >= 2 and bad["tf"] >= 1 and bad["revision"] >= 1, bad
        assert wait_for(lambda: view.state.robots.get("r1") and view.state.robots["r1"].pose, 10)
        assert view.state.robots.get("evil") is None or view.state.robots["evil"].pose is None
        import urllib.request

        assert json.loads(urllib.request.urlopen(view.url + "healthz", timeout=5).read())["connected"]
