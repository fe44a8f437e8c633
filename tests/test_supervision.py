"""Supervision within a host: a robot whose pipeline process is killed (kill -9) gets another at
once, restored from the store (SQLite and PostgreSQL), and nothing acknowledged is lost: once
while idle, once in the middle of a stream (the scan it died under is tried again, or acked
when the store already held it). Real zenoh on loopback, real 2D-laser pipelines."""

from __future__ import annotations

import os
import signal

import pytest

from proto import keys
from proto.models import ScanAck, Trajectory2D
from tests.test_service_support import harness, odom, scan, status_of, wait_until  # noqa: F401 (fixture)

pytestmark = [pytest.mark.timeout(120), pytest.mark.integration]


def _move(i: int):
    """Odometry and a scan of a robot driving through the room at 0.25 m/s."""
    x = 0.025 * i
    return odom(2 * i, x=x), scan(2 * i + 1, seq=i, x=x)


def _kill(h, robot: str) -> int:
    proc = h.service._robots[robot].backend.proc
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(5)
    return proc.pid


def _restarted(h, robot: str, n: int, timeout: float = 30.0):
    assert wait_until(lambda: (lambda st: st.worker_restarts >= n and not st.restoring)(
        h.service.robot_status(robot)), timeout, period=0.05), h.service.robot_status(robot)
    return status_of(h, robot)


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_a_killed_pipeline_process_restarts_from_the_store_and_loses_nothing(harness, tmp_path, request, backend):
    store = str(tmp_path / "store") if backend == "sqlite" else request.getfixturevalue("pg_url")
    h = harness(workers="process", store=store)
    acks = h.collect(keys.ack("r"), ScanAck)
    errors = h.errors("r")
    for i in range(12):
        for m in _move(i):
            h.send("r", m)
    acks.wait_count(12, timeout=60)
    assert h.service.wait_idle(10)
    before = status_of(h, "r")
    newest = max(a.stamp for a in acks.snapshot() if a.accepted)

    pid = _kill(h, "r")          # idle: the supervisor notices, with no message to find out
    st = _restarted(h, "r", 1)
    assert h.service._robots["r"].backend.proc.pid != pid
    # restored from the store before anything was resent: every acknowledged scan is there
    assert st.last_scan_stamp is not None and st.last_scan_stamp >= newest
    assert st.scans_processed == before.scans_processed == 12 and st.keyframes == before.keyframes

    for i in range(12, 30):       # and once more, in the middle of a stream
        for m in _move(i):
            h.send("r", m)
    acks.wait_count(15, timeout=60)
    _kill(h, "r")
    got = acks.wait_count(30, timeout=90)
    st = _restarted(h, "r", 2)
    assert h.service.wait_idle(30)
    assert [a.seq for a in got] == list(range(30)) and all(a.accepted for a in got), \
        [(a.seq, a.accepted) for a in got if not a.accepted]
    assert errors.snapshot() == []
    ok, traj = h.get_one(keys.trajectory("r"), timeout=10)
    assert ok and isinstance(traj, Trajectory2D)
    held = {round(s, 6) for s in traj.stamps}
    assert {round(a.stamp, 6) for a in got} <= held and len(traj.stamps) == 30
    st = status_of(h, "r")
    assert st.worker_restarts == 2 and st.scans_processed == 30


def test_a_resent_scan_is_acked_not_processed_twice(harness):
    """A robot whose ack was lost (its session closed) sends its last scan again: acked, not
    added twice; another scan with the same stamp but its own seq is a scan of its own."""
    h = harness()
    acks = h.collect(keys.ack("r"), ScanAck)
    h.send("r", odom(0))
    h.send("r", scan(1, seq=1))
    h.send("r", scan(1, seq=1))       # the same again
    h.send("r", scan(1, seq=2))       # a log's second scan at that stamp
    got = acks.wait_count(3, timeout=30)
    assert [(a.seq, a.accepted) for a in got] == [(1, True), (1, True), (2, True)]
    h.idle(10, r=4)
    assert status_of(h, "r").scans_processed == 2
    ok, traj = h.get_one(keys.trajectory("r"), timeout=10)
    assert ok and len(traj.stamps) == 2
