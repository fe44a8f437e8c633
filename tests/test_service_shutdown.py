"""Clean shutdown: workers stop (drained or discarded, with a log line), everything is
undeclared, sessions close, and the process exits without hanging."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from proto import keys, wire
from proto.models import PoseEstimate2D, ServiceStatus
from client.robot import query_one
from client.session import ZenohSettings, free_port, open_session
from tests.test_service_support import harness, odom, slow_for_some, wait_until  # noqa: F401

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(90)


def _python(code: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def test_embedding_process_exits_cleanly_with_process_workers():
    done = _python("""
        import time
        from proto import keys, wire
        from client.robot import wait_for_service
        from service.server import ZenlocService
        from client.session import loopback_pair, open_session
        from tests.test_service_support import Collector, odom, scan

        a, b = loopback_pair()
        with ZenlocService(a) as service, open_session(b) as client:
            wait_for_service(client)
            acks = Collector(client, keys.ack("r2"))     # deliberately left declared
            for robot in ("r1", "r2"):
                client.put(keys.odom(robot), wire.encode(odom(0)))
                client.put(keys.scan(robot, "laser"), wire.encode(scan(1)))
            acks.wait_count(1, timeout=30)
            pids = [r.backend.proc.pid for r in service._robots.values()]
            for i in range(2, 50):                      # still queued at exit
                client.put(keys.odom("r1"), wire.encode(odom(i)))
        print("PIDS", *pids)
    """)
    assert done.returncode == 0, done.stderr
    pids = [int(p) for p in done.stdout.split("PIDS")[1].split()]
    assert len(pids) == 2
    for pid in pids:  # the pipeline processes are gone too
        assert wait_until(lambda: not _alive(pid), timeout=5), pid


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_zenloc_serve_stops_on_sigterm(tmp_path):
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "service", "serve", "--listen", f"tcp/127.0.0.1:{port}",
                             "--status-every", "0.5"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        with open_session(ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"])) as client:
            assert wait_until(lambda: _status(client) is not None, timeout=20)
            client.put(keys.odom("r1"), wire.encode(odom(0)))
            assert wait_until(lambda: _pose(client) is not None, timeout=20)
        time.sleep(0.6)  # at least one status line
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "SIGTERM received" in err and "robot r1: odom 1" in err and "zenloc service stopped" in err


def _status(client):
    try:
        return query_one(client, keys.status(), ServiceStatus, timeout=1.0)
    except Exception:
        return None


def _pose(client):
    try:
        return query_one(client, keys.pose("r1"), PoseEstimate2D, timeout=1.0)
    except Exception:
        return None


def test_stop_discards_queued_messages_with_a_log_line(harness, caplog):
    h = harness(pipeline_factory=slow_for_some)
    poses = h.collect(keys.pose("slow1"), PoseEstimate2D)
    errors = h.errors("slow1")
    for i in range(20):
        h.send("slow1", odom(i))
    assert wait_until(lambda: "slow1" in h.service.robots and
                      h.service.robot_status("slow1").odom_received == 20)
    t0 = time.monotonic()
    with caplog.at_level(logging.INFO, logger="zenloc.service"):
        h.service.stop()
    assert time.monotonic() - t0 < 2.0
    assert any("discarding" in r.getMessage() and "slow1" in r.getMessage() for r in caplog.records)
    # and not silently: every discarded message got its error reply
    discarded = errors.wait_count(1, timeout=2)
    assert all(e.code == "unavailable" for e in discarded)
    assert wait_until(lambda: len(poses.snapshot()) + len(errors.snapshot()) == 20, timeout=2)


def test_stop_can_drain_the_queues(harness):
    h = harness(pipeline_factory=slow_for_some)
    poses = h.collect(keys.pose("slow1"), PoseEstimate2D)
    for i in range(10):
        h.send("slow1", odom(i))
    assert wait_until(lambda: "slow1" in h.service.robots and
                      h.service.robot_status("slow1").odom_received == 10)
    h.service.stop(drain=True)
    assert h.service.robot_status("slow1").queue_depth == 0
    assert wait_until(lambda: len(poses.snapshot()) == 10, timeout=2)  # all processed and published


def test_trajectory_query_pending_at_stop_is_answered(harness):
    h = harness(pipeline_factory=slow_for_some)
    for i in range(10):
        h.send("slow1", odom(i))
    assert wait_until(lambda: "slow1" in h.service.robots)
    t0 = time.monotonic()
    replies = h.client.get(keys.trajectory("slow1"), timeout=10)
    h.service.stop()
    got = list(replies)
    assert time.monotonic() - t0 < 5.0
    assert len(got) == 1 and got[0].ok is not None  # answered (an empty trajectory), not timed out
