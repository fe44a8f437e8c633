"""Ownership across hosts (service/fleet.py): rendezvous hashing that every host computes alike
and that moves only a leaving host's robots; and two service hosts on one PostgreSQL store over
real zenoh: each robot is taken and answered by its owner alone, and a host leaving hands its
robots to the other, restored from the store, nothing acknowledged lost."""

from __future__ import annotations

import contextlib
import threading
from collections import Counter

import pytest

from client.robot import wait_for_service
from client.session import ZenohSettings, free_port, open_session
from proto import keys, wire
from proto.models import RobotStatus, ScanAck
from service.fleet import owner_of, safe_host_id
from service.router import run_router
from service.server import ZenlocService
from tests.test_service_support import BLOCK, Collector, odom, scan, wait_until

HOSTS = ["h1", "h2", "h3"]
ROBOTS = [f"r{i}" for i in range(300)]


def test_rendezvous_owners_agree_balance_and_move_only_what_must():
    owners = {r: owner_of(r, HOSTS) for r in ROBOTS}
    assert owners == {r: owner_of(r, list(reversed(HOSTS))) for r in ROBOTS}   # order does not matter
    share = Counter(owners.values())
    assert set(share) == set(HOSTS) and min(share.values()) > 60                 # ~100 each
    without = {r: owner_of(r, ["h1", "h3"]) for r in ROBOTS}                     # h2 leaves
    assert all(without[r] == owners[r] for r in ROBOTS if owners[r] != "h2")      # only h2's robots move
    joined = {r: owner_of(r, HOSTS + ["h4"]) for r in ROBOTS}                    # h4 joins
    moved = [r for r in ROBOTS if joined[r] != owners[r]]
    assert all(joined[r] == "h4" for r in moved) and 40 < len(moved) < 110       # ~a quarter, all to h4
    assert owner_of("r1", []) is None
    assert safe_host_id("box 7/a*") == "box-7-a" and safe_host_id("a.b-c_1") == "a.b-c_1"


def _status(session, robot):
    replies = list(session.get(keys.robot_status(robot), timeout=5.0))
    return [wire.decode(r.ok.payload.to_bytes(), expected=RobotStatus) for r in replies if r.ok is not None], \
        len(replies)


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_two_hosts_share_the_robots_and_a_leaving_host_hands_its_robots_over(pg_url):
    port = free_port()
    router = ZenohSettings(mode="router", listen=[f"tcp/127.0.0.1:{port}"])
    a_settings = b_settings = ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{port}"], lease_ms=1000)
    robots = [f"f{i}" for i in range(6)]
    with contextlib.ExitStack() as stack:
        stop, ready = threading.Event(), threading.Event()   # the LAN's router: hosts and robots reach it
        t = threading.Thread(target=run_router, args=(router, stop, ready), daemon=True)
        t.start()
        stack.callback(t.join, 5)
        stack.callback(stop.set)
        assert ready.wait(10)
        a = stack.enter_context(ZenlocService(a_settings, store=pg_url, fleet=True, holder="ha", workers="thread"))
        b = ZenlocService(b_settings, store=pg_url, fleet=True, holder="hb", workers="thread")
        b.start()
        stack.callback(b.stop)
        client = stack.enter_context(open_session(ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{port}"])))
        wait_for_service(client, 10.0)
        assert wait_until(lambda: a.fleet.hosts == b.fleet.hosts == ["ha", "hb"], 10)
        owners = {r: owner_of(r, ["ha", "hb"]) for r in robots}
        assert set(owners.values()) == {"ha", "hb"}
        acks = {r: Collector(client, keys.ack(r), ScanAck) for r in robots}
        for i in range(5):
            for r in robots:
                client.put(keys.odom(r), wire.encode(odom(2 * i, x=0.02 * i)), congestion_control=BLOCK)
                client.put(keys.scan(r, "laser"), wire.encode(scan(2 * i + 1, seq=i, x=0.02 * i)),
                           congestion_control=BLOCK)
        for r in robots:
            got = acks[r].wait_count(5, timeout=30)
            assert [x.seq for x in got] == list(range(5)) and all(x.accepted for x in got)  # one host acks
        assert sorted(a.robots) == sorted(r for r in robots if owners[r] == "ha")
        assert sorted(b.robots) == sorted(r for r in robots if owners[r] == "hb")
        for r in robots:   # one answer to a robot's key, from its owner
            answers, n = _status(client, r)
            assert n == 1 and answers[0].host == owners[r] and answers[0].scans_processed == 5
        # b leaves: a restores b's robots from the store
        b.stop()
        assert wait_until(lambda: sorted(a.robots) == sorted(robots) and
                          not any(a.robot_status(r).restoring for r in robots), 20)
        for r in robots:
            answers, n = _status(client, r)
            assert n == 1 and answers[0].host == "ha" and answers[0].last_scan_stamp == scan(9).stamp
        for r in robots:   # and they go on where they were
            client.put(keys.scan(r, "laser"), wire.encode(scan(11, seq=5, x=0.1)), congestion_control=BLOCK)
        for r in robots:
            got = acks[r].wait_count(6, timeout=30)
            assert got[-1].seq == 5 and got[-1].accepted
        from service.store_pg import fence_audit

        writers = Counter((row[0], row[2]) for row in fence_audit(pg_url))
        for r in robots:   # every scan written once, by its owner of the moment
            expected = {"ha": 6} if owners[r] == "ha" else {"hb": 5, "ha": 1}
            assert {h: n for (robot, h), n in writers.items() if robot == r} == expected, r
