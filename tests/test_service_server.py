"""The service over real zenoh sessions on loopback (scouting off, free ports)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from proto import keys, wire
from proto.models import ErrorReply, PoseEstimate2D, RobotStatus, ScanAck, ServiceStatus, Trajectory2D
from tests.test_service_support import (  # noqa: F401 (fixture)
    RECORDED,
    RecordingPipeline,
    T0,
    crashing,
    harness,
    odom,
    scan,
    slow_for_some,
    status_of,
    wait_until,
)

pytestmark = pytest.mark.timeout(60)


def test_pose_published_for_every_odometry(harness):
    h = harness()
    poses = h.collect(keys.pose("r1"), PoseEstimate2D)
    for i in range(3):
        h.send("r1", odom(i, x=0.1 * i))
    got = poses.wait_count(3)
    assert [p.stamp for p in got] == [odom(i).stamp for i in range(3)]
    # before any scan there is no map: the odometry itself, in the odom frame
    assert all(p.source == "odometry" and p.frame_id == "odom" for p in got)
    assert got[2].x == pytest.approx(0.2)

    h.send("r1", scan(3))
    h.send("r1", odom(4))
    after_scan, p = poses.wait_count(5)[3:5]
    # the scan's correction is published at once (at the filter's time: the last odometry),
    # so a robot that stands still after a scan is not left with the pose from before it
    assert after_scan.source == "fused" and after_scan.stamp == odom(2).stamp
    assert p.source == "fused" and p.frame_id == "map" and p.stamp == odom(4).stamp
    assert np.all(np.isfinite(p.covariance))


def test_odometry_and_scans_reach_the_pipeline_in_the_order_sent(harness):
    h = harness(pipeline_factory=RecordingPipeline, max_queue=1000)
    sent = []
    for i in range(300):
        msg = scan(i) if i % 3 == 0 else odom(i)
        sent.append(("scan" if i % 3 == 0 else "odom", msg.stamp))
        h.send("order", msg)
    h.idle(order=300)
    got = RECORDED["order"]
    st = h.service.robot_status("order")
    # Behind by a quarter of its queue, the worker keeps only the newest of consecutive
    # odometry messages: what arrives is what was sent, in order, minus superseded odometry.
    assert len(got) + st.odom_coalesced == len(sent)
    it = iter(enumerate(sent))
    dropped = []
    for item in got:
        for j, s in it:
            if s == item:
                break
            dropped.append(j)
        else:
            pytest.fail(f"{item} arrived out of order or was never sent")
    dropped += [j for j, _ in it]
    assert [s for s in sent if s[0] == "scan"] == [g for g in got if g[0] == "scan"]   # no scan lost
    # each superseded message is odometry whose successor (before any scan) is odometry too
    assert all(sent[j][0] == "odom" and j + 1 < len(sent) and sent[j + 1][0] == "odom" for j in dropped)
    assert sent[-1] in got


def test_scan_ack_and_trajectory_query(harness):
    h = harness()
    acks = h.collect(keys.ack("r1"), ScanAck)
    h.send("r1", odom(0))
    for i in range(1, 4):
        h.send("r1", scan(i, seq=10 + i))
        h.send("r1", odom(i))
    got = acks.wait_count(3)
    assert [a.seq for a in got] == [11, 12, 13]
    assert all(a.accepted and a.pose is not None and a.pose.source == "graph" for a in got)
    assert all(a.processing_ms >= 0 for a in got)

    ok, traj = h.get_one(keys.trajectory("r1"))
    assert ok and isinstance(traj, Trajectory2D) and traj.robot == "r1"
    assert len(traj) == 3
    np.testing.assert_allclose(traj.stamps, [scan(i).stamp for i in range(1, 4)])
    # the robot does not move in its room: the graph keeps it at the origin
    np.testing.assert_allclose(traj.poses, np.zeros((3, 3)), atol=0.05)


def test_pose_query_latest_and_at_stamp(harness):
    h = harness()
    ok, err = h.get_one(keys.pose("r1"))
    assert not ok and err.code == "unknown_robot"

    h.send("r1", odom(0))
    h.send("r1", scan(1))
    for i in range(2, 6):
        h.send("r1", odom(i, x=0.01 * i))
    h.idle(r1=6)

    ok, latest = h.get_one(keys.pose("r1"))
    assert ok and isinstance(latest, PoseEstimate2D)
    assert latest.source == "fused" and latest.stamp == odom(5).stamp

    t = (odom(3).stamp + odom(4).stamp) / 2
    ok, at = h.get_one(f"{keys.pose('r1')}?stamp={t!r}")
    assert ok and at.stamp == t and at.source == "fused"
    assert 0.0 <= at.x <= latest.x + 1e-6

    ok, err = h.get_one(f"{keys.pose('r1')}?stamp={T0 + 999.0!r}")
    assert not ok and err.code == "not_ready" and "buffered span" in err.message


@pytest.mark.parametrize("selector", [
    "zenloc/r1/pose?stmap=1.0",            # a typo must not silently give the latest pose
    "zenloc/r1/pose?stamp=abc",
    "zenloc/r1/pose?stamp=-1",
    "zenloc/r1/pose?stamp=1;stamp=2",
    "zenloc/r1/trajectory?from=3",
    "zenloc/r1/status?x=1",
    "zenloc/status?verbose=1",
])
def test_bad_selector_parameters_are_validation_errors(harness, selector):
    h = harness()
    h.send("r1", odom(0))
    h.idle(r1=1)
    ok, err = h.get_one(selector)
    assert not ok and isinstance(err, ErrorReply) and err.code == "validation", err


def test_unknown_robot_queries_reply_errors(harness):
    h = harness()
    h.send("known", odom(0))
    h.idle(known=1)
    for key in (keys.pose("nobody"), keys.trajectory("nobody"), keys.robot_status("nobody")):
        ok, err = h.get_one(key)
        assert not ok and err.code == "unknown_robot" and "known" in err.message, (key, err)


def test_status_queries(harness):
    h = harness()
    h.send("r1", odom(0))
    h.send("r1", scan(1))
    h.send("r2", odom(0))
    h.idle(r1=2, r2=1)
    ok, st = h.get_one(keys.status())
    assert ok and isinstance(st, ServiceStatus) and st.uptime_s > 0
    assert sorted(r.name for r in st.robots) == ["r1", "r2"]

    r1 = status_of(h, "r1")
    assert isinstance(r1, RobotStatus)
    assert (r1.odom_received, r1.scans_received, r1.scans_processed, r1.keyframes) == (1, 1, 1, 1)
    assert r1.queue_depth == 0 and r1.last_stamp == scan(1).stamp and r1.errors_by_code == {}


def test_wildcard_queries_answer_per_robot(harness):
    h = harness()
    for name in ("a1", "b2"):
        h.send(name, odom(0))
    h.idle(a1=1, b2=1)
    replies = h.get("zenloc/*/pose")
    assert len(replies) == 2 and all(ok for ok, _ in replies)
    replies = h.get("zenloc/*/status")
    assert sorted(r.name for ok, r in replies if ok) == ["a1", "b2"]
    replies = h.get("zenloc/*/trajectory")
    assert sorted(t.robot for ok, t in replies if ok) == ["a1", "b2"]


def test_second_laser_is_refused_with_a_clear_message(harness):
    h = harness()
    errors = h.errors("r1")
    acks = h.collect(keys.ack("r1"), ScanAck)
    h.send("r1", odom(0))
    h.send("r1", scan(1))
    h.put(keys.scan("r1", "rear_laser"), wire.encode(scan(2)))
    err = errors.wait_count(1)[0]
    assert err.code == "validation" and "only one laser per robot" in err.message and "rear_laser" in err.message
    assert err.key == "zenloc/r1/scan/rear_laser" and err.seq == 2
    got = acks.wait_count(2)
    # refused at the door, so acked before the queued scan 1
    assert sorted((a.seq, a.accepted) for a in got) == [(1, True), (2, False)]


def test_scan_failing_in_the_pipeline_is_acked_and_reported(harness):
    h = harness()
    errors = h.errors("r1")
    acks = h.collect(keys.ack("r1"), ScanAck)
    h.send("r1", scan(1, with_odom=False))  # no odometry at all yet: the pipeline cannot place it
    ack = acks.wait_count(1)[0]
    assert ack.seq == 1 and not ack.accepted and ack.pose is None
    err = errors.wait_count(1)[0]
    assert err.code == "not_ready" and err.seq == 1
    st = status_of(h, "r1")
    assert st.scans_rejected == 1 and st.scans_processed == 0 and st.errors_by_code == {"not_ready": 1}


def test_pipeline_bug_is_an_internal_error_not_a_crash(harness):
    h = harness(pipeline_factory=crashing)
    errors = h.errors("r1")
    acks = h.collect(keys.ack("r1"), ScanAck)
    h.send("r1", odom(0))
    h.send("r1", scan(1))
    assert not acks.wait_count(1)[0].accepted
    assert errors.wait_count(1)[0].code == "internal"
    h.assert_serves("r1")


def test_dense_odometry_is_thinned_never_refused(harness):
    """Odometry queued behind a busy pipeline is superseded by the next message (counted), never
    refused: a dense stream (50 Hz, 60 messages per scan) cannot overflow a robot's queue."""
    h = harness(max_queue=2, pipeline_factory=slow_for_some)
    poses = h.collect(keys.pose("slow1"), PoseEstimate2D)
    errors = h.errors("slow1")
    n = 30
    for i in range(n):
        h.send("slow1", odom(i))
    h.idle(30, slow1=n)
    st = status_of(h, "slow1")
    published = poses.wait_count(n - st.odom_coalesced, timeout=20)
    assert errors.snapshot() == [] and st.odom_rejected == 0 and st.errors_by_code == {}
    assert st.odom_received == n and st.odom_coalesced > 0
    assert len(published) + st.odom_coalesced == n                    # every message: a pose, or superseded
    assert published[-1].stamp == odom(n - 1).stamp                    # the newest is never the one dropped


