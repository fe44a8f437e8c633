"""ROS 1 / ROS 2 bags (service/rosbag.py): the Intel log written as bags replays as the log
does, PointCloud2 decoding, odometry from tf, mount checks, topic choice and bad bags."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from typer.testing import CliRunner

from formats.carmen import CarmenLog, ScanRecord, read_carmen
from service.cli import app
from proto.errors import BadInput, DataError
from evaluation.relations import read_tum
from service.replay import _odometry, _scan, replay_carmen
from client.robot import query_trajectory
from formats.rosbag import (_Writer, cloud_points, read_bag, read_bag_clouds, write_cloud_bag,
    write_ros1_bag, write_ros2_bag)
from service.server import ZenlocService
from client.session import loopback_pair, open_session

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def intel120(data_dir) -> CarmenLog:
    return read_carmen(data_dir / "carmen" / "intel.clf.bz2", max_seconds=120)


def head(log: CarmenLog, seconds: float) -> CarmenLog:
    """The log's first seconds, cut as read_carmen(max_seconds=...) cuts (at the first record beyond)."""
    t0 = min(r.stamp for r in log.records)
    beyond = [i for i, r in enumerate(log.records) if r.stamp - t0 > seconds]
    return CarmenLog(log.path, log.records[: beyond[0] if beyond else None], log.repaired_stamps, log.odom_from_laser)


def carmen_stream(log) -> list:
    """What replay_carmen sends, by stamp (odometry first at equal stamps, file order otherwise)."""
    records = sorted(log.records, key=lambda r: (r.stamp, isinstance(r, ScanRecord)))
    return [_scan(r, "laser") if isinstance(r, ScanRecord) else _odometry(r) for r in records]


def assert_same_stream(bag: list, carmen: list) -> None:
    assert len(bag) == len(carmen)
    assert [type(m) for m in bag] == [type(m) for m in carmen]
    for b, c in zip(bag, carmen):
        assert b.stamp == c.stamp  # ROS time (ns) gives the float back exactly
        db, dc = b.model_dump(), c.model_dump()
        assert db.keys() == dc.keys()
        for k, vc in dc.items():
            vb = db[k]
            if k == "ranges":
                np.testing.assert_array_equal(vb, vc)  # float32 as sent
            elif k in ("theta",):
                assert math.remainder(vb - vc, 2 * math.pi) == pytest.approx(0, abs=1e-12)
            elif isinstance(vc, dict):  # mount, odom poses
                assert vb.keys() == vc.keys()
                for q in vc:
                    assert math.remainder(vb[q] - vc[q], 2 * math.pi) == pytest.approx(0, abs=1e-12), (k, q)
            else:
                assert vb == vc, (k, vb, vc)


def heading_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(np.angle(np.exp(1j * (a - b))))


# --------------------------------------------------------------------------- the Intel log as bags


@pytest.mark.integration
@pytest.mark.realdata
@pytest.mark.timeout(300)
def test_zenloc_replay_of_a_ros2_bag_gives_the_carmen_trajectory(intel120, tmp_path):
    log = intel120
    bag_dir = write_ros2_bag(tmp_path / "intel_ros2", log)
    bag = read_bag(bag_dir)
    assert (bag.scan_topic, bag.odom_source) == ("/scan", "/odom")
    assert_same_stream(bag.messages, carmen_stream(log))

    service_settings, robot_settings = loopback_pair()
    ep = robot_settings.connect[0]
    with ZenlocService(service_settings) as service:
        res = invoke("replay", bag_dir, "--robot", "bag", "--connect", ep, "--no-progress", "--timeout", 60)
        assert res.exit_code == 0, res.stderr + res.stdout
        with open_session(robot_settings) as session:
            replay_carmen(session, "carmen", log, timeout=60)
            a, b = query_trajectory(session, "carmen"), query_trajectory(session, "bag")
        status = service.robot_status("bag")
    assert len(a) == len(b) == len(log.scans) == status.scans_processed
    np.testing.assert_array_equal(a.stamps, b.stamps)  # the repaired stamps both sent
    pa, pb = np.asarray(a.poses), np.asarray(b.poses)
    dpos = np.hypot(*(pa[:, :2] - pb[:, :2]).T)
    dyaw = heading_error(pa[:, 2], pb[:, 2])
    print(f"\n{len(pa)} scans, path {np.hypot(*np.diff(pa[:, :2], axis=0).T).sum():.1f} m, "
          f"{status.loop_closures_accepted} loops: max |dp| {dpos.max() * 1e3:.4f} mm, "
          f"max |dyaw| {np.degrees(dyaw.max()):.2e} deg")
    assert dpos.max() <= 1e-3 and np.degrees(dyaw.max()) <= 0.01
    assert status.loop_closures_accepted >= 1 and status.errors_by_code == {}


