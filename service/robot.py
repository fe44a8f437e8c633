"""One robot in the service: its bounded queue, its worker thread, its pipeline backend, what
it publishes and the snapshots its queries are answered from.

    zenoh input thread ─► submit(): queue room, else Backpressure (never blocks)
    worker thread ─► _input(): decode, validate, order checks (_admit) ─► backend.add_odometry / add
        ├─► zenloc/<robot>/pose    PoseEstimate2D per odometry message (and after each scan's correction)
        ├─► zenloc/<robot>/tf      Transform2D map -> odom when a correction moved it
        ├─► zenloc/<robot>/revision MapRevision when a scan changed its map (keyframe, loop; 3D: any)
        ├─► zenloc/<robot>/ack     ScanAck per scan (ZenlocService._ack)
        └─► zenloc/<robot>/errors  ErrorReply per refused input (ZenlocService._refuse)
    snapshots: the latest pose and tf (encoded, ready to reply), the fused pose history (for
    ``pose?stamp=``): read by the query handlers without waiting for the worker
    supervision: a robot whose pipeline process died (a crash, the OOM killer, kill -9: every
    robot pinned to that pool worker at once) gets a new handle at once, on a live or restarted
    worker (``supervise``, on the robot's thread: before each message, when a call fails, and
    when the service's supervisor thread sees it), restored from the store; the message it
    died under is tried once more (a scan the store already holds is acked, not redone)
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, deque
from typing import TYPE_CHECKING, Callable, Optional

import numpy as np
import zenoh

from pipelines.contract import Counters
from pipelines.history import PoseHistory
from proto import keys, wire
from proto.errors import (Backpressure, BadInput, NotReady, ProtoError, ServiceUnavailable, StampJump, TimeBackwards,
                          ZenlocError)
from proto.models import (LaserScan2D, LoopClosures2D, MapRevision, Odometry2D, PoseEstimate2D, RobotStatus,
                          SpinningSweep, Trajectory2D, Transform2D, TurntableFrame)
from proto.registry import ODOMETRY_TYPES, SCAN_TYPES, plural, sensor_kind
from proto.se2 import map_to_odom
from service.workers import WorkerFailed

if TYPE_CHECKING:
    from service.server import ZenlocService

__all__ = ["Robot", "estimate"]

log = logging.getLogger("zenloc.service")

_KIND_FIELD = {"odom": "odom", "scan": "scans"}


def covariance(c) -> np.ndarray:
    """Exactly symmetric, PSD 3x3 (filters drift by round-off; the wire model is strict)."""
    c = np.asarray(c, dtype=np.float64).reshape(3, 3)
    c = 0.5 * (c + c.T)
    w, v = np.linalg.eigh(c)
    if w.min() < 0.0:
        c = (v * np.maximum(w, 0.0)) @ v.T
        c = 0.5 * (c + c.T)
    return c


def estimate(stamp: float, pose, cov, source: str, frame_id: str = "map") -> PoseEstimate2D:
    return PoseEstimate2D(stamp=stamp, x=float(pose[0]), y=float(pose[1]), theta=float(pose[2]),
                          covariance=covariance(cov), source=source, frame_id=frame_id)


_estimate = estimate


class Robot:
    """A robot's queue, worker thread, pipeline backend, counters and query snapshot."""

    def __init__(self, service: "ZenlocService", name: str, backend):
        self.service = service
        self.name = name
        self.backend = backend
        self.max_queue = service.max_queue
        #: from this queue length on, a new odometry message replaces a queued one right before it
        self.coalesce_from = max(1, self.max_queue // 4)
        session = service.session
        self.pose_pub = session.declare_publisher(keys.pose(name))
        # Acks drive the replay's flow control: block rather than drop under congestion.
        self.ack_pub = session.declare_publisher(keys.ack(name), congestion_control=zenoh.CongestionControl.BLOCK)
        self.err_pub = session.declare_publisher(keys.errors(name))
        self.tf_pub = session.declare_publisher(keys.tf(name))
        self.rev_pub = session.declare_publisher(keys.revision(name))
        self.revision = 0  # of its map: MapRevision, published when a scan changed it
        self._map_mark: Optional[tuple] = None

        self.cond = threading.Condition()  # guards everything below up to the snapshot
        self.queue: deque = deque()
        self.requests: deque[Callable[[], None]] = deque()
        self.busy = False
        self.exited = False
        self.stopping = False
        self.discard = True
        self.sensor: Optional[str] = None
        self.scan_type: Optional[type] = None  # of its first scan, like the sensor: one kind per robot
        self.last_in = {"odom": -math.inf, "scan": -math.inf}
        self.last_in_at = {"odom": -math.inf, "scan": -math.inf}  # time.monotonic() of each last_in
        self.counts: Counter = Counter()
        self.errors_by_code: Counter = Counter()
        self.last_stamp: Optional[float] = None
        self.last_scan_stamp: Optional[float] = None
        self.restoring = False
        self.restart_requested = False  # the service's supervisor asked the worker to replace the backend
        #: the last scan of the store it was restored from: a scan up to it that comes again (sent
        #: to two hosts while they changed owners, or resent after a crash) is acked, not redone
        self.stored_through: Optional[float] = None
        #: (stamp, seq) of the last scan processed: the same scan again (resent: its ack was lost
        #: with a closed session) is acked, not processed twice (a log's scans may share a stamp)
        self.last_scan_key: Optional[tuple] = None
        self.pipeline = Counters()  # the pipeline's counters after its last scan (keyframes, loops, fix)

        self.snap_lock = threading.Lock()  # the pose queryable's view, never held for long
        self.latest: Optional[bytes] = None  # encoded PoseEstimate2D, ready to reply
        self.latest_tf: Optional[bytes] = None  # encoded Transform2D map -> odom
        self._map_odom: Optional[np.ndarray] = None  # the last one published, [x, y, theta]
        self.history = PoseHistory()

        self.thread = threading.Thread(target=self._run, name=f"zenloc-{name}", daemon=True)

    # -- called from zenoh callback threads ----------------------------------------------------
    def note_received(self, kind: Optional[str]) -> None:
        if kind is None:
            return
        with self.cond:
            self.counts[f"{_KIND_FIELD[kind]}_received"] += 1

    def note_rejected(self, kind: Optional[str], code: str) -> None:
        with self.cond:
            if kind is not None:
                self.counts[f"{_KIND_FIELD[kind]}_rejected"] += 1
            self.errors_by_code[code] += 1

    def submit(self, kind: str, payload, key: str, sensor: Optional[str]) -> None:
        """Enqueue an input (its bytes, or the message when already decoded) or raise Backpressure.

        Only this runs on zenoh's input thread, which every robot shares: decoding and
        checking happen on this robot's own worker (``_input``), so a robot flooding big or
        bad messages spends its own time, not the others'."""
        with self.cond:
            if self.stopping:
                raise ServiceUnavailable("the service is shutting down")
            if kind == "odom" and len(self.queue) >= self.coalesce_from and self.queue[-1][0] == "odom":
                # A dense odometry stream (50 Hz, 60 messages per scan) is small and superseded
                # by its next message: behind, the robot keeps the newest odometry between two
                # scans instead of refusing any, and the order against scans holds.
                self.queue[-1] = (kind, payload, key, sensor)
                self.counts["odom_coalesced"] += 1
                return
            limit = self.max_queue if kind == "scan" else 2 * self.max_queue + self.coalesce_from
            if len(self.queue) >= limit:
                raise Backpressure(f"robot {self.name!r} is {len(self.queue)} messages behind (queue limit "
                                   f"{self.max_queue}); {kind} refused, slow down or wait for acks")
            self.queue.append((kind, payload, key, sensor))
            self.cond.notify_all()

    def _admit(self, kind: str, msg, sensor: Optional[str]) -> None:
        """On the worker, in arrival order: refuse what would corrupt the robot's stream."""
        with self.cond:
            if kind == "scan" and self.sensor is not None and sensor != self.sensor:
                raise BadInput(
                    f"only one laser per robot is supported for now: robot {self.name!r} already "
                    f"uses sensor {self.sensor!r}, so scans from sensor {sensor!r} are refused")
            if kind == "scan" and self.scan_type is not None and type(msg) is not self.scan_type:
                # here, not in the pipeline: queued, its stamp would already have moved the robot's clock
                raise BadInput(f"robot {self.name!r} maps with {self.scan_type.__name__} messages; "
                               f"{plural(type(msg))} are refused")
            last = self.last_in[kind]
            if msg.stamp < last:
                raise TimeBackwards(f"{kind} stamp {msg.stamp:.6f} is before the previous {last:.6f}")
            self._check_jump(kind, msg.stamp)
            if kind == "scan":
                self.sensor, self.scan_type = sensor, type(msg)
            self.last_in[kind] = msg.stamp
            self.last_in_at[kind] = time.monotonic()
            self.last_stamp = msg.stamp if self.last_stamp is None else max(self.last_stamp, msg.stamp)

    def _input(self, kind: str, payload, key: str, sensor: Optional[str]) -> None:
        msg = None
        try:
            msg = wire.decode(payload, expected=ODOMETRY_TYPES if kind == "odom" else SCAN_TYPES) \
                if isinstance(payload, bytes) else payload
            if kind == "scan" and ((self.stored_through is not None and msg.stamp <= self.stored_through)
                                   or self.last_scan_key == (msg.stamp, msg.seq)):
                with self.cond:
                    self.counts["scans_already_stored"] += 1
                self.service._ack(self.name, msg, accepted=True, processing_ms=0.0)
                return
            self._admit(kind, msg, sensor)
        except (ProtoError, ZenlocError) as exc:
            self.service._refuse(self, self.name, kind, key, exc, seq=getattr(msg, "seq", None))
            if kind == "scan" and msg is not None:
                self.service._ack(self.name, msg, accepted=False, processing_ms=0.0)
            return
        (self._odometry if kind == "odom" else self._scan)(msg, key)

    def _check_jump(self, kind: str, stamp: float) -> None:
        """Refuse a stamp further ahead of the robot's stream than max_stamp_jump plus the wall time
        since (a robot back after a day is fine; one message a year ahead is not). Called with cond held."""
        ref = kind if self.last_in[kind] > -math.inf else ("scan" if kind == "odom" else "odom")
        last = self.last_in[ref]
        if last == -math.inf:
            return
        elapsed = time.monotonic() - self.last_in_at[ref]  # inf for a stamp restored from the store
        if stamp - last > self.service.max_stamp_jump + elapsed:
            raise StampJump(f"{kind} stamp {stamp:.6f} is {stamp - last:.0f} s after the previous {ref} stamp "
                            f"{last:.6f}: more than max_stamp_jump ({self.service.max_stamp_jump:g} s) plus the "
                            f"{elapsed:.0f} s passed since")

    def request(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` on the worker before its next message (it owns the pipeline)."""
        with self.cond:
            if self.exited or not self.thread.is_alive():
                raise ServiceUnavailable(f"robot {self.name!r} worker is not running")
            self.requests.append(fn)
            self.cond.notify_all()

    def pose_reply(self, stamp: Optional[float]) -> bytes:
        if stamp is None:
            data = self.latest
            if data is None:
                raise NotReady(f"robot {self.name!r} has no pose yet (needs odometry)")
            return data
        with self.snap_lock:
            found = self.history.at(stamp)
            span = (self.history.stamps[0], self.history.stamps[-1]) if len(self.history) else None
        if found is None:
            where = f"[{span[0]:.6f}, {span[1]:.6f}]" if span else "empty (no fused pose yet)"
            raise NotReady(f"no pose for robot {self.name!r} at {stamp:.6f}: the buffered span is {where}")
        pose, cov = found
        return wire.encode(_estimate(stamp, pose, cov, "fused"))

    def tf_reply(self) -> bytes:
        data = self.latest_tf
        if data is None:
            raise NotReady(f"robot {self.name!r} has no map -> odom transform yet (needs a scan and odometry)")
        return data

    def status(self) -> RobotStatus:
        with self.cond:
            c, p = self.counts, self.pipeline
            return RobotStatus(
                name=self.name,
                odom_received=c["odom_received"], odom_rejected=c["odom_rejected"],
                odom_coalesced=c["odom_coalesced"],
                scans_received=c["scans_received"], scans_processed=c["scans_processed"],
                scans_rejected=c["scans_rejected"], keyframes=p.keyframes,
                loop_closures_accepted=p.loops_accepted, loop_closures_rejected=p.loops_rejected,
                queue_depth=len(self.queue), last_stamp=self.last_stamp, last_scan_stamp=self.last_scan_stamp,
                restoring=self.restoring, mode=p.mode, loop_closures_pending=p.loops_pending,
                loop_precision=p.loop_precision, loop_closures_violated=p.loops_violated,
                localized=p.localized, relocalizations=p.relocalizations,
                degenerate_scans=p.degenerate_scans, sparse_scans=p.sparse_scans,
                errors_by_code=dict(self.errors_by_code), worker_restarts=c["worker_restarts"],
                host=self.service.holder if self.service.fleet is not None else None,
            )

    # -- the worker ----------------------------------------------------------------------------
    def start(self) -> None:
        self.thread.start()

    def stop(self, discard: bool) -> None:
        with self.cond:
            self.stopping = True
            self.discard = discard
            self.cond.notify_all()

    def wait_idle(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        with self.cond:
            while self.queue or self.requests or self.busy:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self.cond.wait(remaining)
        return True

    def _run(self) -> None:
        while True:
            with self.cond:
                while not (self.queue or self.requests or self.stopping):
                    self.cond.wait()
                if self.requests:
                    item = self.requests.popleft()
                elif self.queue and not (self.stopping and self.discard):
                    item = self.queue.popleft()
                else:
                    discarded = list(self.queue)
                    self.queue.clear()
                    self.exited = True
                    self.cond.notify_all()
                    break
                self.busy = True
            try:
                self.supervise()
                if callable(item):
                    item()
                else:
                    self._input(*item)
            except Exception:  # a bug, not bad input: keep the robot alive
                log.exception("robot %s: unexpected error in worker", self.name)
            finally:
                with self.cond:
                    self.busy = False
                    self.cond.notify_all()
        if discarded:
            # not silent either: each gets its error reply (and each scan its ack)
            log.info("robot %s: discarding %d queued messages at shutdown", self.name, len(discarded))
            exc = ServiceUnavailable("the service is shutting down; message discarded unprocessed")
            for kind, payload, key, _ in discarded:
                self.service._refuse_unread(self, self.name, kind, key, payload, exc)

    def _failed(self, kind: str, key: str, exc: BaseException, seq: Optional[int] = None) -> None:
        if isinstance(exc, WorkerFailed) or not isinstance(exc, (ZenlocError, ProtoError)):
            log.error("robot %s: %s on %s failed in the pipeline: %s", self.name, kind, key, exc,
                      exc_info=None if isinstance(exc, WorkerFailed) else exc)
        self.service._refuse(self, self.name, kind, key, exc, seq=seq)

    # -- supervision -----------------------------------------------------------------------------
    def backend_dead(self) -> bool:
        alive = getattr(self.backend, "alive", None)  # a process backend; a thread backend cannot die alone
        return alive is not None and getattr(self.backend, "assigned", True) and not alive()

    def supervise(self) -> bool:
        """On the robot's thread: if its pipeline process died (or its pipeline could not be
        made), give it a new one on a live pool worker (a durable robot's is restored from the
        store there, and its counters are taken over); True if it did."""
        self.restart_requested = False
        if not self.backend_dead() or self.stopping:
            return False
        return self._replace_backend(self.backend.why_dead())

    def _replace_backend(self, why: str) -> bool:
        old = self.backend
        service = self.service
        if not service._running:
            return False
        try:  # first: on a live worker the old handle still holds the robot's store lock
            old.close(0.5)
        except Exception:
            log.debug("closing the old backend failed", exc_info=True)
        with service._lock:
            if not service._running:
                return False
            self.backend = service._backend(self.name)
        with self.cond:
            self.counts["worker_restarts"] += 1
            n = self.counts["worker_restarts"]
        durable = service.store is not None
        log.warning("robot %s: %s; started another pipeline (restart %d)%s", self.name, why, n,
                    ", restoring it from the store" if durable else
                    "; without a store (--data-dir, --store) its map starts over")
        if durable:
            self.restoring = True
            self.resume()
        return True

    def _fenced(self, exc: BaseException) -> bool:
        """The store refused a write: another host took this robot's lease (service/store_pg.py).
        If this host still owns the robot (the fleet's settled view), it takes the lease back by
        opening the store again (its pipeline restored from what the store holds)."""
        if "zenloc fence:" not in str(exc) or self.stopping or not self.service.owns(self.name):
            return False
        return self._replace_backend(f"its store write was fenced off ({exc})")

    def _supervised(self, call: Callable, stored: Optional[float] = None):
        """``call()`` on the backend; if the process dies under it, once more on its replacement.
        ``stored``: a scan's stamp: if the replacement's store already holds it (committed just
        before the process died), it is not redone: None is returned."""
        try:
            return call()
        except WorkerFailed:
            if not self.supervise():
                raise
        except ServiceUnavailable as exc:
            if not self._fenced(exc):
                raise
        if stored is not None and self.last_scan_stamp is not None and self.last_scan_stamp >= stored:
            return None
        return call()

    def _odometry(self, msg: Odometry2D, key: str) -> None:
        try:
            out = self._supervised(lambda: self.backend.add_odometry(msg.stamp, msg.x, msg.y, msg.theta))
            if out.in_map:
                est = _estimate(msg.stamp, out.pose, out.covariance, "fused")
            else:  # no scan yet: no map frame, report odometry as it is
                est = _estimate(msg.stamp, (msg.x, msg.y, msg.theta), out.covariance, "odometry", frame_id="odom")
            data = wire.encode(est)
        except Exception as exc:
            self._failed("odom", key, exc)
            return
        with self.snap_lock:
            if est.source == "fused":
                self.history.append(msg.stamp, est.as_array(), est.covariance)
            self.latest = data
        self.pose_pub.put(data)
        if est.source == "fused":
            self._publish_map_odom(msg, est)

    def _publish_map_odom(self, odom: Odometry2D, est: PoseEstimate2D) -> None:
        """map -> odom, published when it moved (after corrections: between scans the fuser only
        composes odometry, so it stays put)."""
        correction = map_to_odom((est.x, est.y, est.theta), (odom.x, odom.y, odom.theta))
        last = self._map_odom
        if last is not None and abs(last[0] - correction[0]) < 1e-4 and abs(last[1] - correction[1]) < 1e-4 \
                and abs(math.remainder(last[2] - correction[2], math.tau)) < 1e-5:
            return
        self._map_odom = correction
        data = wire.encode(Transform2D(stamp=odom.stamp, x=correction[0], y=correction[1], theta=correction[2]))
        self.latest_tf = data
        self.tf_pub.put(data)

    def _scan(self, msg: LaserScan2D | SpinningSweep | TurntableFrame, key: str) -> None:
        t0 = time.perf_counter()
        try:
            done = self._supervised(lambda: self.backend.add(msg), stored=msg.stamp)
            if done is None:  # the store held it already: acknowledged now, as committed before the crash
                log.warning("robot %s: scan %d was stored before its pipeline process died: acked", self.name,
                            msg.seq)
                with self.cond:
                    self.last_scan_stamp = max(self.last_scan_stamp or msg.stamp, msg.stamp)
                self.service._ack(self.name, msg, accepted=True, processing_ms=(time.perf_counter() - t0) * 1e3)
                return
            out, counters = done
            pose = _estimate(msg.stamp, out.pose, out.covariance, "graph")
            if out.fused is not None:
                f = out.fused
                data = wire.encode(_estimate(f.stamp, f.pose, f.covariance, "fused"))
                with self.snap_lock:
                    self.latest = data
                self.pose_pub.put(data)
        except Exception as exc:
            self._failed("scan", key, exc, seq=msg.seq)
            self.service._ack(self.name, msg, accepted=False, processing_ms=(time.perf_counter() - t0) * 1e3)
            return
        with self.cond:
            self.counts["scans_processed"] += 1
            self.last_scan_stamp = msg.stamp
            self.last_scan_key = (msg.stamp, msg.seq)
            self.pipeline = counters
        # the revision before the ack: a robot (or a test) acting on its ack finds the worker
        # taking its next message at once, as before revisions existed
        self._publish_revision(msg, counters)
        self.service._ack(self.name, msg, accepted=True, pose=pose, processing_ms=out.processing_ms)

    def _publish_revision(self, msg, counters) -> None:
        """MapRevision when this scan changed the robot's map: a new keyframe or loop closure (a
        2D robot's other scans leave its map as it was), any scan of a 3D robot."""
        kind = sensor_kind(type(msg))
        mark = (counters.keyframes, counters.loops_accepted, counters.loops_rejected) if kind == "laser2d" \
            else counters.scans_processed
        if mark == self._map_mark:
            return
        self._map_mark = mark
        self.revision += 1
        try:
            self.rev_pub.put(wire.encode(MapRevision(robot=self.name, stamp=msg.stamp, revision=self.revision,
                                                     kind=kind, keyframes=counters.keyframes,
                                                     loop_closures_accepted=counters.loops_accepted)))
        except Exception:
            log.debug("robot %s: could not publish its map revision", self.name, exc_info=True)

    def loops_reply(self) -> bytes:
        """zenloc/<robot>/loops (on the worker): the accepted loop closures at the graph's poses."""
        stamp, segments = self.backend.loops()
        return wire.encode(LoopClosures2D(robot=self.name, stamp=max(0.0, stamp), revision=self.revision,
                                          segments=segments))

    def resume(self) -> None:
        """On the worker, first thing: take over the counters of a pipeline restored from its store."""
        try:
            counters = self.backend.counters()
        except Exception as exc:
            log.error("robot %s: cannot read its restored state: %s", self.name, exc)
            return
        finally:
            self.restoring = False
        with self.cond:
            self.pipeline = counters
            self.counts["scans_processed"] = counters.scans_processed
            self.last_scan_stamp = counters.last_scan_stamp
            if counters.last_scan_stamp is not None:
                self.last_in["scan"] = max(self.last_in["scan"], counters.last_scan_stamp)
                self.stored_through = counters.last_scan_stamp

    def trajectory(self) -> Trajectory2D:
        stamps, poses = self.backend.trajectory()
        return Trajectory2D(robot=self.name, stamps=stamps, poses=poses)

    def close(self, timeout: float) -> None:
        self.backend.close(timeout)

    def undeclare(self) -> None:
        for pub in (self.pose_pub, self.tf_pub, self.ack_pub, self.err_pub, self.rev_pub):
            try:
                pub.undeclare()
            except Exception:  # session already closed
                pass
