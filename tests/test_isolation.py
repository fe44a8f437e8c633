"""Robots are isolated from each other in one service (process workers, real zenoh on loopback).

What test_service_server.py already covers for a single robot (a raising pipeline gets
internal errors, backpressure is loud, a thread-worker flood does not delay another
robot's first pose) is not repeated; here: a raising and a killed pipeline process (started
again by the service's supervision; tests/test_supervision.py: restored from a store)
beside a healthy robot, a flood counted message by message (sent = processed + refused or superseded)
while another robot replays, and huge messages decoded on the shared input thread.
"""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest

from proto import keys, wire
from proto.models import ErrorReply, PoseEstimate2D, Pose3D, ScanAck, SpinningSweep
from pipelines.mapping2d import LaserMapping
from client.replay import PoseProber
from client.session import ZenohSettings, open_session
from tests.test_service_support import (  # noqa: F401 (fixture)
    BLOCK,
    Collector,
    CrashingPipeline,
    T0,
    harness,
    odom,
    reframe,
    scan,
    slow_for_some,
    status_of,
    wait_until,
)

pytestmark = pytest.mark.timeout(90)


def crash_for_some(name: str) -> LaserMapping:
    """Robots named crash* get a pipeline that raises on every scan (module level: picklable)."""
    return CrashingPipeline(name) if name.startswith("crash") else LaserMapping(name)


def _second_session(h):
    """Another robot-side session (its own link), like a second robot on the LAN."""
    return h.stack.enter_context(open_session(ZenohSettings(connect=list(h.service.settings.listen))))


def test_a_raising_and_a_killed_pipeline_do_not_stop_another_robot(harness):
    h = harness(workers="process", pipeline_factory=crash_for_some)
    robots = ("crash1", "dead1", "good")
    acks = {r: h.collect(keys.ack(r), ScanAck) for r in robots}
    errors = {r: h.errors(r) for r in robots}
    for r in robots:
        h.send(r, odom(0))
        h.send(r, scan(1))
    for r in robots:
        acks[r].wait_count(1, timeout=30)
    assert [a.accepted for a in acks["dead1"].snapshot()] == [True]

    proc = h.service._robots["dead1"].backend.proc  # its scan was acked: the pipeline is up
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(5)
    # supervision starts another at once (no store here: its map starts over)
    assert wait_until(lambda: h.service.robot_status("dead1").worker_restarts == 1, 10)

    n = 10
    for i in range(2, 2 + n):
        for r in robots:
            h.send(r, odom(2 * i))
            h.send(r, scan(2 * i + 1))
    for r in robots:
        acks[r].wait_count(1 + n, timeout=30)
    good = acks["good"].snapshot()
    assert len(good) == 1 + n and all(a.accepted for a in good)
    assert errors["good"].snapshot() == []
    # the raising one's scans are answered too, every one refused with its error reply
    late = acks["crash1"].snapshot()[-n:]
    assert not any(a.accepted for a in late)
    crash_errors = errors["crash1"].wait_count(1 + n)
    assert all(e.code == "internal" and "boom" in e.message for e in crash_errors)
    # dead1 has a pipeline process again: each later odometry and scan is taken, none refused
    dead = acks["dead1"].snapshot()
    assert len(dead) == 1 + n and all(a.accepted for a in dead)
    assert errors["dead1"].snapshot() == []
    st = status_of(h, "dead1")
    assert st.scans_processed == 1 + n and st.scans_rejected == 0 and st.odom_rejected == 0
    assert st.worker_restarts == 1

    # the healthy robot's pose is still answered, and so is the dead one's last pose (a snapshot)
    for r in ("good", "dead1"):
        ok, pose = h.get_one(keys.pose(r))
        assert ok and isinstance(pose, PoseEstimate2D), (r, pose)
    ok, pose = h.get_one(keys.pose("good"))
    assert pose.stamp == odom(2 * (1 + n)).stamp


