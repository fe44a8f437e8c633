"""The robot side: replay a CARMEN log to a zenloc service over zenoh.

    result = replay_carmen(session, "intel", read_carmen(path), window=8)
    write_tum("out.tum", result.stamps, result.poses)

Odometry and scans are published in file order, with the repaired ``stamp``.
Flow control: never more than ``window`` scans without a ScanAck; an ack that
does not come within ``timeout`` raises ServiceUnavailable, so a scan is never
lost silently. At the end the service's graph-consistent trajectory is fetched
and its rows are mapped back to the log's written stamps (the ground-truth
relations refer to those).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
import zenoh

from proto import keys, wire
from proto.errors import ProtoError, error_class
from proto.models import (ErrorReply, LaserScan2D, Odometry2D, Pose2D, RobotStatus, ScanAck, ServiceStatus,
                          Trajectory2D)
from proto.names import validate_name

from formats.carmen import CarmenLog, OdomRecord, ScanRecord
from proto.errors import BadInput, DataError, NotReady, ServiceUnavailable, UnknownRobot, ZenlocError

__all__ = ["ReplayResult", "PoseProber", "replay_carmen", "replay_messages", "query_one", "query_trajectory",
           "wait_for_service", "error_from_reply"]

log = logging.getLogger("zenloc.replay")

MAX_ERRORS_KEPT = 10_000
_SUPPORTS_SCAN_ODOM = "odom" in LaserScan2D.model_fields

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


def query_trajectory(session: zenoh.Session, robot: str, timeout: float = 30.0) -> Trajectory2D:
    return query_one(session, keys.trajectory(robot), Trajectory2D, timeout)


def _matching(pub: zenoh.Publisher) -> bool:
    """Whether ``pub`` has a subscriber (zenoh returns a MatchingStatus, not a bool)."""
    status = pub.matching_status
    return bool(getattr(status, "matching", status))


def wait_for_service(session: zenoh.Session, timeout: float = 10.0,
                     publishers: tuple[zenoh.Publisher, ...] = ()) -> None:
    """Until zenloc/status answers and ``publishers`` have a subscriber; else ServiceUnavailable."""
    deadline = time.monotonic() + timeout
    last: Optional[Exception] = None
    while True:
        remaining = deadline - time.monotonic()
        try:
            query_one(session, keys.status(), ServiceStatus, timeout=max(0.2, min(1.0, remaining)))
            if all(_matching(p) for p in publishers):
                return
            last = ServiceUnavailable("service answers but does not subscribe to our keys yet")
        except ServiceUnavailable as exc:
            last = exc
        if time.monotonic() >= deadline:
            raise ServiceUnavailable(f"no zenloc service reachable within {timeout:g} s ({last})")
        time.sleep(0.05)


# --------------------------------------------------------------------------- flow control


class _AckTracker:
    """Pending scans, acks and errors; the replay thread waits on its condition."""

    def __init__(self, robot: str):
        self.robot = robot
        self.cond = threading.Condition()
        self.pending: dict[int, float] = {}  # seq -> monotonic send time, in send order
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
                self.stray_acks += 1  # not ours (another replay on this robot?) or a duplicate
                return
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

    def sent(self, seq: int) -> None:
        with self.cond:
            self.pending[seq] = time.monotonic()

    def unsent(self, seq: int) -> None:
        with self.cond:
            self.pending.pop(seq, None)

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


# --------------------------------------------------------------------------- latency probe


class PoseProber:
    """Background thread: get zenloc/<robot>/pose every ``period`` s, record round-trip ms."""

    def __init__(self, session: zenoh.Session, robot: str, period: float = 0.02, timeout: float = 2.0):
        self.session = session
        self.key = keys.pose(robot)
        self.period = period
        self.timeout = timeout
        self.latencies_ms: list[float] = []  # successful queries only
        self.errors = 0  # error replies (e.g. "not_ready" before the first odometry)
        self.timeouts = 0  # no reply at all
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"zenloc-probe-{robot}", daemon=True)

    def __enter__(self) -> "PoseProber":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(self.timeout + 1.0)

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            t0 = time.perf_counter()
            first_ok: Optional[float] = None
            got_error = False
            try:
                for reply in self.session.get(self.key, timeout=self.timeout):
                    if reply.ok is not None:
                        if first_ok is None:
                            first_ok = time.perf_counter()
                    else:
                        got_error = True
            except zenoh.ZError:
                self.timeouts += 1
                continue
            if first_ok is not None:
                self.latencies_ms.append((first_ok - t0) * 1e3)
            elif got_error:
                self.errors += 1
            else:
                self.timeouts += 1


# --------------------------------------------------------------------------- the replay


@dataclass
class ReplayResult:
    robot: str
    scans_total: int
    scans_sent: int
    scans_acked: int
    scans_refused: int  # acked with accepted=False
    odom_sent: int
    wall_s: float
    data_s: float
    #: one row per accepted scan, in log order: the log's written stamp, the service's
    #: graph-consistent pose, and the scan's own odometry pose (the "odometry alone" baseline)
    stamps: np.ndarray
    poses: np.ndarray
    odom_poses: np.ndarray
    seqs: np.ndarray
    processing_ms: np.ndarray  # service-side time per accepted scan
    errors: list[ErrorReply] = field(default_factory=list)
    errors_dropped: int = 0
    pose_latency_ms: Optional[np.ndarray] = None  # successful pose queries, ms
    pose_probe_errors: int = 0
    pose_probe_timeouts: int = 0

    @property
    def speedup(self) -> float:
        return self.data_s / self.wall_s if self.wall_s > 0 else float("inf")

    def errors_by_code(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for e in self.errors:
            out[e.code] = out.get(e.code, 0) + 1
        return out


def _odometry(rec: OdomRecord) -> Odometry2D:
    return Odometry2D(stamp=rec.stamp, x=rec.x, y=rec.y, theta=rec.theta, vx=rec.tv, omega=rec.rv)


def _scan(rec: ScanRecord, sensor: str) -> LaserScan2D:
    extra = {"odom": Pose2D(x=rec.odom[0], y=rec.odom[1], theta=rec.odom[2])} if _SUPPORTS_SCAN_ODOM else {}
    return LaserScan2D(stamp=rec.stamp, seq=rec.seq, frame_id=sensor,
                       mount=Pose2D(x=rec.mount[0], y=rec.mount[1], theta=rec.mount[2]),
                       angle_min=rec.angle_min, angle_increment=rec.angle_increment, range_min=0.0,
                       range_max=rec.range_max, ranges=rec.ranges, **extra)


def _check_fresh(session: zenoh.Session, robot: str, timeout: float) -> None:
    try:
        status = query_one(session, keys.robot_status(robot), RobotStatus, timeout)
    except UnknownRobot:
        return
    if status.odom_received or status.scans_received:
        raise BadInput(f"robot {robot!r} already sent {status.odom_received} odometry and "
                       f"{status.scans_received} scans to this service; its time would go backwards "
                       "(replay under another robot name, or restart the service)")


def _resume_point(session: zenoh.Session, robot: str, timeout: float) -> Optional[float]:
    """The stamp of the robot's last stored scan (None: a new robot), once it is restored."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            status = query_one(session, keys.robot_status(robot), RobotStatus, timeout)
        except UnknownRobot:
            return None
        if not status.restoring:
            return status.last_scan_stamp
        if time.monotonic() > deadline:
            raise ServiceUnavailable(f"robot {robot!r} is still restoring its stored map after {timeout:g} s")
        time.sleep(0.1)


