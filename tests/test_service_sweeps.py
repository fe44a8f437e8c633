"""Spinning-laser sweeps through the service over real zenoh sessions on loopback."""

from __future__ import annotations

import numpy as np
import pytest

from proto import keys, wire
from proto.models import ErrorReply, Odometry2D, PoseEstimate2D, RelocalizeResult2D
from client.robot import query_one
from client.replay import replay_messages
from service.server import ZenlocService
from client.session import loopback_pair, open_session
from tests.sim3d import flat, simulate_drive, simulate_sweep
from tests.test_service_support import scan, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]


def drive_messages(drive):
    msgs = [Odometry2D(stamp=float(t), x=float(p[0]), y=float(p[1]), theta=float(p[2]))
            for t, p in zip(drive.odom_stamps, drive.odom_poses)] + list(drive.sweeps)
    msgs.sort(key=lambda m: (m.stamp, not isinstance(m, Odometry2D)))
    return msgs


def test_a_drive_of_sweeps_through_the_service():
    drive = simulate_drive(flat(0), np.array([(1.2, 1.2), (3.5, 1.2), (3.5, 2.5)]), seed=4)
    service_settings, robot_settings = loopback_pair()
    with ZenlocService(service_settings) as service, open_session(robot_settings) as session:
        res = replay_messages(session, "spinner", drive_messages(drive), sensor="spin", window=2, timeout=60)
        status = service.robot_status("spinner")
        last = drive.odom_stamps[-1]   # odometry after the last sweep is not acked: wait for it
        assert wait_until(lambda: query_one(session, keys.pose("spinner"), PoseEstimate2D).stamp >= last - 1e-6)
        pose = query_one(session, keys.pose("spinner"), PoseEstimate2D)
        # the latest sweep searched on the plane map of those before it: near the truth, or a reason
        t = drive.sweep_truth[-1]
        near = query_one(session, keys.relocalize("spinner") + f"?x={t[0] + 0.3}&y={t[1] - 0.2}&theta={t[2]}"
                         "&sigma_xy=0.5&sigma_theta=0.2", RelocalizeResult2D, timeout=30)
        blind = query_one(session, keys.relocalize("spinner"), RelocalizeResult2D, timeout=30)
    assert res.scans_sent == res.scans_acked == len(drive.sweeps) == status.scans_processed
    assert res.scans_refused == 0 and res.errors == [] and status.keyframes == len(drive.sweeps)
    truth = drive.truth_at(res.stamps)
    err = np.hypot(*(res.poses[:, :2] - truth[:, :2]).T)
    assert np.sqrt(np.mean(err ** 2)) < 0.03
    # the answer to "where am I" is the fused pose at the last odometry, with a real covariance
    assert pose.stamp == pytest.approx(drive.odom_stamps[-1])
    assert np.hypot(*(np.array([pose.x, pose.y]) - drive.truth_at(pose.stamp)[:2])) < 0.05
    assert np.all(np.linalg.eigvalsh(pose.covariance) > 0)
    assert near.success and np.hypot(near.pose.x - t[0], near.pose.y - t[1]) < 0.05, near
    assert near.seconds < 2.0
    if blind.success:     # the flat's rooms look alike: failing is allowed, a wrong answer is not
        assert np.hypot(blind.pose.x - t[0], blind.pose.y - t[1]) < 0.1
    else:
        assert blind.reason


def test_a_2d_robot_sending_a_sweep_gets_a_clear_error():
    service_settings, robot_settings = loopback_pair()
    with ZenlocService(service_settings) as service, open_session(robot_settings) as session:
        errors = []
        sub = session.declare_subscriber(keys.errors("mixed"),
                                         lambda s: errors.append(wire.decode(s.payload.to_bytes(), ErrorReply)))
        try:
            session.put(keys.odom("mixed"), wire.encode(Odometry2D(stamp=1000.0, x=0.0, y=0.0, theta=0.0)))
            session.put(keys.scan("mixed", "laser"), wire.encode(scan(0).model_copy(update={"stamp": 1000.05})))
            assert wait_until(lambda: "mixed" in service.robots and
                              service.robot_status("mixed").scans_processed == 1)
            session.put(keys.odom("mixed"), wire.encode(Odometry2D(stamp=1001.0, x=0.0, y=0.0, theta=0.0)))
            sweep = simulate_sweep(flat(0), (1.2, 1.2, 0.0), t0=1001.0, seq=5)
            session.put(keys.scan("mixed", "laser"), wire.encode(sweep))
            wait_until(lambda: errors)
        finally:
            sub.undeclare()
        st = service.robot_status("mixed")
    assert errors[0].code == "validation" and "sweeps are refused" in errors[0].message and errors[0].seq == 5
    assert st.scans_processed == 1 and st.scans_rejected == 1
