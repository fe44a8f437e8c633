"""Valid sample messages shared by the proto tests (import from tests.test_proto_samples)."""

from __future__ import annotations

import numpy as np

from proto import (
    ErrorReply,
    ExploreTarget,
    LoopClosures2D,
    MapRevision,
    LaserScan2D,
    LineLaserScanner,
    MapQuery,
    Path2D,
    PlanQuery,
    TraversabilityMap,
    TurntableFrame,
    Odometry2D,
    Pose2D,
    Pose3D,
    PoseEstimate2D,
    Transform2D,
    PoseQuery,
    RelocalizeQuery,
    RelocalizeResult2D,
    RobotStatus,
    ScanAck,
    ServiceStatus,
    SpinningSweep,
    Trajectory2D,
)

COV = np.array([[0.04, 0.001, 0.0], [0.001, 0.05, 0.002], [0.0, 0.002, 0.01]])


def scan_kwargs(n: int = 1081, **over):
    kw = dict(
        stamp=976052883.08,
        seq=7,
        frame_id="front_laser",
        mount=Pose2D(x=0.2, y=0.0, theta=0.01),
        angle_min=-3 * np.pi / 4,
        angle_increment=min(1.5 * np.pi / max(n - 1, 1), 0.01),
        range_min=0.02,
        range_max=30.0,
        ranges=np.linspace(0.0, 40.0, n, dtype=np.float32),
    )
    kw.update(over)
    return kw


def sweep_kwargs(lines: int = 6, beams: int = 32, **over):
    """A small valid SpinningSweep (the real sensor: 60 x 1081), tilted 20 deg like the seed's robot."""
    t = 976052883.0 + np.arange(1, lines + 1) * (1.4 / 60)
    kw = dict(
        stamp=float(t[-1]),
        seq=3,
        mount=Pose3D(x=0.1, z=1.0, pitch=np.radians(20.0)),
        angle_min=-3 * np.pi / 4,
        angle_increment=min(1.5 * np.pi / max(beams - 1, 1), 0.2),
        range_min=0.1,
        range_max=30.0,
        line_angles=np.arange(lines) * (np.pi / 60),
        line_stamps=t,
        ranges=np.linspace(0.0, 35.0, lines * beams, dtype=np.float32).reshape(lines, beams),
    )
    kw.update(over)
    return kw


def frame_kwargs(image=False, **over):
    """A small valid TurntableFrame: stripes by default, or an RGB / gray image."""
    sc = LineLaserScanner(pu=64, pv=48)
    kw = dict(stamp=100.0, seq=3, scan_id=1, step=2, steps=320, turntable_angle=0.02, scanner=sc)
    if image:
        shape = (48, 64, 3) if image is True else (48, 64)
        kw["image"] = (np.arange(np.prod(shape)) % 251).astype(np.uint8).reshape(shape)
    else:
        rows = np.arange(0, 48, 8, dtype=np.float32)
        kw.update(stripe_rows=rows, stripe_columns=np.linspace(10.5, 40.25, rows.size, dtype=np.float32),
                  stripe_peaks=np.full(rows.size, 180.0, np.float32))
    kw.update(over)
    return kw


def pose_estimate(**over):
    kw = dict(stamp=976052883.1, x=1.5, y=-2.0, theta=0.3, covariance=COV, source="fused")
    kw.update(over)
    return PoseEstimate2D(**kw)


