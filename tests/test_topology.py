"""The LAN deployment without Docker: ``zenloc router`` (TLS, logins, access control), the
service connecting to it as a client, two robots connecting as clients and replaying
real logs - each a process of its own, started with the real command line."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from proto import keys, wire
from proto.models import Odometry2D, PoseEstimate2D, RobotStatus, ServiceStatus
from service.certs import make_certificates
from proto.errors import ServiceUnavailable
from client.robot import query_one, wait_for_service
from client.session import TlsSettings, ZenohSettings, free_port, open_session
from tests.test_service_support import Collector, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

ACCOUNTS = {"zenloc": "service-secret", "r1": "r1-secret", "r2": "r2-secret", "r3": "r3-secret",
            "operator": "operator-secret"}


def _zenloc(*args: str, log: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "service", *args], stdout=log.open("w"), stderr=subprocess.STDOUT,
                            env=env, cwd=Path(__file__).resolve().parents[1])


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def lan(tmp_path_factory):
    """router + service processes; yields what a client needs to connect."""
    d = tmp_path_factory.mktemp("lan")
    (d / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in ACCOUNTS.items()))
    for u, p in ACCOUNTS.items():
        (d / f"{u}.pw").write_text(p + "\n")
    certs = make_certificates(d / "certs", ["localhost", "127.0.0.1"])
    endpoint = f"tls/localhost:{free_port()}"
    with contextlib.ExitStack() as stack:
        router = _zenloc("router", "--listen", endpoint, "--users", str(d / "users.txt"),
                         "--tls-cert", str(certs.certificate), "--tls-key", str(certs.private_key),
                         log=d / "router.log")
        stack.callback(_stop, router)
        service = None

        def login(user: str | None, ca: Path | None = certs.ca) -> ZenohSettings:
            return ZenohSettings(mode="client", connect=[endpoint], user=user,
                                 password_file=None if user is None else d / f"{user}.pw",
                                 tls=TlsSettings(root_ca=ca) if ca else None)

        # the router needs a moment (imports): until a login works
        assert wait_until(lambda: _can_open(login("zenloc")), 30), (d / "router.log").read_text()
        service = _zenloc("serve", "--mode", "client", "--connect", endpoint, "--listen", "tcp/127.0.0.1:0",
                          "--user", "zenloc", "--password-file", str(d / "zenloc.pw"), "--tls-ca", str(certs.ca),
                          "--log-level", "INFO", log=d / "service.log")
        stack.callback(_stop, service)
        with open_session(login("zenloc")) as admin:
            wait_for_service(admin, 60)
        yield {"dir": d, "endpoint": endpoint, "ca": certs.ca, "login": login, "router": router, "service": service}


def _can_open(settings: ZenohSettings) -> bool:
    try:
        with open_session(settings):
            return True
    except ServiceUnavailable:
        return False


def _replay(lan, robot: str, log_name: str, seconds: float) -> subprocess.Popen:
    d = lan["dir"]
    data = Path(__file__).resolve().parents[2] / "shared" / "data" / "carmen" / log_name
    return _zenloc("replay", str(data), "--robot", robot, "--seconds", str(seconds), "--mode", "client",
                   "--connect", lan["endpoint"], "--user", robot, "--password-file", str(d / f"{robot}.pw"),
                   "--tls-ca", str(lan["ca"]), "--no-progress", "--json", str(d / f"{robot}.json"),
                   log=d / f"{robot}.log")


@pytest.mark.realdata
def test_two_robots_through_the_router_with_tls_and_logins(lan, data_dir):
    r1 = _replay(lan, "r1", "intel.clf.bz2", 40)
    r2 = _replay(lan, "r2", "fr079.clf.bz2", 40)
    for name, proc in (("r1", r1), ("r2", r2)):
        assert proc.wait(180) == 0, (lan["dir"] / f"{name}.log").read_text()
    for name in ("r1", "r2"):
        fig = json.loads((lan["dir"] / f"{name}.json").read_text())
        assert fig["scans_sent"] == fig["scans_acked"] == fig["scans_total"] > 50, fig
        assert fig["scans_refused"] == 0 and fig["errors"] == {}, fig
    # each robot reads its own pose through the router
    with open_session(lan["login"]("r1")) as r1s:
        pose = query_one(r1s, keys.pose("r1"), PoseEstimate2D, 10)
        assert pose.frame_id == "map" and pose.source == "fused"
        st = query_one(r1s, keys.robot_status("r1"), RobotStatus, 10)
        assert st.scans_processed == json.loads((lan["dir"] / "r1.json").read_text())["scans_acked"]


def test_no_login_no_connection(lan):
    assert not _can_open(lan["login"](None))  # no account
    bad = lan["dir"] / "wrong.pw"
    bad.write_text("guess\n")
    assert not _can_open(ZenohSettings(mode="client", connect=[lan["endpoint"]], user="r1", password_file=bad,
                                       tls=TlsSettings(root_ca=lan["ca"])))
    # the right account but plain TCP to a TLS port, or TLS without the CA
    assert not _can_open(ZenohSettings(mode="client", connect=[lan["endpoint"].replace("tls/localhost", "tcp/127.0.0.1")],
                                       user="r1", password_file=lan["dir"] / "r1.pw"))
    other = make_certificates(lan["dir"] / "other-ca", ["localhost"])
    assert not _can_open(lan["login"]("r1", ca=other.ca))
    assert _can_open(lan["login"]("r1"))


def test_a_robot_cannot_publish_into_another_robots_keys(lan):
    login = lan["login"]
    with open_session(login("zenloc")) as admin, open_session(login("r1")) as r1, open_session(login("r3")) as r3:
        wait_for_service(r1, 30, robot="r1")  # a robot may not read zenloc/status
        spoofed = Collector(admin, keys.pose("r3"))
        stamp = 2_000_000_000.0
        odom = wire.encode(Odometry2D(stamp=stamp, x=1.0, y=2.0, theta=0.0))
        # r1 writes as r3, as a new robot, and fakes r3's pose output: the router drops all three
        r1.put(keys.odom("r3"), odom)
        r1.put(keys.odom("intruder"), odom)
        r1.put(keys.pose("r3"), b"spoofed")
        # r3 itself may (control: the same message through the same router arrives)
        r3.put(keys.odom("r3"), odom)
        assert wait_until(lambda: _odom_received(admin, "r3") >= 1, 10)
        time.sleep(0.5)  # r1's messages went first; give them every chance to arrive
        st = query_one(admin, keys.status(), ServiceStatus, 10)
        names = {r.name: r for r in st.robots}
        assert "intruder" not in names
        assert names["r3"].odom_received == 1
        assert not any(item == b"spoofed" for item in spoofed.snapshot())
        spoofed.close()
        # nor read another robot's outputs: the query reaches no queryable
        with pytest.raises(ServiceUnavailable):
            query_one(r1, keys.pose("r3"), PoseEstimate2D, 2)
        assert query_one(r3, keys.pose("r3"), PoseEstimate2D, 10).x == pytest.approx(1.0)


def test_the_fleet_status_needs_an_operator_login(lan):
    """zenloc/status names every robot: a robot's login gets no answer (the router drops the
    query), an operator's does; an operator publishes nothing a service would take."""
    from client.robot import fleet_status

    login = lan["login"]
    with open_session(login("r1")) as r1, open_session(login("operator")) as op, \
            open_session(login("zenloc")) as admin:
        wait_for_service(r1, 30, robot="r1")    # what a robot may ask: its own status key
        with pytest.raises(ServiceUnavailable):
            query_one(r1, keys.status(), ServiceStatus, 2)
        st, hosts = fleet_status(op, 10)
        assert hosts == 1 and isinstance(st, ServiceStatus)
        assert query_one(op, keys.robot_status("r1"), RobotStatus, 10).name == "r1"   # every robot's keys
        before = _odom_received(admin, "opsbot")
        op.put(keys.odom("opsbot"), wire.encode(Odometry2D(stamp=2_000_000_100.0, x=0.0, y=0.0, theta=0.0)))
        time.sleep(1.0)
        assert before == _odom_received(admin, "opsbot") == 0