@pytest.mark.integration
@pytest.mark.realdata
@pytest.mark.timeout(300)
def test_zenloc_run_of_a_ros1_bag_gives_the_carmen_trajectory(intel120, tmp_path):
    log_path, log = intel120.path, head(intel120, 40)
    bag_path = write_ros1_bag(tmp_path / "intel.bag", log)
    assert_same_stream(read_bag(bag_path).messages, carmen_stream(log))
    trajectories = []
    for source, extra in ((log_path, ("--seconds", 40)), (bag_path, ())):
        out = tmp_path / f"{Path(source).stem}.tum"
        res = invoke("run", source, "--trajectory-out", out, "--no-progress", *extra)
        assert res.exit_code == 0, res.stderr + res.stdout
        trajectories.append(read_tum(out))
    (_, pa), (_, pb) = trajectories
    assert len(pa) == len(pb) == len(log.scans)
    assert np.hypot(*(pa[:, :2] - pb[:, :2]).T).max() <= 1e-3
    assert np.degrees(heading_error(pa[:, 2], pb[:, 2]).max()) <= 0.01


@pytest.mark.realdata
def test_mcap_storage_reads_the_same(intel120, tmp_path):
    log = head(intel120, 5)
    db3 = read_bag(write_ros2_bag(tmp_path / "a", log)).messages
    mcap_dir = write_ros2_bag(tmp_path / "b", log, storage="mcap")
    assert_same_stream(read_bag(next(mcap_dir.glob("*.mcap"))).messages, db3)  # the file names its bag


# --------------------------------------------------------------------------- point clouds


@pytest.mark.parametrize("ros1", [False, True])
def test_point_cloud2_round_trip(tmp_path, ros1):
    rng = np.random.default_rng(3)
    clouds = [rng.normal(size=(n, 3)).astype(np.float32) for n in (50, 7)]
    clouds[0][[3, 17, 40], [0, 2, 1]] = np.nan
    path = tmp_path / ("c.bag" if ros1 else "c")
    write_cloud_bag(path, [(10.0 + k, "velodyne", c) for k, c in enumerate(clouds)], topic="/points", ros1=ros1)
    got = list(read_bag_clouds(path))
    assert [(s, f) for s, f, _ in got] == [(10.0, "velodyne"), (11.0, "velodyne")]
    keep = ~np.isnan(clouds[0]).any(axis=1)
    assert got[0][2].dtype == np.float64 and got[0][2].shape == (47, 3)
    np.testing.assert_array_equal(got[0][2], clouds[0][keep])
    np.testing.assert_array_equal(got[1][2], clouds[1])


