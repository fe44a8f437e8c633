"""The worker pool (service/workers.py): robots share a few worker processes.

A robot is pinned to the least-loaded live worker, and closing its handle drops it from the
worker, not the process; a bad pipeline config fails the pool's first worker, so the
service's start; one robot's exceptions are its own on a shared worker; and a worker killed
with several robots on it (kill -9) brings every one of them back, restored from the store
(SQLite and PostgreSQL), while the robots of the other worker are not touched."""

from __future__ import annotations

import os
import signal

import pytest

from proto import keys
from proto.errors import BadInput, InternalError
from proto.models import ScanAck, Trajectory2D
from service.workers import PipelineSettings, WorkerFailed, WorkerPool
from tests.test_isolation import crash_for_some
from tests.test_service_support import harness, odom, scan, status_of  # noqa: F401 (fixture)
from tests.test_supervision import _move

pytestmark = pytest.mark.timeout(120)


def _explode():
    raise RuntimeError("this does not unpickle")


class Unpickles:
    """Pickles, and fails to unpickle in the worker."""

    def __reduce__(self):
        return _explode, ()


def test_robots_go_to_the_least_loaded_worker_and_a_closed_one_is_dropped_there():
    pool = WorkerPool(2, PipelineSettings()).start()
    try:
        assert pool.wait_ready()["mapping"]["laser"]["matcher"]  # the settings, checked, with the defaults
        handles = [pool.assign(f"r{i}", PipelineSettings()) for i in range(3)]
        assert [h.worker.index for h in handles] == [0, 1, 0]
        for i, h in enumerate(handles):
            out = h.add_odometry(1e6 + i, float(i), 0.0, 0.0)
            assert not out.in_map  # no scan yet: dead reckoning
        assert {w["index"]: w["robots"] for w in pool.info()} == {0: ["r0", "r2"], 1: ["r1"]}
        handles[0].close()
        assert {w["index"]: w["robots"] for w in pool.info()} == {0: ["r2"], 1: ["r1"]}
        assert not handles[0].alive() and handles[2].alive()
        assert pool.assign("r3", PipelineSettings()).worker.index == 0   # 1 and 1: the first
        assert [w.pid for w in pool.live()] == [h.proc.pid for h in handles[:2]]  # the same two processes
        # a request whose args do not pickle here, or do not unpickle there, fails alone
        with pytest.raises(InternalError, match="could not be sent"):
            handles[2].add_odometry(lambda: 0, 0.0, 0.0, 0.0)
        with pytest.raises(WorkerFailed, match="this does not unpickle"):
            handles[2].add_odometry(Unpickles(), 0.0, 0.0, 0.0)
        assert handles[2].alive() and handles[2].add_odometry(1e6 + 9, 0.0, 0.0, 0.0).pose is not None
    finally:
        pool.close()


def test_a_bad_pipeline_config_fails_the_pools_first_worker():
    pool = WorkerPool(1, PipelineSettings(mapping={"laser": {"matcher": "bogus"}})).start()
    try:
        with pytest.raises(BadInput, match="unknown 2D matcher 'bogus'"):
            pool.wait_ready()
    finally:
        pool.close()


def test_one_robots_exceptions_stay_its_own_on_a_shared_worker(harness):
    h = harness(workers="process", pool=1, pipeline_factory=crash_for_some)
    acks = {r: h.collect(keys.ack(r), ScanAck) for r in ("crash1", "good")}
    errors = {r: h.errors(r) for r in ("crash1", "good")}
    for i in range(4):
        for r in ("crash1", "good"):
            h.send(r, odom(2 * i))
            h.send(r, scan(2 * i + 1))
    for r in acks:
        acks[r].wait_count(4, timeout=30)
    assert h.service._robots["crash1"].backend.proc.pid == h.service._robots["good"].backend.proc.pid
    assert all(a.accepted for a in acks["good"].snapshot()) and errors["good"].snapshot() == []
    assert not any(a.accepted for a in acks["crash1"].snapshot())
    assert all(e.code == "internal" and "boom" in e.message for e in errors["crash1"].wait_count(4))
    assert status_of(h, "good").scans_processed == 4 and status_of(h, "good").worker_restarts == 0


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_a_killed_worker_brings_back_all_its_robots_from_the_store(harness, tmp_path, request, backend):
    """Two workers, two robots on each; the first is killed in the middle of their streams:
    both of its robots come back restored (every scan acked, none lost or doubled), the
    other worker's robots are not touched."""
    store = str(tmp_path / "store") if backend == "sqlite" else request.getfixturevalue("pg_url")
    h = harness(workers="process", store=store, pool=2)
    robots = ("a", "b", "c", "d")
    acks = {r: h.collect(keys.ack(r), ScanAck) for r in robots}
    errors = {r: h.errors(r) for r in robots}
    n = 16
    for i in range(6):
        for r in robots:
            for m in _move(i):
                h.send(r, m)
    for r in robots:
        acks[r].wait_count(6, timeout=60)
    by_worker: dict[int, list[str]] = {}
    for r in robots:
        by_worker.setdefault(h.service._robots[r].backend.worker.index, []).append(r)
    assert sorted(map(len, by_worker.values())) == [2, 2], by_worker
    victims, others = by_worker[0], by_worker[1]
    proc = h.service._robots[victims[0]].backend.proc

    for i in range(6, n):    # the rest of the streams, queued; the kill comes in the middle
        for r in robots:
            for m in _move(i):
                h.send(r, m)
    acks[victims[0]].wait_count(8, timeout=60)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(5)
    for r in robots:
        got = acks[r].wait_count(n, timeout=90)
        assert [a.seq for a in got] == list(range(n)) and all(a.accepted for a in got), \
            (r, [(a.seq, a.accepted) for a in got])
    assert h.service.wait_idle(30)
    for r in robots:
        st = status_of(h, r)
        assert st.worker_restarts == (1 if r in victims else 0), (r, st.worker_restarts)
        assert st.scans_processed == n and not st.restoring, (r, st)
        assert errors[r].snapshot() == [], r
        ok, traj = h.get_one(keys.trajectory(r), timeout=10)
        assert ok and isinstance(traj, Trajectory2D) and len(traj.stamps) == n, (r, traj)
    assert h.service.pool.restarts == 1 and len(h.service.pool.live()) == 2
    assert all(h.service._robots[r].backend.proc.pid != proc.pid for r in victims)


@pytest.mark.realdata
def test_a_workers_idle_time_does_its_robots_loop_searches(intel_head):
    """A pool worker answers a keyframe's scan before its loop search, and does the search
    when no request waits: after the last scan, with no request sent, the waiting searches
    (at most loop_lag of them) drain, and their loops are in the robot's counters."""
    import time

    from formats.carmen import OdomRecord
    from service.replay import _odometry, _scan

    pool = WorkerPool(1, PipelineSettings()).start()
    try:
        pool.wait_ready()
        h = pool.assign("intel", PipelineSettings())
        t0 = intel_head.records[0].stamp
        for r in intel_head.records:
            if r.stamp - t0 > 400:
                break
            if isinstance(r, OdomRecord):
                h.add_odometry(r.stamp, r.x, r.y, r.theta)
            else:
                h.add(_scan(r, "laser"))
        deadline = time.monotonic() + 60
        while (waiting := pool.info()[0]["searches_waiting"]["intel"]) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert waiting == 0
        counters = h.counters()
        assert counters.loops_accepted > 20 and counters.keyframes > 100   # Intel's return near 360 s closed
    finally:
        pool.close()