def _in_log_order(scans: list, stamps) -> Optional[list]:
    """The log's scan records the trajectory rows stand for: walked in order, so scans that
    share a stamp (the Intel log has some) map to successive records. None if one is missing."""
    out, i = [], 0
    for t in np.round(np.asarray(stamps, float), 6):
        while i < len(scans) and round(scans[i].stamp, 6) != t:
            i += 1
        if i == len(scans):
            return None
        out.append(scans[i])
        i += 1
    return out


@dataclass
class _Streamed:
    tracker: "_AckTracker"
    traj: Trajectory2D
    odom_sent: int
    scans_sent: int
    wall_s: float
    prober: Optional["PoseProber"]


def _stream(session: zenoh.Session, robot: str, messages: list, *, sensor: str, realtime: bool, window: int,
            timeout: float, connect_timeout: float, progress: Optional[Callable[[int, int], None]],
            probe_latency: bool, probe_period: float, resume: bool) -> _Streamed:
    """Publish odometry and scans (LaserScan2D or SpinningSweep) in order with ack flow
    control, then fetch the robot's trajectory. ``resume``: skip what the service holds."""
    total = sum(not isinstance(m, Odometry2D) for m in messages)
    tracker = _AckTracker(robot)
    block = zenoh.CongestionControl.BLOCK  # never let zenoh drop our input under load
    odom_sent = scans_sent = 0
    reported = -1

    def report() -> None:
        nonlocal reported
        if progress is not None and tracker.acked != reported:
            reported = tracker.acked
            progress(reported, total)

    with session.declare_subscriber(keys.ack(robot), tracker.on_ack), \
            session.declare_subscriber(keys.errors(robot), tracker.on_error), \
            session.declare_publisher(keys.odom(robot), congestion_control=block) as odom_pub, \
            session.declare_publisher(keys.scan(robot, sensor), congestion_control=block) as scan_pub:
        wait_for_service(session, connect_timeout, (odom_pub, scan_pub))
        if resume:
            after = _resume_point(session, robot, max(timeout, connect_timeout))
            if after is not None:
                messages = [m for m in messages if m.stamp > after]
        else:
            _check_fresh(session, robot, connect_timeout)
        prober = PoseProber(session, robot, probe_period) if probe_latency else None
        if prober is not None:
            prober.__enter__()
        t_start = time.perf_counter()
        first_stamp = messages[0].stamp if messages else 0.0
        try:
            report()
            for msg in messages:
                if realtime:
                    delay = t_start + (msg.stamp - first_stamp) - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
                if isinstance(msg, Odometry2D):
                    odom_pub.put(wire.encode(msg))
                    odom_sent += 1
                    continue
                tracker.wait(window - 1, timeout, report)
                report()
                data = wire.encode(msg)
                tracker.sent(msg.seq)
                try:
                    scan_pub.put(data)
                except zenoh.ZError as exc:
                    tracker.unsent(msg.seq)
                    raise ServiceUnavailable(f"cannot publish scan {msg.seq}: {exc}") from None
                scans_sent += 1
            tracker.wait(0, timeout, report)  # the last acks
            report()
        finally:
            if prober is not None:
                prober.stop()
        wall = time.perf_counter() - t_start
        traj = query_trajectory(session, robot, timeout)
    return _Streamed(tracker, traj, odom_sent, scans_sent, wall, prober)


