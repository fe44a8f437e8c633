"""The robot's side of zenloc: what a robot's own program uses.

    from client import RobotClient, ZenohSettings

    with RobotClient.connect(ZenohSettings(connect=["tcp/10.0.0.5:7447"]), "r1") as robot:
        robot.send_odometry(Odometry2D(stamp=t, x=x, y=y, theta=th))
        seq = robot.send_scan(LaserScan2D(...))       # LaserScan2D, SpinningSweep or TurntableFrame
        est = robot.pose()                            # PoseEstimate2D: the latest fused pose + covariance
        old = robot.pose(stamp=t - 0.5)               # the pose at a stamp (the service keeps a history)
        robot.wait_acked(timeout=5.0)                 # every scan sent so far acknowledged
        robot.acks, robot.errors                      # ScanAck / ErrorReply received so far

Needs only proto/ and zenoh. Every service error comes back as its class of the one
hierarchy (proto/errors.py): ``robot.pose()`` of a robot the service has not heard from raises UnknownRobot (before
its first odometry NotReady), a
refused scan's ErrorReply is in ``robot.errors`` with the scan's seq. Scans are
acknowledged once processed (and, with a durable service, stored): ``max_in_flight``
bounds how many may wait for their ack (``send_scan`` blocks beyond it), so a robot
never floods the service and never loses a scan silently.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from typing import Callable, Iterator, Optional

import zenoh

from proto import keys, wire
from proto.errors import ProtoError, ServiceUnavailable, UnknownRobot, ZenlocError, error_class
from proto.models import (ErrorReply, Odometry2D, PoseEstimate2D, RobotStatus, ScanAck, ServiceStatus,
                          Trajectory2D)
from proto.names import validate_name
from proto.registry import SCAN_TYPES

__all__ = ["RobotClient", "AckTracker", "error_from_reply", "query_one", "query_trajectory", "wait_for_service"]

log = logging.getLogger("zenloc.client")

MAX_ERRORS_KEPT = 10_000


def error_from_reply(reply: ErrorReply) -> ZenlocError:
    """The ZenlocError a service ErrorReply stands for (for raising on the client side)."""
    return error_class(reply.code)(f"service replied [{reply.code}]: {reply.message}")


def query_one(session: zenoh.Session, selector: str, expected: type, timeout: float = 10.0):
    """First reply to ``selector`` decoded as ``expected``; an error reply is raised as ZenlocError."""
    try:
        replies = session.get(selector, timeout=timeout)
    except zenoh.ZError as exc:
        raise ServiceUnavailable(f"query {selector!r} failed: {exc}") from None
    for reply in replies:
        if reply.ok is not None:
            try:
                return wire.decode(reply.ok.payload.to_bytes(), expected=expected)
            except ProtoError as exc:
                raise ServiceUnavailable(f"undecodable reply to {selector!r}: {exc}") from None
        try:
            err = wire.decode(reply.err.payload.to_bytes(), expected=ErrorReply)
        except ProtoError:
            raise ServiceUnavailable(f"query {selector!r} failed: {reply.err.payload.to_bytes()[:200]!r}") from None
        raise error_from_reply(err)
    raise ServiceUnavailable(f"no zenloc service answered {selector!r} within {timeout:g} s")


def fleet_status(session: zenoh.Session, timeout: float = 5.0) -> tuple[ServiceStatus, int]:
    """zenloc/status of every service host that answers (a fleet: each host answers for the robots
    it owns), merged into one: (status, hosts that answered). Needs an operator's login where
    access rules are on."""
    try:
        replies = list(session.get(keys.status(), timeout=timeout))
    except zenoh.ZError as exc:
        raise ServiceUnavailable(f"query {keys.status()!r} failed: {exc}") from None
    parts = []
    for reply in replies:
        if reply.ok is None:
            continue
        try:
            parts.append(wire.decode(reply.ok.payload.to_bytes(), expected=ServiceStatus))
        except ProtoError as exc:
            raise ServiceUnavailable(f"undecodable reply to {keys.status()!r}: {exc}") from None
    if not parts:
        raise ServiceUnavailable(f"no zenloc service answered {keys.status()!r} within {timeout:g} s")
    robots = sorted((r for p in parts for r in p.robots), key=lambda r: r.name)
    errors: dict[str, int] = {}
    for p in parts:
        for code, n in p.unattributed_errors.items():
            errors[code] = errors.get(code, 0) + n
    return ServiceStatus(version=parts[0].version, uptime_s=max(p.uptime_s for p in parts), robots=robots,
                         unattributed_errors=errors), len(parts)


def query_trajectory(session: zenoh.Session, robot: str, timeout: float = 30.0) -> Trajectory2D:
    return query_one(session, keys.trajectory(robot), Trajectory2D, timeout)


def _matching(pub: zenoh.Publisher) -> bool:
    """Whether ``pub`` has a subscriber (zenoh returns a MatchingStatus, not a bool)."""
    status = pub.matching_status
    return bool(getattr(status, "matching", status))


def wait_for_service(session: zenoh.Session, timeout: float = 10.0,
                     publishers: tuple[zenoh.Publisher, ...] = (), robot: Optional[str] = None) -> None:
    """Until zenloc/status answers (``robot``: until zenloc/<robot>/status does, the robot's owner,
    which is all a robot may ask where access rules are on; "unknown robot" is an answer) and
    ``publishers`` have a subscriber; else ServiceUnavailable."""
    deadline = time.monotonic() + timeout
    last: Optional[Exception] = None
    while True:
        remaining = deadline - time.monotonic()
        try:
            wait = max(0.2, min(1.0, remaining))
            if robot is None:
                query_one(session, keys.status(), ServiceStatus, timeout=wait)
            else:
                try:
                    query_one(session, keys.robot_status(robot), RobotStatus, timeout=wait)
                except UnknownRobot:
                    pass
            if all(_matching(p) for p in publishers):
                return
            last = ServiceUnavailable("service answers but does not subscribe to our keys yet")
        except ServiceUnavailable as exc:
            last = exc
        if time.monotonic() >= deadline:
            raise ServiceUnavailable(f"no zenloc service reachable within {timeout:g} s ({last})")
        time.sleep(0.05)


class AckTracker:
    """Pending scans, acks and errors of one robot; senders wait on its condition."""

    def __init__(self, robot: str):
        self.robot = robot
        self.cond = threading.Condition()
        self.pending: dict[int, float] = {}  # seq -> monotonic send time, in send order
        self.position: dict[int, int] = {}   # seq -> how many messages were sent up to it
        self.processed = 0                   # messages known processed: up to the last acked scan
        self.acks: list[ScanAck] = []  # our acks, arrival (= processing) order
        self.errors: list[ErrorReply] = []
        self.errors_dropped = 0
        self.stray_acks = 0
        self.bad_messages = 0

    def _decode(self, sample: zenoh.Sample, model, what: str):
        """The sample as ``model``, or None (counted and logged) when it is not one."""
        try:
            return wire.decode(sample.payload.to_bytes(), expected=model)
        except ProtoError as exc:
            self.bad_messages += 1
            log.warning("undecodable %s on %s: %s", what, sample.key_expr, exc)
            return None

    def on_ack(self, sample: zenoh.Sample) -> None:
        ack = self._decode(sample, ScanAck, "ack")
        if ack is None:
            return
        with self.cond:
            if self.pending.pop(ack.seq, None) is None:
                self.stray_acks += 1  # not ours (another sender on this robot?) or a duplicate
                return
            self.processed = max(self.processed, self.position.pop(ack.seq, 0))  # the service works in order
            self.acks.append(ack)
            self.cond.notify_all()

    def on_error(self, sample: zenoh.Sample) -> None:
        err = self._decode(sample, ErrorReply, "error reply")
        if err is None:
            return
        with self.cond:
            if len(self.errors) < MAX_ERRORS_KEPT:
                self.errors.append(err)
            else:
                self.errors_dropped += 1

    def sent(self, seq: int, position: int = 0) -> None:
        with self.cond:
            self.pending[seq] = time.monotonic()
            self.position[seq] = position

    def unsent(self, seq: int) -> None:
        with self.cond:
            self.pending.pop(seq, None)
            self.position.pop(seq, None)

    def wait_backlog(self, sent: int, max_backlog: int, timeout: float) -> None:
        """Until fewer than ``max_backlog`` of the ``sent`` messages may still wait in the service
        (those after the last acked scan), while scans are pending; without a pending scan
        there is nothing to tell, and nothing to wait for."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while self.pending and sent - self.processed >= max_backlog:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise ServiceUnavailable(f"robot {self.robot!r}: {sent - self.processed} messages not "
                                             f"processed within {timeout:g} s; is the service still running?")
                self.cond.wait(min(remaining, 0.1))

    @property
    def acked(self) -> int:
        return len(self.acks)

    def wait(self, max_pending: int, timeout: float, tick: Optional[Callable[[], None]] = None) -> None:
        """Until at most ``max_pending`` scans are un-acked; ServiceUnavailable if the oldest waits > timeout.

        ``tick()`` is called (without the lock held) each time the wait wakes up.
        """
        while True:
            with self.cond:
                if len(self.pending) <= max_pending:
                    return
                seq, sent_at = next(iter(self.pending.items()))
                remaining = sent_at + timeout - time.monotonic()
                if remaining <= 0:
                    raise ServiceUnavailable(
                        f"no ack for scan seq {seq} of robot {self.robot!r} within {timeout:g} s "
                        f"({len(self.pending)} scans un-acked); is the service still running?")
                self.cond.wait(min(remaining, 0.1))
            if tick is not None:
                tick()


