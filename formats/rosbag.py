"""ROS 1 and ROS 2 bags in and out, without a ROS install (the ``rosbags`` package).

    bag = read_bag("run.db3")                      # or run.bag, or a rosbag2 directory
    replay_messages(session, "robot", bag.messages)
    for stamp, frame, points in read_bag_clouds("run.mcap", "/points"): ...
    write_ros2_bag("intel_bag", read_carmen("intel.clf.bz2"))   # zenloc convert LOG OUT

Reading turns a bag into zenloc's message stream, in time order:

* ``sensor_msgs/LaserScan`` -> ``LaserScan2D``. ROS marks "no return" with inf, NaN, 0 or
  a value beyond range_max; LaserScan2D wants finite ranges and reads anything outside
  [range_min, range_max] (and 0) as no return, so inf, NaN and negatives become 0 and the
  rest is kept as sent. The mount is the tf from ``base_link`` to the scan's frame
  (``/tf_static``, else ``/tf``), collapsed to x, y, yaw; a laser hung upside down flips
  the beam order, any other tilt is refused. The scan's odometry pose is the tf
  ``odom -> base_link`` at its stamp (what a ROS node looks up; CARMEN carries it in the
  laser line), or left out when the bag has no such tf (the service then interpolates
  the odometry stream).
* ``nav_msgs/Odometry`` -> ``Odometry2D``; without an Odometry topic, odometry is the tf
  ``odom -> base_link`` stream.
* ``sensor_msgs/PointCloud2`` -> (N, 3) float64 (``read_bag_clouds``), decoded with a numpy
  structured dtype from the message's own fields, NaN points dropped.

Writing (``write_ros2_bag`` / ``write_ros1_bag``) is the inverse for a CARMEN log: LaserScan
on /scan (frame ``laser``), Odometry on /odom (odom -> base_link), the laser offset on
/tf_static and the scan's odometry pose on /tf, so reading the bag back gives the stream
CARMEN replay sends (tests/test_rosbag.py). Stamps are ROS times (integer nanoseconds); a
CARMEN log's repaired stamps are what the bag holds (the written ones are not kept).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Optional

import numpy as np
from pydantic import ValidationError

from proto.models import MAX_RANGE, LaserScan2D, Odometry2D, Pose2D

from formats.carmen import CarmenLog, OdomRecord, ScanRecord
from proto.errors import BadInput, DataError, first_problem

__all__ = ["BagStream", "is_bag", "read_bag", "read_bag_clouds", "write_ros2_bag", "write_ros1_bag",
           "write_cloud_bag", "SCAN_TYPE", "ODOM_TYPE", "CLOUD_TYPE"]

SCAN_TYPE = "sensor_msgs/msg/LaserScan"
ODOM_TYPE = "nav_msgs/msg/Odometry"
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
TF_TYPE = "tf2_msgs/msg/TFMessage"
TF_TOPICS = ("/tf_static", "/tf")
BASE, ODOM = "base_link", "odom"  # REP-105 frame names
PLANAR_TOL = math.radians(1.0)  # roll / pitch a mount may have and still be a 2D laser
_TF1_MSG = "geometry_msgs/TransformStamped[] transforms\n"  # tf2_msgs is not in rosbags' noetic store


def _short(msgtype: str) -> str:
    return msgtype.replace("/msg/", "/")


# --------------------------------------------------------------------------- opening


def is_bag(path: str | Path) -> bool:
    """A ROS 1 .bag file, a rosbag2 directory (metadata.yaml), or a .db3 / .mcap file."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    return p.suffix in (".bag", ".db3", ".mcap")


def _bag_paths(path: Path) -> list[Path]:
    if not path.exists():
        raise DataError(f"bag not found: {path}")
    if path.is_file() and path.suffix in (".db3", ".mcap") and (path.parent / "metadata.yaml").is_file():
        path = path.parent  # the directory's metadata knows every file of a split bag
    if not is_bag(path):
        raise DataError(f"not a ROS bag (.bag, .db3, .mcap or a directory with metadata.yaml): {path}")
    return [path]