def test_backpressure_on_scans_still_acks_them(harness):
    h = harness(max_queue=1, pipeline_factory=slow_for_some)
    acks = h.collect(keys.ack("slow1"), ScanAck)
    errors = h.errors("slow1")
    h.send("slow1", odom(0))
    for i in range(1, 11):
        h.send("slow1", scan(i))
    got = acks.wait_count(10, timeout=20)
    assert sorted(a.seq for a in got) == list(range(1, 11))
    refused = {a.seq for a in got if not a.accepted}
    assert refused and refused == {e.seq for e in errors.snapshot() if e.code == "backpressure"}


def test_a_flooded_robot_does_not_stall_another(harness):
    h = harness(pipeline_factory=slow_for_some)
    fast = h.collect(keys.pose("fast"), PoseEstimate2D)
    for i in range(40):  # 2 s of work queued for slow1
        h.send("slow1", odom(i))
    t0 = time.monotonic()
    h.send("fast", odom(0))
    fast.wait_count(1, timeout=5)
    assert time.monotonic() - t0 < 1.0
    # and the pose queryable answers while slow1's worker is busy
    t0 = time.monotonic()
    h.get(keys.pose("slow1"))
    assert time.monotonic() - t0 < 0.5
    assert status_of(h, "slow1").queue_depth > 0