def replay_messages(session: zenoh.Session, robot: str, messages, *, sensor: str = "laser",
                    realtime: bool = False, window: int = 8, timeout: float = 30.0,
                    connect_timeout: float = 10.0, progress: Optional[Callable[[int, int], None]] = None,
                    probe_latency: bool = False, probe_period: float = 0.02) -> ReplayResult:
    """Replay time-ordered proto messages (Odometry2D, LaserScan2D, SpinningSweep) as ``robot``:
    a simulator's output, another log format. Rows of the result: the accepted scans."""
    validate_name(robot, "robot")
    validate_name(sensor, "sensor")
    if window < 1:
        raise ValueError("window must be >= 1")
    messages = list(messages)
    scans = {m.seq: m for m in messages if not isinstance(m, Odometry2D)}
    out = _stream(session, robot, messages, sensor=sensor, realtime=realtime, window=window, timeout=timeout,
                  connect_timeout=connect_timeout, progress=progress, probe_latency=probe_latency,
                  probe_period=probe_period, resume=False)
    accepted = [a for a in out.tracker.acks if a.accepted]
    if len(out.traj) != len(accepted):
        raise DataError(f"service trajectory has {len(out.traj)} rows but {len(accepted)} scans were accepted")
    stamps = np.array([scans[a.seq].stamp for a in accepted], dtype=float)
    data_s = messages[-1].stamp - messages[0].stamp if messages else 0.0
    return _result(robot, out, len(scans), data_s, stamps, np.full((len(accepted), 3), np.nan), accepted)