def test_point_cloud2_fields_offsets_endianness_and_row_padding():
    """x, y, z float64 big-endian after an intensity field, 40-byte points, 2 rows padded to 100 bytes."""
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(2, 2, 3))
    pts[1, 0, 2] = np.nan
    rec = np.zeros((2, 2), dtype=np.dtype({"names": ["i", "x", "y", "z"], "formats": [">f4", ">f8", ">f8", ">f8"],
                                           "offsets": [0, 8, 16, 24], "itemsize": 40}))
    rec["x"], rec["y"], rec["z"] = pts[..., 0], pts[..., 1], pts[..., 2]
    data = np.zeros((2, 100), np.uint8)
    data[:, :80] = rec.view(np.uint8).reshape(2, 80)
    field = lambda n, o, t: SimpleNamespace(name=n, offset=o, datatype=t, count=1)  # noqa: E731
    msg = SimpleNamespace(fields=[field("intensity", 0, 7), field("x", 8, 8), field("y", 16, 8), field("z", 24, 8)],
                          is_bigendian=True, width=2, height=2, point_step=40, row_step=100, data=data.reshape(-1))
    want = pts.reshape(-1, 3)
    np.testing.assert_array_equal(cloud_points(msg), want[[0, 1, 3]])
    msg.fields = msg.fields[:3]
    with pytest.raises(DataError, match="no z field"):
        cloud_points(msg)


# --------------------------------------------------------------------------- synthetic bags


def _ranges(n=90):
    r = np.full(n, 3.0, np.float32)
    r[:4] = [np.inf, np.nan, -1.0, 45.0]  # no returns the ROS ways; 45 > range_max
    return r


def _record(stamp, ranges=None):
    r = _ranges() if ranges is None else ranges
    return ScanRecord(stamp=stamp, stamp_written=stamp, seq=0, angle_min=-math.pi / 2,
                      angle_increment=math.pi / len(r), range_max=30.0, ranges=r, odom=(0, 0, 0),
                      laser=(0, 0, 0), mount=(0, 0, 0))