class RobotClient:
    """One robot's publishers and subscriptions on an open zenoh session (see the module docstring).

    ``sensor``: the scan key's sensor name (``zenloc/<robot>/scan/<sensor>``). ``max_in_flight``:
    scans that may wait for their ack before ``send_scan`` blocks; ``max_backlog``: messages
    (odometry included) that may wait in the service behind the last acked scan before
    ``send_odometry`` blocks, so a dense odometry stream is paced by the scans' acks too;
    ``timeout``: how long an ack may take before the service is taken for gone
    (ServiceUnavailable)."""

    def __init__(self, session: zenoh.Session, robot: str, sensor: str = "laser", *, max_in_flight: int = 8,
                 max_backlog: int = 48, timeout: float = 30.0):
        self.session = session
        self.robot = validate_name(robot, "robot")
        self.sensor = validate_name(sensor, "sensor")
        if max_in_flight < 1:
            raise ValueError("max_in_flight must be >= 1")
        self.max_in_flight = max_in_flight
        self.max_backlog = max(max_backlog, max_in_flight + 1)
        self.timeout = timeout
        self.tracker = AckTracker(robot)
        block = zenoh.CongestionControl.BLOCK  # never let zenoh drop our input under load
        self._entities: list = []
        try:
            self._entities.append(session.declare_subscriber(keys.ack(robot), self.tracker.on_ack))
            self._entities.append(session.declare_subscriber(keys.errors(robot), self.tracker.on_error))
            self.odom_pub = session.declare_publisher(keys.odom(robot), congestion_control=block)
            self._entities.append(self.odom_pub)
            self.scan_pub = session.declare_publisher(keys.scan(robot, sensor), congestion_control=block)
            self._entities.append(self.scan_pub)
        except BaseException:
            self.close()
            raise
        self.odom_sent = 0
        self.scans_sent = 0
        self.sent = 0      # messages of both kinds

    @classmethod
    @contextlib.contextmanager
    def connect(cls, settings, robot: str, sensor: str = "laser", *, wait: float = 10.0,
                **kw) -> Iterator["RobotClient"]:
        """Open a session from ``settings`` (client.session.ZenohSettings), wait up to ``wait`` s
        for the service, and yield the robot's client; everything is closed on exit."""
        from client.session import open_session  # noqa: PLC0415

        with open_session(settings) as session:
            robot_client = cls(session, robot, sensor, **kw)
            try:
                robot_client.wait_for_service(wait)
                yield robot_client
            finally:
                robot_client.close()

    # -- sending ---------------------------------------------------------------------------------
    def wait_for_service(self, timeout: float = 10.0) -> None:
        """Until the service answers and subscribes to this robot's odometry and scans."""
        wait_for_service(self.session, timeout, (self.odom_pub, self.scan_pub), robot=self.robot)

    def send_odometry(self, msg: Odometry2D) -> None:
        self.tracker.wait_backlog(self.sent, self.max_backlog, self.timeout)
        self.odom_pub.put(wire.encode(msg))
        self.odom_sent += 1
        self.sent += 1

    def send_scan(self, msg, tick: Optional[Callable[[], None]] = None) -> int:
        """Publish one scan (LaserScan2D, SpinningSweep, TurntableFrame) once fewer than
        ``max_in_flight`` wait for their ack; returns its seq."""
        if not isinstance(msg, SCAN_TYPES):
            raise TypeError(f"send_scan takes {', '.join(t.__name__ for t in SCAN_TYPES)}, not {type(msg).__name__}")
        self.tracker.wait(self.max_in_flight - 1, self.timeout, tick)
        data = wire.encode(msg)
        self.tracker.sent(msg.seq, self.sent + 1)
        try:
            self.scan_pub.put(data)
        except zenoh.ZError as exc:
            self.tracker.unsent(msg.seq)
            raise ServiceUnavailable(f"cannot publish scan {msg.seq}: {exc}") from None
        self.scans_sent += 1
        self.sent += 1
        return msg.seq

    def wait_acked(self, timeout: Optional[float] = None, tick: Optional[Callable[[], None]] = None) -> None:
        """Until every scan sent is acknowledged (accepted or refused: see ``acks``)."""
        self.tracker.wait(0, self.timeout if timeout is None else timeout, tick)

    @property
    def acks(self) -> list[ScanAck]:
        with self.tracker.cond:
            return list(self.tracker.acks)

    @property
    def errors(self) -> list[ErrorReply]:
        with self.tracker.cond:
            return list(self.tracker.errors)

    # -- asking ----------------------------------------------------------------------------------
    def pose(self, stamp: Optional[float] = None, timeout: float = 2.0) -> PoseEstimate2D:
        """The latest fused pose (map frame once a scan placed the robot), or the pose at ``stamp``."""
        selector = keys.pose(self.robot) + ("" if stamp is None else f"?stamp={float(stamp)!r}")
        return query_one(self.session, selector, PoseEstimate2D, timeout)

    def status(self, timeout: float = 5.0) -> RobotStatus:
        return query_one(self.session, keys.robot_status(self.robot), RobotStatus, timeout)

    def trajectory(self, timeout: float = 30.0) -> Trajectory2D:
        """Every processed scan's graph-consistent pose (it changes as loops close)."""
        return query_trajectory(self.session, self.robot, timeout)

    def close(self) -> None:
        for ent in reversed(self._entities):
            try:
                ent.undeclare()
            except Exception:  # the session is closed already
                pass
        self._entities.clear()

    def __enter__(self) -> "RobotClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