def _result(robot, out: _Streamed, total: int, data_s: float, stamps, odom_poses, accepted) -> ReplayResult:
    tracker, prober = out.tracker, out.prober
    return ReplayResult(
        robot=robot,
        scans_total=total,
        scans_sent=out.scans_sent,
        scans_acked=len(tracker.acks),
        scans_refused=len(tracker.acks) - len(accepted),
        odom_sent=out.odom_sent,
        wall_s=out.wall_s,
        data_s=data_s,
        stamps=np.asarray(stamps, dtype=float),
        poses=np.asarray(out.traj.poses, dtype=float).reshape(-1, 3),
        odom_poses=np.asarray(odom_poses, dtype=float).reshape(-1, 3),
        seqs=np.array([a.seq for a in accepted], dtype=np.int64),
        processing_ms=np.array([a.processing_ms for a in accepted], dtype=float),
        errors=list(tracker.errors),
        errors_dropped=tracker.errors_dropped,
        pose_latency_ms=None if prober is None else np.array(prober.latencies_ms),
        pose_probe_errors=0 if prober is None else prober.errors,
        pose_probe_timeouts=0 if prober is None else prober.timeouts,
    )


def replay_carmen(session: zenoh.Session, robot: str, log_data: CarmenLog, *, realtime: bool = False,
                  window: int = 8, timeout: float = 30.0, connect_timeout: float = 10.0,
                  sensor: str = "laser", progress: Optional[Callable[[int, int], None]] = None,
                  probe_latency: bool = False, probe_period: float = 0.02, resume: bool = False) -> ReplayResult:
    """Replay ``log_data`` as robot ``robot``; see the module docstring.

    ``progress(acked, total)`` is called from this thread as acks come in.
    ``resume``: the robot may already be known (a service restarted on its --data-dir):
    send only what comes after its last stored scan; the result then covers every scan
    the service holds for it, from this replay and before.
    """
    validate_name(robot, "robot")
    validate_name(sensor, "sensor")
    if window < 1:
        raise ValueError("window must be >= 1")
    records = log_data.records
    scans = [r for r in records if isinstance(r, ScanRecord)]
    by_seq = {r.seq: r for r in scans}
    if len(by_seq) != len(scans):
        raise DataError(f"{log_data.path}: scan seq numbers are not unique")
    messages = [_odometry(r) if isinstance(r, OdomRecord) else _scan(r, sensor) for r in records]
    out = _stream(session, robot, messages, sensor=sensor, realtime=realtime, window=window, timeout=timeout,
                  connect_timeout=connect_timeout, progress=progress, probe_latency=probe_latency,
                  probe_period=probe_period, resume=resume)
    tracker, traj = out.tracker, out.traj
    accepted = [a for a in tracker.acks if a.accepted]
    if resume:  # the trajectory also holds scans stored before: take them all, by stamp
        held = _in_log_order(scans, traj.stamps)
        if held is None:
            raise DataError(f"service trajectory of robot {robot!r} has stamps that are not in this log "
                            "(in its order)")
        ms = {a.seq: a.processing_ms for a in accepted}
        accepted = [ScanAck(seq=r.seq, stamp=r.stamp, accepted=True, processing_ms=ms.get(r.seq, 0.0))
                    for r in held]
    if len(traj) != len(accepted):
        raise DataError(f"service trajectory has {len(traj)} rows but {len(accepted)} scans were accepted")
    sent_stamps = np.array([by_seq[a.seq].stamp for a in accepted])
    if len(accepted) and not np.allclose(traj.stamps, sent_stamps, rtol=0, atol=1e-6):
        raise DataError("service trajectory stamps do not match the accepted scans (another sender on "
                        f"robot {robot!r}?)")
    return _result(robot, out, len(scans), log_data.duration,
                   [by_seq[a.seq].stamp_written for a in accepted],
                   np.array([by_seq[a.seq].odom for a in accepted], dtype=float), accepted)