def samples() -> dict[str, object]:
    """One or more instances of every model, keyed by a readable id."""
    n = 500
    t = np.linspace(100.0, 150.0, n)
    return {
        "pose2d": Pose2D(x=1.0, y=-2.5, theta=3.5),
        "pose2d_default": Pose2D(),
        "pose3d": Pose3D(x=0.1, y=-0.2, z=1.0, roll=0.01, pitch=0.35, yaw=-2.0),
        "pose3d_default": Pose3D(),
        "sweep": SpinningSweep(**sweep_kwargs()),
        "sweep_1x1": SpinningSweep(**sweep_kwargs(lines=1, beams=1, laser=Pose3D(y=0.02, yaw=0.1))),
        "scan": LaserScan2D(**scan_kwargs()),
        "scan_1beam": LaserScan2D(**scan_kwargs(n=1)),
        "scan_reversed": LaserScan2D(**scan_kwargs(angle_min=2.3, angle_increment=-0.004)),
        "odom_min": Odometry2D(stamp=1.5, x=0.0, y=0.0, theta=0.0),
        "odom_full": Odometry2D(stamp=1.5, x=1.0, y=2.0, theta=-0.5, covariance=COV, vx=0.5, vy=0.0, omega=-0.1),
        "pose_estimate": pose_estimate(),
        "pose_estimate_graph": pose_estimate(source="graph", frame_id="map2", child_frame_id="base"),
        "trajectory": Trajectory2D(robot="r1", stamps=t, poses=np.c_[np.cos(t), np.sin(t), t * 0.01]),
        "trajectory_empty": Trajectory2D(robot="r1", stamps=[], poses=[]),
        "ack": ScanAck(seq=7, stamp=976052883.08, accepted=True, pose=pose_estimate(), processing_ms=3.25),
        "ack_rejected": ScanAck(seq=8, stamp=976052883.2, accepted=False, processing_ms=0.0),
        "error": ErrorReply(code="time_backwards", message="odom stamp went back 0.2 s", key="zenloc/r1/odom", stamp=1.7e9, seq=None),
        "error_seq": ErrorReply(code="validation", message="x" * 2000, key="zenloc/r1/scan/front", stamp=1.7e9, seq=12),
        "robot_status": RobotStatus(name="r1", scans_received=10, scans_processed=9, last_stamp=12.5, errors_by_code={"decode": 1}),
        "service_status": ServiceStatus(
            version="0.1.0",
            uptime_s=12.5,
            robots=[RobotStatus(name="r1", keyframes=4), RobotStatus(name="r2", queue_depth=3)],
        ),
        "service_status_empty": ServiceStatus(version="0.1.0", uptime_s=0.0),
        "pose_query": PoseQuery(stamp=976052883.08),
        "pose_query_latest": PoseQuery(),
        "relocalize_query": RelocalizeQuery(x=1.0, y=-2.0, theta=0.5, sigma_xy=0.5, sigma_theta=0.2),
        "relocalize_query_map": RelocalizeQuery(),
        "relocalize_found": RelocalizeResult2D(success=True, pose=pose_estimate(source="relocalize"), score=0.8,
                                               confidence=0.4, reason="ok", seconds=0.7, candidates=3),
        "relocalize_failed": RelocalizeResult2D(success=False, score=0.2, confidence=0.0,
                                                reason="no hypothesis fits", seconds=1.2),
        "robot_status_restoring": RobotStatus(name="r1", restoring=True, last_scan_stamp=10.0),
        "scanner": LineLaserScanner(),
        "scanner_small": LineLaserScanner(pu=243, pv=324, laser_colour="green", mount_height=0.2),
        "frame_stripes": TurntableFrame(**frame_kwargs()),
        "frame_image": TurntableFrame(**frame_kwargs(image=True)),
        "frame_gray": TurntableFrame(**frame_kwargs(image="gray")),
        "grid": TraversabilityMap(robot="r1", stamp=12.0, origin_x=-2.0, origin_y=-1.5, resolution=0.05,
                                  cells=np.arange(12, dtype=np.uint8).reshape(3, 4) % 8, scans=2, points=1000),
        "plan_query": PlanQuery(x=1.5, y=-0.5),
        "path": Path2D(robot="r1", stamp=3.0, success=True, reason="ok", start=Pose2D(), goal=Pose2D(x=1.0),
                       points=[[0.0, 0.0], [0.5, 0.05], [1.0, 0.0]], length=1.01),
        "path_none": Path2D(robot="r1", stamp=3.0, success=False, reason="goal is not reachable"),
        "explore": ExploreTarget(robot="r1", stamp=3.0, done=False, target=Pose2D(x=1.0, y=2.0), frontier_cells=40,
                                 frontier_centroid=Pose2D(x=1.5, y=2.5)),
        "explore_done": ExploreTarget(robot="r1", stamp=3.0, done=True),
        "map_query": MapQuery(format="png"),
        "map_to_odom": Transform2D(stamp=976052883.1, x=0.2, y=-0.1, theta=0.01),
        "map_revision": MapRevision(robot="r1", stamp=976052883.1, revision=7, keyframes=40, loop_closures_accepted=3),
        "loops": LoopClosures2D(robot="r1", stamp=976052883.1, revision=7, segments=np.arange(12.0).reshape(3, 4)),
        "loops_none": LoopClosures2D(robot="r1", stamp=0.0),
    }


def test_samples_cover_every_wire_type():
    from proto import TYPE_IDS

    assert {type(m) for m in samples().values()} == set(TYPE_IDS)