def _mount(w, stamp, rpy=(0.0, 0.0, 0.3), xyz=(0.2, -0.1, 0.3), child="laser"):
    from scipy.spatial.transform import Rotation

    G = "geometry_msgs/msg/"
    q = Rotation.from_euler("xyz", rpy).as_quat()
    tr = w.T[G + "Transform"](translation=w.T[G + "Vector3"](x=xyz[0], y=xyz[1], z=xyz[2]),
                              rotation=w.T[G + "Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
    return w.tf([w.T[G + "TransformStamped"](header=w.header(stamp, "base_link"), child_frame_id=child,
                                             transform=tr)])


def write_bag(path, *, scan_topics=("/scan",), rpy=(0.0, 0.0, 0.3), tf_odom=True, odom_topic=False, ros1=False):
    """Scans at 1.05, 1.15, ... on each scan topic, tf odom -> base_link every 0.1 s (x = t, yaw = t / 10)."""
    with _Writer(path, ros1) as w:
        w.topic("/tf_static", "tf2_msgs/msg/TFMessage", latched=True)
        w.topic("/tf", "tf2_msgs/msg/TFMessage")
        for t in scan_topics:
            w.topic(t, "sensor_msgs/msg/LaserScan")
        if odom_topic:
            w.topic("/odom", "nav_msgs/msg/Odometry")
        w.write("/tf_static", 1.0, _mount(w, 1.0, rpy))
        for k in range(11):
            t = 1.0 + 0.1 * k
            if tf_odom:
                w.write("/tf", t, w.tf([w.transform(t, "odom", "base_link", (t, 0.0, t / 10))]))
            if k < 10:
                for topic in scan_topics:
                    w.write(topic, t + 0.05, w.laser_scan(_record(t + 0.05), "laser"))
    return Path(path)


@pytest.mark.parametrize("ros1", [False, True])
def test_odometry_from_tf_only(tmp_path, ros1):
    bag = read_bag(write_bag(tmp_path / ("b.bag" if ros1 else "b"), ros1=ros1))
    assert bag.odom_source == "tf"
    odo = bag.odometry
    assert len(odo) == 11 and len(bag.scans) == 10
    np.testing.assert_allclose([(o.stamp, o.x, o.theta) for o in odo],
                               [(1 + 0.1 * k, 1 + 0.1 * k, (1 + 0.1 * k) / 10) for k in range(11)], atol=1e-9)
    assert all(o.vx is None and o.covariance is None for o in odo)
    stamps = [m.stamp for m in bag.messages]
    assert stamps == sorted(stamps)
    s = bag.scans[3]  # midway between the tf at 1.3 and 1.4: interpolated
    assert (s.odom.x, s.odom.y, s.odom.theta) == pytest.approx((1.35, 0.0, 0.135), abs=1e-9)
    assert (s.mount.x, s.mount.y, s.mount.theta) == pytest.approx((0.2, -0.1, 0.3), abs=1e-12)
    # ROS's no returns (inf, NaN, negative) are zeros; beyond range_max is kept (also no return)
    np.testing.assert_array_equal(s.ranges[:5], [0, 0, 0, 45.0, 3.0])
    assert not s.valid_mask()[:4].any() and s.valid_mask()[4:].all()


def test_no_odometry_at_all_is_a_data_error(tmp_path):
    with pytest.raises(DataError, match="no odometry"):
        read_bag(write_bag(tmp_path / "b", tf_odom=False))


def test_a_tilted_mount_is_refused_an_upside_down_one_flipped(tmp_path):
    with pytest.raises(DataError, match="tilted 10.0 deg"):
        read_bag(write_bag(tmp_path / "tilted", rpy=(math.radians(10), 0.0, 0.3)))
    with pytest.raises(DataError, match="tilted 5.0 deg"):
        read_bag(write_bag(tmp_path / "pitched", rpy=(0.0, math.radians(-5), 0.0)))
    upright = read_bag(write_bag(tmp_path / "upright")).scans[0]
    flipped = read_bag(write_bag(tmp_path / "flipped", rpy=(math.pi, 0.0, 0.3))).scans[0]
    assert flipped.mount.theta == pytest.approx(0.3)
    # the same beams in the base frame: beam j of the flipped laser at -(its angle)
    assert flipped.angle_increment == pytest.approx(-upright.angle_increment)
    np.testing.assert_allclose(flipped.angles(), -upright.angles(), atol=1e-7)


def test_two_scan_topics_need_a_choice(tmp_path):
    path = write_bag(tmp_path / "two", scan_topics=("/scan_front", "/scan_rear"))
    with pytest.raises(BadInput, match=r"2 sensor_msgs/LaserScan topics \(/scan_front, /scan_rear\).*--scan-topic"):
        read_bag(path)
    assert read_bag(path, scan_topic="/scan_rear").scan_topic == "/scan_rear"
    res = invoke("replay", path, "--connect", "tcp/127.0.0.1:9", "--no-progress")
    assert res.exit_code == 2 and "/scan_front, /scan_rear" in res.output
    with pytest.raises(BadInput, match="no such topic"):
        read_bag(path, scan_topic="/scan")
    with pytest.raises(BadInput, match="/tf is a tf2_msgs/TFMessage topic, not sensor_msgs/LaserScan"):
        read_bag(path, scan_topic="/tf")


def test_unreadable_or_empty_bags_are_data_errors(tmp_path):
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"#ROSBAG V2.0\nnot really")
    with pytest.raises(DataError, match="cannot read bag"):
        read_bag(junk)
    assert invoke("replay", junk, "--no-progress").exit_code == 6
    with pytest.raises(DataError, match="not found"):
        read_bag(tmp_path / "missing.bag")
    clouds_only = write_cloud_bag(tmp_path / "clouds", [(1.0, "lidar", np.zeros((3, 3)))])
    with pytest.raises(DataError, match="no sensor_msgs/LaserScan topic.*/points"):
        read_bag(clouds_only)


def test_convert_command_writes_a_bag_the_reader_takes(tmp_path):
    from tests.test_cli_commands import write_carmen

    log = tmp_path / "corridor.clf"
    write_carmen(log, scans=20)
    out = tmp_path / "corridor_bag"
    res = invoke("convert", log, out)
    assert res.exit_code == 0, res.output
    assert "20 scans on /scan" in " ".join(res.output.split())
    assert_same_stream(read_bag(out).messages, carmen_stream(read_carmen(log)))
    assert invoke("convert", log, out).exit_code == 6  # exists: not overwritten
