"""Logs whose odometry is dense (50 Hz wheels: 10-60 ODOM lines per scan) get every scan
through a real service: the replay paces odometry by the scans' acks, and the service thins
what a robot sends faster than it is processed instead of refusing it (the held-out archive
lost up to 488 of 488 scans to backpressure)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from formats.carmen import read_carmen
from service.replay import replay_carmen
from client.session import loopback_pair, open_session
from service.server import ZenlocService
from tests.test_carmen import FRONT, compose, odom_line, old_line, write

pytestmark = pytest.mark.integration


def _dense_log(path, scans: int, odom_per_scan: int):
    """A robot driving a slow circle in the test room, a 361-beam scan every 0.2 s and
    ``odom_per_scan`` ODOM lines between two scans."""
    lines = ["# dense odometry"]
    t = 1.0e9
    for k in range(scans):
        for j in range(odom_per_scan):
            s = k + j / odom_per_scan
            robot = (1.5 * math.cos(0.02 * s) - 1.0, 1.5 * math.sin(0.02 * s), 0.02 * s + math.pi / 2)
            lines.append(odom_line(robot, f"{t + 0.2 * s:.6f}"))
        robot = (1.5 * math.cos(0.02 * k) - 1.0, 1.5 * math.sin(0.02 * k), 0.02 * k + math.pi / 2)
        line, _ = old_line("FLASER", robot, FRONT, 361, -90.0, 0.5, f"{t + 0.2 * k + 0.001:.6f}")
        lines.append(line)
    return write(path, lines)


@pytest.mark.parametrize("odom_per_scan", [60])
def test_dense_odometry_gets_every_scan_through(tmp_path, odom_per_scan):
    log = read_carmen(_dense_log(tmp_path / "dense.clf", scans=40, odom_per_scan=odom_per_scan))
    assert len(log.scans) == 40 and len(log.odometry) == 40 * odom_per_scan
    service_settings, robot_settings = loopback_pair()
    with ZenlocService(service_settings, max_queue=64) as service, open_session(robot_settings) as session:
        result = replay_carmen(session, "dense", log, timeout=60)
        status = service.robot_status("dense")
    assert result.scans_acked == result.scans_total == 40 and result.scans_refused == 0
    assert result.errors == [] and status.odom_rejected == 0 and status.scans_rejected == 0
    assert status.odom_received == result.odom_sent == 40 * odom_per_scan
    # the robot went round 0.8 rad of its circle: the map says so within a few cm
    truth = np.array([compose((1.5 * math.cos(0.02 * k) - 1.0, 1.5 * math.sin(0.02 * k),
                               0.02 * k + math.pi / 2), (0, 0, 0)) for k in range(40)])
    err = np.hypot(*(result.poses[:, :2] - truth[:, :2]).T)
    assert err.max() < 0.05