def test_a_flood_is_refused_message_by_message_while_another_robot_replays(harness):
    """slow1 (50 ms per message, queue of 4) publishes 120 messages at once from its own
    session; good replays at 20 Hz odometry and 5 Hz scans meanwhile."""
    h = harness(workers="process", pipeline_factory=slow_for_some, max_queue=4)
    flood = _second_session(h)
    slow_acks, slow_errors = Collector(flood, keys.ack("slow1"), ScanAck), Collector(flood, keys.errors("slow1"),
                                                                                    ErrorReply)
    slow_poses = Collector(flood, keys.pose("slow1"), PoseEstimate2D)
    good_errors = h.errors("good")
    for r, session in (("slow1", flood), ("good", h.client)):  # both pipelines up before the clock starts
        session.put(keys.odom(r), wire.encode(odom(0)), congestion_control=BLOCK)
    slow_poses.wait_count(1, timeout=30)
    h.idle(30, good=1)
    slow_poses.items.clear()

    sent_at: dict[int, float] = {}
    ack_ms: list[float] = []
    lock = threading.Lock()

    def on_good_ack(sample) -> None:
        a = wire.decode(sample.payload.to_bytes(), expected=ScanAck)
        with lock:
            ack_ms.append((time.perf_counter() - sent_at[a.seq]) * 1e3)

    timed = h.client.declare_subscriber(keys.ack("good"), on_good_ack)
    h.stack.callback(timed.undeclare)

    stop = threading.Event()

    def replay_good() -> None:
        i = 1
        while not stop.is_set():
            h.send("good", odom(i))
            if i % 4 == 0:
                with lock:
                    sent_at[i] = time.perf_counter()
                h.send("good", scan(i))
            i += 1
            time.sleep(0.05)

    with PoseProber(h.client, "good", period=0.02) as prober:
        good = threading.Thread(target=replay_good)
        good.start()
        time.sleep(0.5)
        n_flood = 120
        scans_sent = []
        for i in range(1, n_flood + 1):  # odometry and scans, as fast as zenoh takes them
            if i % 3 == 0:
                flood.put(keys.scan("slow1", "laser"), wire.encode(scan(i)), congestion_control=BLOCK)
                scans_sent.append(i)
            else:
                flood.put(keys.odom("slow1"), wire.encode(odom(i)), congestion_control=BLOCK)
        time.sleep(2.0)  # slow1's backlog is gone in ~0.2 s; good goes on
        stop.set()
        good.join()
    assert h.service.wait_idle(30)

    # slow1: every scan acked, accepted or refused with a backpressure error for exactly that seq
    acks = slow_acks.wait_count(len(scans_sent), timeout=10)
    assert sorted(a.seq for a in acks) == scans_sent
    refused_scans = {a.seq for a in acks if not a.accepted}
    errs = slow_errors.snapshot()
    assert all(e.code == "backpressure" for e in errs)
    assert refused_scans == {e.seq for e in errs if e.key.endswith("/scan/laser")}
    # odometry: sent = processed (its pose, by stamp) + superseded by a newer one (counted); none refused
    odom_sent = {odom(i).stamp for i in range(1, n_flood + 1) if i % 3}
    odom_processed = {p.stamp for p in slow_poses.snapshot()} & odom_sent
    st = status_of(h, "slow1")
    assert not [e for e in errs if e.key.endswith("/odom")] and st.odom_rejected == 0
    assert len(odom_processed) + st.odom_coalesced == len(odom_sent)
    assert refused_scans and st.odom_coalesced  # it was a flood
    assert st.scans_received == len(scans_sent) and st.scans_rejected == len(refused_scans)
    assert st.scans_processed == len(scans_sent) - len(refused_scans)
    assert st.errors_by_code == {"backpressure": len(errs)}

    # good: nothing refused, acks kept flowing, pose queries stayed fast
    assert good_errors.snapshot() == []
    assert len(ack_ms) >= 8 and len(ack_ms) == len(sent_at)
    lat = np.array(prober.latencies_ms)
    assert len(lat) >= 50 and prober.timeouts == 0
    print(f"good during the flood: ack p50 {np.median(ack_ms):.1f} ms, max {max(ack_ms):.1f} ms; pose query "
          f"p50 {np.percentile(lat, 50):.2f} ms, p99 {np.percentile(lat, 99):.2f} ms ({len(lat)} queries); "
          f"slow1 refused {len(refused_scans)} scans, {st.odom_coalesced} odometry superseded")
    # bounds a stall would break by far (one of slow1's messages takes 50 ms, its flood ~5 s
    # of work) and a loaded 2-core machine keeps
    assert np.median(ack_ms) < 250 and max(ack_ms) < 1500
    assert np.percentile(lat, 50) < 20 and lat.max() < 1000


def _huge_invalid_sweep(i: int, lines: int = 1000, beams: int = 1040) -> bytes:
    """A ~4 MB SpinningSweep whose stamp is before its last scanline: fully decoded, then refused."""
    s = SpinningSweep(stamp=T0 + i, seq=i, mount=Pose3D(), angle_min=-1.5, angle_increment=3.0 / beams,
                      range_min=0.1, range_max=30.0, line_angles=np.linspace(0, 3, lines),
                      line_stamps=np.linspace(T0 + i - 1, T0 + i, lines),
                      ranges=np.full((lines, beams), 5.0, np.float32))
    return reframe(wire.encode(s), lambda head: head.update(stamp=head["stamp"] - 0.5))


def test_huge_messages_of_one_robot_cost_little_of_the_shared_input_thread(harness):
    """4 MB sweeps at 25 per second (a saturated gigabit link) from one robot's session:
    each is decoded on the one input thread, refused and answered; another robot's
    odometry still becomes its pose within a few ms."""
    h = harness(workers="process")
    big = _second_session(h)
    big_errors = Collector(big, keys.errors("big"), ErrorReply)
    payload = _huge_invalid_sweep(1)
    assert len(payload) > 4_000_000
    sent: dict[float, float] = {}
    lat: list[float] = []

    def on_pose(sample) -> None:
        p = wire.decode(sample.payload.to_bytes(), expected=PoseEstimate2D)
        t = sent.pop(p.stamp, None)
        if t is not None:
            lat.append((time.perf_counter() - t) * 1e3)

    sub = h.client.declare_subscriber(keys.pose("good"), on_pose)
    h.stack.callback(sub.undeclare)
    h.send("good", odom(0))
    h.idle(30, good=1)
    stop = threading.Event()
    flooded = [0]

    def flood() -> None:
        while not stop.is_set():
            big.put(keys.scan("big", "spin"), payload, congestion_control=BLOCK)
            flooded[0] += 1
            time.sleep(0.04)

    t = threading.Thread(target=flood)
    t.start()
    for i in range(1, 101):  # 2 s of 50 Hz odometry
        sent[odom(i).stamp] = time.perf_counter()
        h.send("good", odom(i))
        time.sleep(0.02)
    stop.set()
    t.join()
    errs = big_errors.wait_count(flooded[0], timeout=10)
    assert len(errs) == flooded[0] >= 20 and all(e.code == "validation" for e in errs)
    assert len(lat) == 100
    print(f"good's odometry -> pose under a {flooded[0]}-message 4 MB flood: p50 {np.median(lat):.2f} ms, "
          f"p99 {np.percentile(lat, 99):.2f} ms, max {max(lat):.2f} ms")
    assert np.median(lat) < 25
