"""The view's data on Foxglove channels, with Foxglove's own schemas (foxglove-sdk, protobuf):

    /tf                    FrameTransforms  <robot>/map -> <robot>/odom (the service's map -> odom)
                                            and <robot>/odom -> <robot>/base_link, per frame for
                                            every robot that moved
    /<robot>/pose          PoseInFrame      the newest fused pose, in <robot>/map (or /odom before
                                            its first scan)
    /<robot>/odometry      Odometry         the same pose with its covariance (6x6, x y z roll pitch
                                            yaw; the planar x, y, theta entries filled)
    /<robot>/trajectory    PosesInFrame     its recent trajectory (at most 500 poses), every 2 s
    /<robot>/map           Grid             occupancy (int8: -1 unknown, 0 free, 100 occupied), the
                                            traversability codes (uint8), or a 3D robot's top-down
                                            height (int16 cm), when its map changed
    /<robot>/loops         SceneUpdate      one entity, a line list: every accepted loop closure
    /<robot>/cloud         PointCloud       a 3D robot's cloud (float32 x y z), when it changed

``FoxgloveChannels.publish(changes)`` writes one frame; ``counts`` tells how many messages
each topic got (the recorder's and the tests' ground truth). A channel nobody listens to
(no Foxglove client subscribed) is skipped before its message is built.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from typing import Optional

import numpy as np

from service.view.state import Changes, MapLayer, PoseSample, ViewState

__all__ = ["FoxgloveChannels", "topics_of"]

TF_TOPIC = "/tf"
TRAJECTORY_EVERY = 2.0   # s between two trajectories of one robot
MAX_TRAJECTORY_POSES = 500


def topics_of(robot: str) -> dict[str, str]:
    return {part: f"/{robot}/{part}" for part in ("pose", "odometry", "trajectory", "map", "loops", "cloud")}


_FM = None


def _fm():
    """foxglove.messages, imported once (lazily: the module is light to import without it)."""
    global _FM
    if _FM is None:
        import foxglove.messages as fm  # noqa: PLC0415

        _FM = fm
    return _FM


def _quat(theta: float):
    return _fm().Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def _pose(x: float, y: float, theta: float, z: float = 0.0):
    fm = _fm()
    return fm.Pose(position=fm.Vector3(x=float(x), y=float(y), z=float(z)), orientation=_quat(float(theta)))


def _stamp(t: float):
    return _fm().Timestamp.from_epoch_secs(max(0.0, float(t)))


def _odom_to_base(map_odom: tuple, base: tuple) -> tuple[float, float, float]:
    """T_odom_base = T_map_odom^-1 * T_map_base (planar, plain floats: this runs per robot per frame)."""
    ox, oy, ot = map_odom
    c, s = math.cos(ot), math.sin(ot)
    dx, dy = base[0] - ox, base[1] - oy
    return c * dx + s * dy, -s * dx + c * dy, math.remainder(base[2] - ot, math.tau)


class FoxgloveChannels:
    """Every robot's channels in one foxglove Context (a WebSocket server's or an MCAP file's)."""

    def __init__(self, context, state: ViewState, skip_unwatched: bool = True):
        from foxglove.channels import FrameTransformsChannel  # noqa: PLC0415

        self.context = context
        self.state = state
        self.skip_unwatched = skip_unwatched
        self.counts: Counter = Counter()
        self.tf = FrameTransformsChannel(TF_TOPIC, context=context)
        self._robots: dict[str, dict] = {}
        self._trajectory_at: dict[str, float] = {}
        self._map_odom: dict[str, tuple[float, float, float]] = {}

    def _channels(self, robot: str) -> dict:
        ch = self._robots.get(robot)
        if ch is None:
            from foxglove.channels import (GridChannel, OdometryChannel, PoseInFrameChannel,  # noqa: PLC0415
                                           PosesInFrameChannel, SceneUpdateChannel)

            t = topics_of(robot)
            ch = self._robots[robot] = {
                "pose": PoseInFrameChannel(t["pose"], context=self.context),
                "odometry": OdometryChannel(t["odometry"], context=self.context),
                "trajectory": PosesInFrameChannel(t["trajectory"], context=self.context),
                "map": GridChannel(t["map"], context=self.context),
                "loops": SceneUpdateChannel(t["loops"], context=self.context),
            }
        return ch

    def _cloud_channel(self, robot: str):
        ch = self._channels(robot)
        if "cloud" not in ch:
            from foxglove.channels import PointCloudChannel  # noqa: PLC0415

            ch["cloud"] = PointCloudChannel(topics_of(robot)["cloud"], context=self.context)
        return ch["cloud"]

    def _watched(self, channel) -> bool:
        return not self.skip_unwatched or channel.has_sinks()

    def _log(self, channel, message) -> None:
        channel.log(message)
        self.counts[channel.topic()] += 1

    def close(self) -> None:
        for ch in self._robots.values():
            for c in ch.values():
                c.close()
        self.tf.close()

    # -- one frame ------------------------------------------------------------------------------
    def publish(self, changes: Changes, now: Optional[float] = None) -> None:
        now = time.monotonic() if now is None else now
        for name, tf in changes.tfs:
            self._map_odom[name] = (tf.x, tf.y, tf.theta)
        transforms = []
        tf_watched = self._watched(self.tf)
        for name, p in changes.poses:
            ch = self._channels(name)
            if tf_watched:
                transforms.extend(self._transforms(name, p))
            frame = f"{name}/{p.frame_id}"
            if self._watched(ch["pose"]):
                self._log(ch["pose"], _fm().PoseInFrame(timestamp=_stamp(p.stamp), frame_id=frame,
                                                  pose=_pose(p.x, p.y, p.theta)))
            if self._watched(ch["odometry"]):
                self._log(ch["odometry"], self._odometry(name, p))
            if now - self._trajectory_at.get(name, -math.inf) >= TRAJECTORY_EVERY and \
                    self._watched(ch["trajectory"]):
                self._trajectory_at[name] = now
                trail = self.state.trail_of(name)
                if len(trail) > MAX_TRAJECTORY_POSES:  # evenly thinned, the newest kept
                    step = math.ceil(len(trail) / MAX_TRAJECTORY_POSES)
                    trail = trail[::-1][::step][::-1]
                self._log(ch["trajectory"], _fm().PosesInFrame(timestamp=_stamp(p.stamp), frame_id=frame,
                                                               poses=[_pose(x, y, 0.0) for x, y in trail]))
        if transforms and self._watched(self.tf):
            self._log(self.tf, _fm().FrameTransforms(transforms=transforms))
        for layer in changes.maps:
            self._map(layer)
        for name, seg in changes.loops:
            self._loops(name, seg)

    def _transforms(self, name: str, p: PoseSample) -> list:
        fm = _fm()
        m_o = self._map_odom.get(name, (0.0, 0.0, 0.0))
        base = (p.x, p.y, p.theta)
        o_b = _odom_to_base(m_o, base) if p.frame_id == "map" else base
        stamp = _stamp(p.stamp)
        return [fm.FrameTransform(timestamp=stamp, parent_frame_id=f"{name}/map", child_frame_id=f"{name}/odom",
                                  translation=fm.Vector3(x=float(m_o[0]), y=float(m_o[1]), z=0.0),
                                  rotation=_quat(float(m_o[2]))),
                fm.FrameTransform(timestamp=stamp, parent_frame_id=f"{name}/odom", child_frame_id=f"{name}/base_link",
                                  translation=fm.Vector3(x=float(o_b[0]), y=float(o_b[1]), z=0.0),
                                  rotation=_quat(float(o_b[2])))]

    @staticmethod
    def _odometry(name: str, p: PoseSample):
        c = p.covariance  # 3x3 row-major [x, y, theta] -> 6x6 [x, y, z, roll, pitch, yaw]
        cov6 = [0.0] * 36
        for i, a in enumerate((0, 1, 5)):
            for j, b in enumerate((0, 1, 5)):
                cov6[6 * a + b] = float(c[3 * i + j])
        return _fm().Odometry(timestamp=_stamp(p.stamp), frame_id=f"{name}/{p.frame_id}",
                              body_frame_id=f"{name}/base_link", pose=_pose(p.x, p.y, p.theta), pose_covariance=cov6)

    def _map(self, m: MapLayer) -> None:
        from foxglove.messages import Grid, PackedElementField, PackedElementFieldNumericType, Vector2  # noqa: PLC0415

        ch = self._channels(m.robot)
        if self._watched(ch["map"]):
            cells = np.ascontiguousarray(m.cells)
            kind = {np.dtype(np.int8): PackedElementFieldNumericType.Int8,
                    np.dtype(np.uint8): PackedElementFieldNumericType.Uint8,
                    np.dtype(np.int16): PackedElementFieldNumericType.Int16}[cells.dtype]
            name = {"occupancy": "occupancy", "traversability": "traversability", "cloud": "height_cm"}[m.kind]
            self._log(ch["map"], Grid(
                timestamp=_stamp(time.time()), frame_id=f"{m.robot}/map", pose=_pose(m.origin[0], m.origin[1], 0.0),
                column_count=m.width, cell_size=Vector2(x=m.resolution, y=m.resolution),
                row_stride=m.width * cells.itemsize, cell_stride=cells.itemsize,
                fields=[PackedElementField(name=name, offset=0, type=kind)], data=cells.tobytes()))
        if m.points is not None:
            cloud = self._cloud_channel(m.robot)
            if self._watched(cloud):
                from foxglove.messages import PointCloud  # noqa: PLC0415

                f32 = PackedElementFieldNumericType.Float32
                self._log(cloud, PointCloud(
                    timestamp=_stamp(time.time()), frame_id=f"{m.robot}/map", pose=_pose(0.0, 0.0, 0.0),
                    point_stride=12, fields=[PackedElementField(name=a, offset=4 * i, type=f32)
                                             for i, a in enumerate("xyz")],
                    data=np.ascontiguousarray(m.points, "<f4").tobytes()))

    def _loops(self, name: str, seg: np.ndarray) -> None:
        from foxglove.messages import (Color, LinePrimitive, LinePrimitiveLineType, Point3,  # noqa: PLC0415
                                       SceneEntity, SceneUpdate)

        ch = self._channels(name)
        if not self._watched(ch["loops"]):
            return
        pts = [Point3(x=float(a), y=float(b), z=0.05) for a, b in np.asarray(seg, float).reshape(-1, 2)]
        line = LinePrimitive(type=LinePrimitiveLineType.LineList, pose=_pose(0.0, 0.0, 0.0), thickness=2.0,
                             scale_invariant=True, points=pts, color=Color(r=0.25, g=0.85, b=0.45, a=0.8))
        self._log(ch["loops"], SceneUpdate(entities=[SceneEntity(
            timestamp=_stamp(time.time()), frame_id=f"{name}/map", id="loop_closures", lines=[line])]))