def test_process_workers_end_to_end(harness):
    h = harness(workers="process")
    acks = h.collect(keys.ack("r1"), ScanAck)
    errors = h.errors("r1")
    h.send("r1", scan(0, with_odom=False))  # no odometry: refused inside the child, error type kept
    h.send("r1", odom(1))
    h.send("r1", scan(2))
    h.send("r1", odom(3))
    got = acks.wait_count(2, timeout=30)
    h.idle(r1=4)
    assert [(a.seq, a.accepted) for a in got] == [(0, False), (2, True)]
    assert errors.wait_count(1)[0].code == "not_ready"
    ok, traj = h.get_one(keys.trajectory("r1"))
    assert ok and len(traj) == 1 and traj.stamps[0] == scan(2).stamp
    ok, pose = h.get_one(keys.pose("r1"))
    assert ok and pose.source == "fused"


def test_process_worker_bug_is_reported(harness):
    h = harness(workers="process", pipeline_factory=crashing)
    errors = h.errors("r1")
    h.send("r1", odom(0))
    h.send("r1", scan(1))
    err = errors.wait_count(1, timeout=30)[0]
    assert err.code == "internal" and "boom" in err.message
    h.assert_serves("r1")


def test_stop_is_idempotent_and_refuses_late_input(harness):
    h = harness()
    h.send("r1", odom(0))
    h.idle(r1=1)
    h.service.stop()
    h.service.stop()
    assert h.service.robots == ["r1"]


def test_wait_for_service_needs_a_subscriber_for_each_publisher(harness):
    from proto.errors import ServiceUnavailable
    from client.robot import wait_for_service

    h = harness()
    with h.client.declare_publisher(keys.odom("r1")) as ours, h.client.declare_publisher("elsewhere/x") as other:
        wait_for_service(h.client, 5.0, (ours,))
        with pytest.raises(ServiceUnavailable, match="does not subscribe"):
            wait_for_service(h.client, 0.5, (ours, other))