class _Bag:
    """An open AnyReader whose failures are DataErrors naming the bag."""

    def __init__(self, path: str | Path):
        from rosbags.highlevel import AnyReader  # noqa: PLC0415
        from rosbags.typesys import Stores, get_typestore  # noqa: PLC0415

        self.path = Path(path)
        try:
            # the default store only serves ROS 2 bags written without type definitions
            self.reader = AnyReader(_bag_paths(self.path), default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            self.reader.open()
        except DataError:
            raise
        except Exception as exc:  # rosbags raises many kinds (reader, storage, yaml, sqlite)
            raise DataError(f"cannot read bag {self.path}: {exc}") from None

    def __enter__(self) -> "_Bag":
        return self

    def __exit__(self, *exc) -> None:
        self.reader.close()

    def topics(self) -> dict[str, str]:
        return {name: info.msgtype or "?" for name, info in self.reader.topics.items()}

    def pick(self, msgtype: str, topic: Optional[str], option: str, required: bool = True) -> Optional[str]:
        """The topic of ``msgtype``: the one named, or the only one in the bag."""
        topics = self.topics()
        if topic is not None:
            if topic not in topics:
                raise BadInput(f"{option} {topic}: no such topic in {self.path} "
                               f"(topics: {', '.join(sorted(topics)) or 'none'})")
            if topics[topic] != msgtype:
                raise BadInput(f"{option} {topic} is a {_short(topics[topic])} topic, not {_short(msgtype)}")
            return topic
        found = sorted(t for t, ty in topics.items() if ty == msgtype)
        if len(found) > 1:
            raise BadInput(f"{self.path} has {len(found)} {_short(msgtype)} topics ({', '.join(found)}): "
                           f"choose one with {option}")
        if not found and required:
            raise DataError(f"{self.path} has no {_short(msgtype)} topic (topics: "
                            f"{', '.join(f'{t} [{_short(ty)}]' for t, ty in sorted(topics.items())) or 'none'})")
        return found[0] if found else None

    def messages(self, topics: Iterable[str]) -> Iterator[tuple[str, object]]:
        """(topic, message) in the bag's order, for ``topics``."""
        wanted = set(topics)
        conns = [c for c in self.reader.connections if c.topic in wanted]
        if not conns:
            return
        try:
            for conn, _, raw in self.reader.messages(connections=conns):
                yield conn.topic, self.reader.deserialize(raw, conn.msgtype)
        except Exception as exc:
            raise DataError(f"cannot read bag {self.path}: {exc}") from None


def _stamp(header) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def _frame(name: str) -> str:
    return name.lstrip("/")  # ROS 1 bags often write "/base_link"


# --------------------------------------------------------------------------- tf


def _yaw(q) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _matrix(tr) -> np.ndarray:
    """4x4 of a geometry_msgs/Transform (child frame -> parent frame)."""
    from scipy.spatial.transform import Rotation  # noqa: PLC0415

    q, t = tr.rotation, tr.translation
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    m[:3, 3] = (t.x, t.y, t.z)
    return m


@dataclass
class _Tf:
    """What a bag's tf says: rigid edges (parent, child) -> 4x4, and the odom -> base stream."""
    base: str
    odom: str
    edges: dict = field(default_factory=dict)
    odom_rows: list = field(default_factory=list)  # (stamp, x, y, yaw)

    def add(self, msg, static: bool) -> None:
        for t in msg.transforms:
            parent, child = _frame(t.header.frame_id), _frame(t.child_frame_id)
            if (parent, child) == (self.odom, self.base):
                tr = t.transform
                self.odom_rows.append((_stamp(t.header), tr.translation.x, tr.translation.y, _yaw(tr.rotation)))
            elif static or (parent, child) not in self.edges:  # a mount on /tf: its first value
                self.edges[(parent, child)] = _matrix(t.transform)

    def lookup(self, target: str) -> Optional[np.ndarray]:
        """4x4 of ``target`` in the base frame, through the rigid edges (either direction)."""
        if target == self.base:
            return np.eye(4)
        links: dict[str, list] = {}
        for (p, c), m in self.edges.items():
            links.setdefault(p, []).append((c, m))
            links.setdefault(c, []).append((p, np.linalg.inv(m)))
        seen, todo = {self.base}, [(self.base, np.eye(4))]
        while todo:
            frame, m = todo.pop()
            for nxt, step in links.get(frame, ()):
                if nxt in seen:
                    continue
                if nxt == target:
                    return m @ step
                seen.add(nxt)
                todo.append((nxt, m @ step))
        return None

    def odom_at(self, stamps: np.ndarray) -> Optional[np.ndarray]:
        """(N, 3) odom -> base at ``stamps`` (NaN rows outside the stream), or None without one.

        A stamp with a transform of its own takes it (the k-th scan of a stamp the k-th
        transform of that stamp: CARMEN logs repeat stamps); others are interpolated."""
        if not self.odom_rows:
            return None
        rows = np.array(sorted(self.odom_rows, key=lambda r: r[0]))  # stable: equal stamps keep their order
        t = rows[:, 0]
        yaw = np.unwrap(rows[:, 3])
        out = np.column_stack([np.interp(stamps, t, rows[:, 1]), np.interp(stamps, t, rows[:, 2]),
                               np.interp(stamps, t, yaw)])
        rank = np.arange(len(stamps)) - np.searchsorted(stamps, stamps, side="left")
        j = np.searchsorted(t, stamps, side="left") + rank
        exact = j < len(t)
        exact[exact] = t[j[exact]] == stamps[exact]
        out[exact] = rows[j[exact], 1:4]
        out[(stamps < t[0]) | (stamps > t[-1])] = np.nan  # tf would not extrapolate either
        return out


def _planar(m: np.ndarray, frame: str, base: str) -> tuple[Pose2D, bool]:
    """(x, y, yaw) of a 4x4 mount and whether it is upside down; a tilted mount is a DataError."""
    r = m[:3, :3]
    flipped = r[2, 2] < 0
    if abs(r[2, 2]) < math.cos(PLANAR_TOL):
        tilt = math.degrees(math.acos(min(1.0, abs(r[2, 2]))))
        raise DataError(f"laser frame {frame!r} is tilted {tilt:.1f} deg against {base!r} (tf): not a planar "
                        f"2D laser (at most {math.degrees(PLANAR_TOL):g} deg, or upside down)")
    return Pose2D(x=float(m[0, 3]), y=float(m[1, 3]), theta=math.atan2(r[1, 0], r[0, 0])), bool(flipped)


# --------------------------------------------------------------------------- reading


@dataclass
class BagStream:
    path: Path
    messages: list          # Odometry2D | LaserScan2D, in time order
    scan_topic: str
    odom_source: str        # the Odometry topic, or "tf"
    mounts: dict            # scan frame -> Pose2D in base_link

    @property
    def scans(self) -> list[LaserScan2D]:
        return [m for m in self.messages if isinstance(m, LaserScan2D)]

    @property
    def odometry(self) -> list[Odometry2D]:
        return [m for m in self.messages if isinstance(m, Odometry2D)]

    @property
    def duration(self) -> float:
        return self.messages[-1].stamp - self.messages[0].stamp if self.messages else 0.0


def _odometry(msg) -> dict:
    p, tw = msg.pose.pose, msg.twist.twist
    cov = np.asarray(msg.pose.covariance, float).reshape(6, 6)[np.ix_([0, 1, 5], [0, 1, 5])]
    return dict(stamp=_stamp(msg.header), x=p.position.x, y=p.position.y, theta=_yaw(p.orientation),
                covariance=cov if cov.any() else None,  # all zeros: the driver did not say
                vx=tw.linear.x, vy=tw.linear.y or None,  # a differential drive has no lateral speed
                omega=tw.angular.z)


def read_bag(path: str | Path, *, scan_topic: Optional[str] = None, odom_topic: Optional[str] = None,
             sensor: str = "laser", base_frame: str = BASE, odom_frame: str = ODOM) -> BagStream:
    """The bag's laser scans and odometry as zenloc messages, in time order (see the module doc).

    Topics are found by type when the bag has one of each; name them otherwise. Scans are
    numbered (``seq``) in bag order and carry ``sensor`` as their frame."""
    with _Bag(path) as bag:
        scan_t = bag.pick(SCAN_TYPE, scan_topic, "--scan-topic")
        odom_t = bag.pick(ODOM_TYPE, odom_topic, "--odom-topic", required=False)
        tf_topics = [t for t in TF_TOPICS if bag.topics().get(t) == TF_TYPE]
        tf = _Tf(_frame(base_frame), _frame(odom_frame))
        raw_scans, raw_odom = [], []
        for topic, msg in bag.messages([scan_t, *([odom_t] if odom_t else []), *tf_topics]):
            if topic == scan_t:
                raw_scans.append(msg)
            elif topic == odom_t:
                raw_odom.append(_odometry(msg))
            else:
                tf.add(msg, static=topic == "/tf_static")
    where = Path(path)
    if not raw_scans:
        raise DataError(f"{where}: topic {scan_t} has no messages")
    if odom_t is None:
        if not tf.odom_rows:
            raise DataError(f"{where} has no {_short(ODOM_TYPE)} topic and no tf {tf.odom} -> {tf.base}: "
                            "no odometry")
        raw_odom = [dict(stamp=s, x=x, y=y, theta=th) for s, x, y, th in sorted(tf.odom_rows, key=lambda r: r[0])]

    mounts: dict[str, tuple[Pose2D, bool]] = {}
    for frame in {_frame(m.header.frame_id) for m in raw_scans}:
        m = tf.lookup(frame)
        if m is None:
            raise DataError(f"{where}: no tf from {tf.base!r} to the laser frame {frame!r} "
                            "(/tf_static or /tf): the laser mount is unknown")
        mounts[frame] = _planar(m, frame, tf.base)

    order = sorted(range(len(raw_scans)), key=lambda i: _stamp(raw_scans[i].header))  # stable
    raw_scans = [raw_scans[i] for i in order]
    stamps = np.array([_stamp(m.header) for m in raw_scans])
    poses = tf.odom_at(stamps)
    messages: list = []
    for i, o in enumerate(raw_odom):
        try:
            messages.append(Odometry2D(**o))
        except ValidationError as exc:
            raise DataError(f"{where}: odometry message {i} cannot be used: {first_problem(exc)}") from None
    for i, msg in enumerate(raw_scans):
        try:
            messages.append(_scan(msg, i, sensor, mounts[_frame(msg.header.frame_id)],
                                  None if poses is None else poses[i]))
        except ValidationError as exc:
            raise DataError(f"{where}: scan {i} on {scan_t} cannot be used: {first_problem(exc)}") from None
    # time order; at equal stamps odometry first (the scan's odometry is then known)
    messages.sort(key=lambda m: (m.stamp, isinstance(m, LaserScan2D)))
    return BagStream(where, messages, scan_t, odom_t or "tf", {f: p for f, (p, _) in mounts.items()})


def _scan(msg, seq: int, sensor: str, mount: tuple[Pose2D, bool], odom) -> LaserScan2D:
    pose, flipped = mount
    ranges = np.array(msg.ranges, dtype=np.float32)  # float32 as sent
    ranges[~np.isfinite(ranges) | (ranges < 0)] = 0.0  # ROS's "no return" -> LaserScan2D's
    amin, inc = float(msg.angle_min), float(msg.angle_increment)
    if flipped:  # upside down: beam angle a lies at -a in the upright frame
        amin, inc = -amin, -inc
    rmax = float(msg.range_max) if math.isfinite(msg.range_max) else MAX_RANGE
    odom_pose = None if odom is None or np.isnan(odom).any() else Pose2D(x=odom[0], y=odom[1], theta=odom[2])
    return LaserScan2D(stamp=_stamp(msg.header), seq=seq, frame_id=sensor, mount=pose, angle_min=amin,
                       angle_increment=inc, range_min=max(0.0, float(msg.range_min)),
                       range_max=min(rmax, MAX_RANGE), ranges=ranges, odom=odom_pose)


# --------------------------------------------------------------------------- point clouds

_PF_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}  # PointField.datatype


