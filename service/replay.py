"""Replay a recorded log (a CARMEN log, a ROS bag) to a zenloc service, as its robot would.

    result = replay_carmen(session, "intel", read_carmen(path), window=8)
    write_tum("out.tum", result.stamps, result.poses)

The log's records become proto messages (odometry and scans in file order, with the
repaired ``stamp``) and go through client/replay.py; the service's trajectory rows are
mapped back to the log's written stamps (the ground-truth relations refer to those).
"""

from __future__ import annotations

import logging
from typing import Callable, Optional

import numpy as np
import zenoh
from pydantic import ValidationError

from client.replay import ReplayResult, replay_messages, result_of, stream
from formats.carmen import CarmenLog, OdomRecord, ScanRecord
from proto.errors import DataError, first_problem
from proto.models import LaserScan2D, Odometry2D, Pose2D, ScanAck
from proto.names import validate_name

__all__ = ["replay_carmen", "replay_log"]

log = logging.getLogger("zenloc.replay")


def _odometry(rec: OdomRecord) -> Odometry2D:
    return Odometry2D(stamp=rec.stamp, x=rec.x, y=rec.y, theta=rec.theta, vx=rec.tv, omega=rec.rv)


def _scan(rec: ScanRecord, sensor: str) -> LaserScan2D:
    extra = {"odom": Pose2D(x=rec.odom[0], y=rec.odom[1], theta=rec.odom[2])}
    return LaserScan2D(stamp=rec.stamp, seq=rec.seq, frame_id=sensor,
                       mount=Pose2D(x=rec.mount[0], y=rec.mount[1], theta=rec.mount[2]),
                       angle_min=rec.angle_min, angle_increment=rec.angle_increment, range_min=0.0,
                       range_max=rec.range_max, ranges=rec.ranges, **extra)


def _messages(records, sensor: str) -> tuple[list, list]:
    """The records as proto messages, and the records no message can carry (a value the wire
    refuses), each skipped with a warning rather than ending the replay."""
    out, unusable = [], []
    for r in records:
        try:
            out.append(_odometry(r) if isinstance(r, OdomRecord) else _scan(r, sensor))
        except ValidationError as exc:
            unusable.append(r)
            if len(unusable) <= 3:
                log.warning("log line %s skipped: %s", getattr(r, "line", "?"), first_problem(exc))
    if unusable:
        log.warning("%d log records skipped: no message can carry them", len(unusable))
    return out, unusable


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
    messages, unusable = _messages(records, sensor)
    if unusable:
        bad = {id(r) for r in unusable}
        scans = [r for r in scans if id(r) not in bad]
        by_seq = {r.seq: r for r in scans}
    out = stream(session, robot, messages, sensor=sensor, realtime=realtime, window=window, timeout=timeout,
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
    return result_of(robot, out, len(scans), log_data.duration,
                   [by_seq[a.seq].stamp_written for a in accepted],
                   np.array([by_seq[a.seq].odom for a in accepted], dtype=float), accepted)


def replay_log(session: zenoh.Session, name: str, data, **kw) -> ReplayResult:
    """replay_carmen for a CARMEN log; replay_messages for a ROS bag (formats/rosbag.py), with the
    scans' odometry poses (where the bag's tf gives them) as the "odometry alone" baseline."""
    from formats.rosbag import BagStream  # noqa: PLC0415

    if not isinstance(data, BagStream):
        return replay_carmen(session, name, data, **kw)
    result = replay_messages(session, name, data.messages, **kw)
    odom = {s.seq: s.odom for s in data.scans}
    if all(odom[q] is not None for q in result.seqs):
        result.odom_poses = np.array([(odom[q].x, odom[q].y, odom[q].theta) for q in result.seqs]).reshape(-1, 3)
    return result