def _odom_received(session, robot: str) -> int:
    try:
        return query_one(session, keys.robot_status(robot), RobotStatus, 2).odom_received
    except Exception:
        return 0


def test_router_rate_limit_caps_a_flood_per_robot_session():
    """`zenloc router --max-rate`: a robot flooding its odometry key loses the excess at the
    router; another robot sending at a sane rate through the same router loses nothing."""
    from service.router import router_settings
    from service.server import ZenlocService
    from tests.test_service_support import BLOCK, odom

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ZenohSettings(mode="client", connect=[endpoint])
    with open_session(router_settings([endpoint], max_input_rate=50.0)), \
            ZenlocService(client, workers="thread", max_queue=100_000) as service, \
            open_session(client) as flood, open_session(client) as calm:
        wait_for_service(calm, 20)
        t0 = time.monotonic()
        sent = 0
        for i in range(50):  # calm: 20 Hz for 2.5 s; flood: as fast as the router takes it
            calm.put(keys.odom("calm"), wire.encode(odom(i)), congestion_control=BLOCK)
            while time.monotonic() < t0 + 0.05 * (i + 1):
                flood.put(keys.odom("flood"), wire.encode(odom(sent, dt=1e-4)), congestion_control=BLOCK)
                sent += 1
        elapsed = time.monotonic() - t0
        assert wait_until(lambda: "calm" in service.robots and service.robot_status("calm").odom_received == 50, 10)
        time.sleep(0.3)
        got = service.robot_status("flood").odom_received
        assert 1 <= got <= 50 * (elapsed + 1) + 10, (got, elapsed)
        assert sent > 5 * got, (sent, got)


def test_robots_connecting_to_the_service_directly_get_the_same_rules(tmp_path):
    """`zenloc serve --users FILE`: no router, the service's own session logs robots in and
    enforces the per-robot rules."""
    from client.access import AccessControl
    from service.server import ZenlocService
    from tests.test_service_support import BLOCK, odom

    users = tmp_path / "users.txt"
    users.write_text("zenloc:s\nr1:p1\nr2:p2\n")
    (tmp_path / "r1.pw").write_text("p1\n")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    served = ZenohSettings(listen=[endpoint], users_file=users, access=AccessControl.from_users(users))
    r1_login = ZenohSettings(mode="client", connect=[endpoint], user="r1", password_file=tmp_path / "r1.pw")
    with ZenlocService(served, workers="thread") as service, open_session(r1_login) as r1:
        assert not _can_open(ZenohSettings(mode="client", connect=[endpoint]))
        wait_for_service(r1, 10, robot="r1")
        r1.put(keys.odom("r2"), wire.encode(odom(0)), congestion_control=BLOCK)
        r1.put(keys.odom("r1"), wire.encode(odom(0)), congestion_control=BLOCK)
        assert wait_until(lambda: "r1" in service.robots, 5)
        assert query_one(r1, keys.pose("r1"), PoseEstimate2D, 5).source == "odometry"
        time.sleep(0.3)
        assert service.robots == ["r1"]