def cloud_points(msg) -> np.ndarray:
    """(N, 3) float64 x, y, z of a PointCloud2, points with a NaN coordinate dropped."""
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in "xyz" if n not in fields]
    if missing:
        raise DataError(f"PointCloud2 has no {', '.join(missing)} field (fields: {', '.join(fields) or 'none'})")
    order = ">" if msg.is_bigendian else "<"
    try:
        dtype = np.dtype({"names": list("xyz"), "formats": [order + _PF_DTYPES[fields[n].datatype] for n in "xyz"],
                          "offsets": [fields[n].offset for n in "xyz"], "itemsize": msg.point_step})
    except (KeyError, ValueError) as exc:
        raise DataError(f"PointCloud2 fields cannot be decoded: {exc}") from None
    width, height, step = int(msg.width), int(msg.height), int(msg.point_step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if height * msg.row_step > data.size or width * step > msg.row_step:
        raise DataError(f"PointCloud2 data has {data.size} bytes, not {height} rows of {msg.row_step}")
    rows = data[: height * msg.row_step].reshape(height, msg.row_step)[:, : width * step]  # drop row padding
    pts = np.ascontiguousarray(rows).view(dtype).reshape(-1)
    xyz = np.column_stack([pts["x"], pts["y"], pts["z"]]).astype(np.float64)
    return xyz[~np.isnan(xyz).any(axis=1)]


def read_bag_clouds(path: str | Path, topic: Optional[str] = None) -> Iterator[tuple[float, str, np.ndarray]]:
    """(stamp, frame_id, (N, 3) float64 points) of every PointCloud2 on ``topic`` (default:
    the bag's only PointCloud2 topic), in bag order."""
    with _Bag(path) as bag:
        name = bag.pick(CLOUD_TYPE, topic, "topic")
        for _, msg in bag.messages([name]):
            yield _stamp(msg.header), _frame(msg.header.frame_id), cloud_points(msg)


# --------------------------------------------------------------------------- writing


def _ros_time(stamp: float) -> tuple[int, int]:
    """(sec, nanosec) of a float stamp; sec + nanosec * 1e-9 gives the same float back."""
    sec = math.floor(stamp)
    nsec = round((stamp - sec) * 1e9)  # stamp - sec is exact (Sterbenz)
    return (sec + 1, 0) if nsec >= 1_000_000_000 else (sec, nsec)


class _Writer:
    """A ROS 1 or ROS 2 bag being written; messages built from the store's own classes."""

    def __init__(self, path: str | Path, ros1: bool, storage: str = "sqlite3"):
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore  # noqa: PLC0415

        self.path, self.ros1 = Path(path), ros1
        if self.path.exists():
            raise DataError(f"{self.path} exists already, not overwriting")
        if ros1:
            from rosbags.rosbag1 import Writer  # noqa: PLC0415

            self.store = get_typestore(Stores.ROS1_NOETIC)
            self.store.register(get_types_from_msg(_TF1_MSG, TF_TYPE))
            self.writer = Writer(self.path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: PLC0415

            if storage not in ("sqlite3", "mcap"):
                raise BadInput(f"storage must be sqlite3 or mcap, not {storage!r}")
            self.store = get_typestore(Stores.ROS2_HUMBLE)
            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            self.writer = Writer(self.path, version=9, storage_plugin=plugin)
        self.T = self.store.types
        self.conns: dict[str, object] = {}

    def __enter__(self) -> "_Writer":
        self.writer.open()
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self.writer.close()

    def topic(self, name: str, msgtype: str, latched: bool = False) -> None:
        extra = {}
        if latched and self.ros1:
            extra = {"latching": 1}
        elif latched:
            from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime  # noqa: PLC0415,E501

            zero = QosTime(0, 0)
            extra = {"offered_qos_profiles": [Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE,
                                                  QosDurability.TRANSIENT_LOCAL, zero, zero,
                                                  QosLiveliness.AUTOMATIC, zero, False)]}
        self.conns[name] = self.writer.add_connection(name, msgtype, typestore=self.store, **extra)

    def write(self, topic: str, stamp: float, msg) -> None:
        sec, nsec = _ros_time(stamp)
        conn = self.conns[topic]
        data = (self.store.serialize_ros1 if self.ros1 else self.store.serialize_cdr)(msg, conn.msgtype)
        self.writer.write(conn, sec * 1_000_000_000 + nsec, data)

    # message builders ---------------------------------------------------------------

    def header(self, stamp: float, frame: str):
        sec, nsec = _ros_time(stamp)
        t = self.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
        extra = {"seq": 0} if self.ros1 else {}
        return self.T["std_msgs/msg/Header"](stamp=t, frame_id=frame, **extra)

    def transform(self, stamp: float, parent: str, child: str, pose) -> object:
        G = "geometry_msgs/msg/"
        x, y, th = pose
        tr = self.T[G + "Transform"](translation=self.T[G + "Vector3"](x=x, y=y, z=0.0),
                                     rotation=self._quat(th))
        return self.T[G + "TransformStamped"](header=self.header(stamp, parent), child_frame_id=child,
                                              transform=tr)

    def tf(self, transforms: list):
        return self.T[TF_TYPE](transforms=transforms)

    def _quat(self, th: float):
        return self.T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(th / 2), w=math.cos(th / 2))

    def odometry(self, r: OdomRecord):
        G = "geometry_msgs/msg/"
        pose = self.T[G + "Pose"](position=self.T[G + "Point"](x=r.x, y=r.y, z=0.0), orientation=self._quat(r.theta))
        twist = self.T[G + "Twist"](linear=self.T[G + "Vector3"](x=r.tv or 0.0, y=0.0, z=0.0),
                                    angular=self.T[G + "Vector3"](x=0.0, y=0.0, z=r.rv or 0.0))
        return self.T[ODOM_TYPE](header=self.header(r.stamp, ODOM), child_frame_id=BASE,
                                 pose=self.T[G + "PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                                 twist=self.T[G + "TwistWithCovariance"](twist=twist, covariance=np.zeros(36)))

    def laser_scan(self, r: ScanRecord, frame: str):
        n = len(r.ranges)
        return self.T[SCAN_TYPE](header=self.header(r.stamp, frame), angle_min=r.angle_min,
                                 angle_max=r.angle_min + (n - 1) * r.angle_increment,
                                 angle_increment=r.angle_increment, time_increment=0.0, scan_time=0.0,
                                 range_min=0.0, range_max=r.range_max,
                                 ranges=np.asarray(r.ranges, np.float32), intensities=np.zeros(0, np.float32))

    def point_cloud(self, stamp: float, frame: str, points: np.ndarray):
        pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
        PF = self.T["sensor_msgs/msg/PointField"]
        fields = [PF(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")]
        return self.T[CLOUD_TYPE](header=self.header(stamp, frame), height=1, width=len(pts), fields=fields,
                                  is_bigendian=False, point_step=12, row_step=12 * len(pts),
                                  data=pts.view(np.uint8).reshape(-1), is_dense=bool(np.isfinite(pts).all()))


def _time_order(log: CarmenLog) -> list:
    """The log's records by stamp, odometry first at equal stamps (the order read_bag gives)."""
    return sorted(log.records, key=lambda r: (r.stamp, isinstance(r, ScanRecord)))


def _write_carmen(path: str | Path, log: CarmenLog, ros1: bool, storage: str = "sqlite3") -> Path:
    scans = log.scans
    if not scans:
        raise DataError(f"{log.path}: no laser scans to write")
    mounts = np.array([s.mount for s in scans])
    if np.ptp(mounts, axis=0).max() > 1e-3:
        raise DataError(f"{log.path}: the laser offset changes along the log (by up to "
                        f"{np.ptp(mounts, axis=0).max():.3g}); one tf_static cannot hold it")
    with _Writer(path, ros1, storage) as w:
        w.topic("/tf_static", TF_TYPE, latched=True)
        w.topic("/tf", TF_TYPE)
        w.topic("/odom", ODOM_TYPE)
        w.topic("/scan", SCAN_TYPE)
        first = min(r.stamp for r in log.records)
        w.write("/tf_static", first, w.tf([w.transform(first, BASE, "laser", scans[0].mount)]))
        for r in _time_order(log):
            if isinstance(r, OdomRecord):
                w.write("/odom", r.stamp, w.odometry(r))
            else:
                w.write("/tf", r.stamp, w.tf([w.transform(r.stamp, ODOM, BASE, r.odom)]))
                w.write("/scan", r.stamp, w.laser_scan(r, "laser"))
    return Path(path)


def write_ros2_bag(path: str | Path, log: CarmenLog, *, storage: str = "sqlite3") -> Path:
    """A CARMEN log as a ROS 2 bag directory (``storage``: sqlite3 or mcap)."""
    return _write_carmen(path, log, ros1=False, storage=storage)


def write_ros1_bag(path: str | Path, log: CarmenLog) -> Path:
    """A CARMEN log as a ROS 1 .bag file."""
    return _write_carmen(path, log, ros1=True)


def write_cloud_bag(path: str | Path, clouds: Iterable[tuple[float, str, np.ndarray]], *,
                    topic: str = "/points", ros1: bool = False) -> Path:
    """(stamp, frame_id, (N, 3) points) as PointCloud2 messages (float32 x, y, z; NaNs kept)."""
    with _Writer(path, ros1) as w:
        w.topic(topic, CLOUD_TYPE)
        for stamp, frame, points in clouds:
            w.write(topic, stamp, w.point_cloud(stamp, frame, points))
    return Path(path)
