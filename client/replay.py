"""Replay a recorded stream of messages to a zenloc service, as a robot would send it.

    result = replay_messages(session, "sim1", messages, window=8)    # Odometry2D + scans, in time order

Built on the robot API (client/robot.py): odometry and scans are published in order;
never more than ``window`` scans without their ScanAck; an ack that does not come within
``timeout`` raises ServiceUnavailable, so a scan is never lost silently. At the end the
service's graph-consistent trajectory is fetched. CARMEN logs and ROS bags are replayed
through this by service/replay.py.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
import zenoh

from client.robot import AckTracker, RobotClient, query_one, query_trajectory
from proto import keys
from proto.errors import BadInput, DataError, ServiceUnavailable, UnknownRobot
from proto.models import ErrorReply, Odometry2D, RobotStatus, Trajectory2D
from proto.names import validate_name

__all__ = ["ReplayResult", "PoseProber", "replay_messages", "stream", "result_of", "Streamed"]

log = logging.getLogger("zenloc.replay")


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
    """The stamp of the robot's last stored scan (None: a new robot), once it is restored and
    done with what it had queued: after an ack timeout the service may only have been slow,
    and a scan still in its queue must not be sent twice."""
    deadline = time.monotonic() + timeout
    last = None
    while True:
        try:
            status = query_one(session, keys.robot_status(robot), RobotStatus, timeout)
        except UnknownRobot:
            return None
        now = (status.last_scan_stamp, status.scans_processed, status.scans_rejected)
        if not status.restoring and status.queue_depth == 0 and now == last:
            return status.last_scan_stamp
        last = now if not status.restoring and status.queue_depth == 0 else None
        if time.monotonic() > deadline:
            raise ServiceUnavailable(f"robot {robot!r} is still restoring or busy after {timeout:g} s")
        time.sleep(0.2)


@dataclass
class Streamed:
    tracker: AckTracker
    traj: Trajectory2D
    odom_sent: int
    scans_sent: int
    wall_s: float
    prober: Optional["PoseProber"]


def stream(session: zenoh.Session, robot: str, messages: list, *, sensor: str, realtime: bool, window: int,
           timeout: float, connect_timeout: float, progress: Optional[Callable[[int, int], None]],
           probe_latency: bool, probe_period: float, resume: bool) -> Streamed:
    """Publish odometry and scans (LaserScan2D, SpinningSweep, TurntableFrame) in order with
    ack flow control, then fetch the robot's trajectory. ``resume``: skip what the service holds."""
    total = sum(not isinstance(m, Odometry2D) for m in messages)
    reported = -1
    with RobotClient(session, robot, sensor, max_in_flight=window, timeout=timeout) as client:
        tracker = client.tracker

        def report() -> None:
            nonlocal reported
            if progress is not None and tracker.acked != reported:
                reported = tracker.acked
                progress(reported, total)

        client.wait_for_service(connect_timeout)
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
                    client.send_odometry(msg)
                    continue
                client.send_scan(msg, report)
                report()
            client.wait_acked(timeout, report)  # the last acks
            report()
        finally:
            if prober is not None:
                prober.stop()
        wall = time.perf_counter() - t_start
        traj = query_trajectory(session, robot, timeout)
        return Streamed(tracker, traj, client.odom_sent, client.scans_sent, wall, prober)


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
    out = stream(session, robot, messages, sensor=sensor, realtime=realtime, window=window, timeout=timeout,
                  connect_timeout=connect_timeout, progress=progress, probe_latency=probe_latency,
                  probe_period=probe_period, resume=False)
    accepted = [a for a in out.tracker.acks if a.accepted]
    if len(out.traj) != len(accepted):
        raise DataError(f"service trajectory has {len(out.traj)} rows but {len(accepted)} scans were accepted")
    stamps = np.array([scans[a.seq].stamp for a in accepted], dtype=float)
    data_s = messages[-1].stamp - messages[0].stamp if messages else 0.0
    return result_of(robot, out, len(scans), data_s, stamps, np.full((len(accepted), 3), np.nan), accepted)


def result_of(robot, out: Streamed, total: int, data_s: float, stamps, odom_poses, accepted) -> ReplayResult:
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
