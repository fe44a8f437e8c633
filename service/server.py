"""The zenloc service: zenoh in, RobotPipeline per robot, zenoh out.

    robots ── zenloc/<robot>/odom, zenloc/<robot>/scan/<sensor> ──► one callback subscriber
              (zenoh's input thread, shared by every robot): key, size, queue room - a known
              robot's bytes are queued as they came; a new robot's first message is decoded
              here (only a valid message makes a robot)
    per-robot worker thread ◄── bounded queue (odometry + scans, in arrival order)
        │   decode, validate, order checks, then its RobotPipeline, in a child process of
        │   its own (or a thread: workers="thread")
        ├─► zenloc/<robot>/pose    PoseEstimate2D per odometry message
        ├─► zenloc/<robot>/tf      Transform2D map -> odom when a correction moved it
        ├─► zenloc/<robot>/ack     ScanAck per scan (accepted or not: replay flow control)
        └─► zenloc/<robot>/errors  ErrorReply per refused input
    queryables: zenloc/*/pose (snapshot, never waits on the worker), zenloc/*/tf,
    zenloc/*/trajectory, map, relocalize, explore, plan (computed by the worker between two
    messages), zenloc/*/status, zenloc/status

Bad input never reaches a pipeline: it is counted, logged (rate-limited) and
answered with an ErrorReply on the robot's errors key (or only logged and
counted when the key does not even name a valid robot). A full queue refuses a
message unread, answering it from its header (wire.peek).

Embedding::

    with ZenlocService(ZenohSettings(listen=["tcp/127.0.0.1:7447"])) as service:
        service.run_forever()
"""

from __future__ import annotations

import functools
import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from collections import Counter, deque
from typing import Callable, Optional

import numpy as np
import zenoh
from pydantic import BaseModel, ConfigDict, Field

from proto import keys, wire
from proto.errors import InvalidKey, MessageTooLarge, ProtoError, ValidationFailed
from proto.models import (
    ErrorReply,
    LaserScan2D,
    Odometry2D,
    PoseEstimate2D,
    RelocalizeResult2D,
    RobotStatus,
    ScanAck,
    ServiceStatus,
    SpinningSweep,
    Trajectory2D,
    Transform2D,
    TurntableFrame,
    parse_map_query,
    parse_plan_query,
    parse_pose_query,
    parse_relocalize_query,
)
from proto.names import is_valid_name

from proto.errors import (Backpressure, BadInput, DataError, NotReady, ServiceUnavailable, StampJump,
    TimeBackwards, UnknownRobot, ZenlocError)
from pipelines.history import PoseHistory
from service.durable import durable_pipeline
from pipelines.localization2d import LocalizationConfig, localization_pipeline
from pipelines.mapping2d import PipelineConfig, RobotPipeline
from service.store import read_map, stored_robots
from client.session import DEFAULT_SERVE_LISTEN, ZenohSettings, make_config
from service.workers import LocalBackend, ProcessBackend, WorkerFailed, default_pipeline

__all__ = ["VERSION", "ServiceConfig", "ZenlocService", "main"]

log = logging.getLogger("zenloc.service")

try:
    from importlib.metadata import version as _version

    VERSION = _version("zenloc")
except Exception:  # not installed (running from a checkout)
    VERSION = "0.1.0"

DEFAULT_MAX_QUEUE = 256
DEFAULT_MAX_ROBOTS = 64
# A MAX_BEAMS scan is ~33 KiB, a 60 x 1,081 spinning-laser sweep ~260 KiB; 4 MiB leaves a
# denser 3D sensor room and still bounds what one message can cost.
DEFAULT_MAX_INPUT_BYTES = 4 << 20
# Logs have gaps (fr-clinic: 198 s without a message); an hour more than the wall time since
# is still a log, a stamp 1e6 s ahead a broken clock or a bad message.
DEFAULT_MAX_STAMP_JUMP = 3600.0
_SCAN_TYPES = (LaserScan2D, SpinningSweep, TurntableFrame)
_SCAN_WORDS = {LaserScan2D: "2D laser scans", SpinningSweep: "sweeps", TurntableFrame: "turntable frames"}


class ServiceConfig(BaseModel):
    """Everything ``zenloc serve --config FILE.json`` can set (flags override it)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    zenoh: ZenohSettings = ZenohSettings(listen=DEFAULT_SERVE_LISTEN)
    pipeline: PipelineConfig = PipelineConfig()
    max_queue: int = Field(DEFAULT_MAX_QUEUE, ge=1, description="messages queued per robot before backpressure")
    max_robots: int = Field(DEFAULT_MAX_ROBOTS, ge=1)
    max_input_bytes: int = Field(DEFAULT_MAX_INPUT_BYTES, ge=1024)
    max_stamp_jump: float = Field(
        DEFAULT_MAX_STAMP_JUMP, gt=0,
        description="seconds a robot's odometry (scan) stamp may run ahead of its previous odometry (scan) "
                    "stamp, or of its other kind before the first, beyond the wall time passed since: further "
                    "is refused (stamp_jump), because once taken every later message would be 'time going "
                    "backwards'")
    status_every: float = Field(30.0, gt=0, description="seconds between status log lines")
    data_dir: Optional[str] = Field(None, description="durable store directory: one DIR/<robot>.zlmap per robot, "
                                                      "written before each scan is acked, resumed on start")
    map: Optional[str] = Field(None, description="a saved map (zenloc map save): every robot localizes on it, "
                                                 "frozen, instead of mapping")
    localization: LocalizationConfig = LocalizationConfig()


# --------------------------------------------------------------------------- helpers


class _LogLimiter:
    """At most one log line per (robot, code) every ``interval`` seconds, with a suppressed count."""

    def __init__(self, logger: logging.Logger, interval: float = 5.0, max_keys: int = 4096):
        self.logger = logger
        self.interval = interval
        self.max_keys = max_keys
        self._lock = threading.Lock()
        self._state: dict[tuple, list] = {}

    def warning(self, key: tuple, message: str, level: int = logging.WARNING) -> None:
        now = time.monotonic()
        with self._lock:
            state = self._state.get(key)
            if state is not None and now - state[0] < self.interval:
                state[1] += 1
                return
            suppressed = state[1] if state is not None else 0
            if len(self._state) >= self.max_keys:  # keys come from peers: bound them
                self._state.clear()
            self._state[key] = [now, 0]
        if suppressed:
            message += f" (+{suppressed} similar in the last {self.interval:.0f} s)"
        self.logger.log(level, "%s", message)


def _covariance(c) -> np.ndarray:
    """Exactly symmetric, PSD 3x3 (filters drift by round-off; the wire model is strict)."""
    c = np.asarray(c, dtype=np.float64).reshape(3, 3)
    c = 0.5 * (c + c.T)
    w, v = np.linalg.eigh(c)
    if w.min() < 0.0:
        c = (v * np.maximum(w, 0.0)) @ v.T
        c = 0.5 * (c + c.T)
    return c


def _estimate(stamp: float, pose, cov, source: str, frame_id: str = "map") -> PoseEstimate2D:
    return PoseEstimate2D(stamp=stamp, x=float(pose[0]), y=float(pose[1]), theta=float(pose[2]),
                          covariance=_covariance(cov), source=source, frame_id=frame_id)


def _check_no_parameters(query: zenoh.Query) -> None:
    text = str(query.parameters)
    for item in text.replace("&", ";").split(";"):
        name = item.partition("=")[0]
        if name and not name.startswith("_"):  # "_..." is zenoh-reserved
            raise ValidationFailed(f"unknown selector parameter {name[:64]!r} (this query takes none)",
                                   [(name[:64], "unknown parameter")])


def _robot_chunk(key: str) -> Optional[str]:
    """The robot name of a (possibly invalid) zenloc key, if that chunk is a valid name."""
    parts = key.split("/")
    if len(parts) >= 3 and parts[0] == keys.PREFIX and is_valid_name(parts[1]):
        return parts[1]
    return None


#: what the input subscriber listens to; _input_kind sorts it out
INPUT_ALL = keys.INPUT_ALL
_OUTPUT_KINDS = frozenset(("pose", "tf", "ack", "errors", "status", "trajectory", "map", "relocalize"))


def _input_kind(key: str) -> Optional[str]:
    """ "odom", "scan", "output" (a zenloc output key: not for us) or None (not a zenloc key)."""
    parts = key.split("/", 3)
    if len(parts) >= 3 and parts[2] in ("odom", "scan"):
        return parts[2]
    if (len(parts) == 3 and parts[2] in _OUTPUT_KINDS) or (len(parts) == 2 and parts[1] == "status"):
        return "output"
    return None


def _has_wildcard(key: str) -> bool:
    return "*" in key


_KIND_FIELD = {"odom": "odom", "scan": "scans"}


@dataclass(frozen=True, slots=True)
class _Unread:
    """What a refused, undecoded scan's ack needs (from its header)."""
    seq: int
    stamp: float


# --------------------------------------------------------------------------- pipeline backends
#
# --------------------------------------------------------------------------- one robot


class _Robot:
    """A robot's queue, worker thread, pipeline backend, counters and query snapshot."""

    def __init__(self, service: "ZenlocService", name: str, backend):
        self.service = service
        self.name = name
        self.backend = backend
        self.max_queue = service.max_queue
        session = service.session
        self.pose_pub = session.declare_publisher(keys.pose(name))
        # Acks drive the replay's flow control: block rather than drop under congestion.
        self.ack_pub = session.declare_publisher(keys.ack(name), congestion_control=zenoh.CongestionControl.BLOCK)
        self.err_pub = session.declare_publisher(keys.errors(name))
        self.tf_pub = session.declare_publisher(keys.tf(name))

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
        self.extras: dict = {}  # the backend's status extras from the last scan (loop precision, fix)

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
            if len(self.queue) >= self.max_queue:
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
                               f"{_SCAN_WORDS[type(msg)]} are refused")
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
            msg = wire.decode(payload, expected=Odometry2D if kind == "odom" else _SCAN_TYPES) \
                if isinstance(payload, bytes) else payload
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
            c = self.counts
            return RobotStatus(
                name=self.name,
                odom_received=c["odom_received"], odom_rejected=c["odom_rejected"],
                scans_received=c["scans_received"], scans_processed=c["scans_processed"],
                scans_rejected=c["scans_rejected"], keyframes=c["keyframes"],
                loop_closures_accepted=c["loops_accepted"], loop_closures_rejected=c["loops_rejected"],
                queue_depth=len(self.queue), last_stamp=self.last_stamp, last_scan_stamp=self.last_scan_stamp,
                restoring=self.restoring, mode=self.extras.get("mode", "mapping"),
                loop_closures_pending=self.extras.get("loops_pending", 0),
                loop_precision=self.extras.get("loop_precision"),
                loop_closures_violated=self.extras.get("loops_violated", 0),
                localized=self.extras.get("localized", False),
                relocalizations=self.extras.get("relocalizations", 0),
                degenerate_scans=self.extras.get("degenerate_scans", 0),
                sparse_scans=self.extras.get("sparse_scans", 0),
                errors_by_code=dict(self.errors_by_code),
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

    def _odometry(self, msg: Odometry2D, key: str) -> None:
        try:
            pose, cov, initialized = self.backend.odometry(msg.stamp, msg.x, msg.y, msg.theta)
            if initialized:
                est = _estimate(msg.stamp, pose, cov, "fused")
            else:  # no scan yet: no map frame, report odometry as it is
                est = _estimate(msg.stamp, (msg.x, msg.y, msg.theta), cov, "odometry", frame_id="odom")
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
        """map -> odom = T_map_base * T_odom_base^-1, published when it moved (after corrections:
        between scans the fuser only composes odometry, so it stays put)."""
        t = est.theta - odom.theta
        c, s = math.cos(t), math.sin(t)
        correction = np.array([est.x - (c * odom.x - s * odom.y), est.y - (s * odom.x + c * odom.y),
                               math.atan2(math.sin(t), math.cos(t))])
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
            if isinstance(msg, SpinningSweep):
                out = self.backend.sweep(msg)
            elif isinstance(msg, TurntableFrame):
                out = self.backend.frame(msg)
            else:
                m = msg.mount
                odom = getattr(msg, "odom", None)
                out = self.backend.scan(msg.stamp, msg.ranges, msg.angle_min, msg.angle_increment, msg.range_min,
                                        msg.range_max, (m.x, m.y, m.theta),
                                        None if odom is None else (odom.x, odom.y, odom.theta))
            pose = _estimate(msg.stamp, out["pose"], out["covariance"], "graph")
            fused = out.get("fused")
            if fused is not None:
                data = wire.encode(_estimate(fused[0], fused[1], fused[2], "fused"))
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
            self.counts["keyframes"] = out["keyframes"]
            self.counts["loops_accepted"] = out["loops_accepted"]
            self.counts["loops_rejected"] = out["loops_rejected"]
            self.extras = {k: out[k] for k in ("mode", "localized", "relocalizations", "loops_pending",
                                               "loop_precision", "loops_violated", "degenerate_scans",
                                               "sparse_scans") if k in out}
        self.service._ack(self.name, msg, accepted=True, pose=pose, processing_ms=out["processing_ms"])

    def resume(self) -> None:
        """On the worker, first thing: take over the counters of a pipeline restored from its store."""
        try:
            info = self.backend.summary()
        except Exception as exc:
            log.error("robot %s: cannot read its restored state: %s", self.name, exc)
            return
        finally:
            self.restoring = False
        with self.cond:
            for k in ("scans_processed", "keyframes", "loops_accepted", "loops_rejected"):
                self.counts[k] = info[k]
            self.last_scan_stamp = info["last_scan_stamp"]
            if info["last_scan_stamp"] is not None:
                self.last_in["scan"] = max(self.last_in["scan"], info["last_scan_stamp"])

    def trajectory(self) -> Trajectory2D:
        stamps, poses = self.backend.trajectory()
        return Trajectory2D(robot=self.name, stamps=stamps, poses=poses)

    def close(self, timeout: float) -> None:
        self.backend.close(timeout)

    def undeclare(self) -> None:
        for pub in (self.pose_pub, self.tf_pub, self.ack_pub, self.err_pub):
            try:
                pub.undeclare()
            except Exception:  # session already closed
                pass


# --------------------------------------------------------------------------- the service


class ZenlocService:
    """The localization service on one zenoh session; a context manager.

    ``session``: use an already open session (not closed here); otherwise one is
    opened from ``settings`` on start() and closed on stop().
    ``workers``: "process" (default) runs each robot's pipeline in a child process, so the
    GIL-bound matcher never delays queries or other robots; "thread" keeps it in this process.
    ``pipeline_factory(name)``: how robots get their pipeline (tests inject slow ones); with
    process workers it must be picklable (a module-level function or class).
    ``prewarm``: with process workers, keep one idle worker process ready (it needs ~1.5 s
    of imports), so a new robot starts at once.
    ``drain_on_stop``: process what is queued before stopping instead of discarding it.
    """

    def __init__(self, settings: ZenohSettings | None = None, pipeline_config: PipelineConfig | None = None, *,
                 max_queue: int = DEFAULT_MAX_QUEUE, max_robots: int = DEFAULT_MAX_ROBOTS,
                 max_input_bytes: int = DEFAULT_MAX_INPUT_BYTES, max_stamp_jump: float = DEFAULT_MAX_STAMP_JUMP,
                 session: zenoh.Session | None = None,
                 pipeline_factory: Callable[[str], RobotPipeline] | None = None,
                 workers: str = "process", prewarm: bool = True, drain_on_stop: bool = False,
                 stop_timeout: float = 10.0, data_dir: str | None = None, map_file: str | None = None,
                 localization_config: LocalizationConfig | None = None):
        if max_queue < 1 or max_robots < 1:
            raise ValueError("max_queue and max_robots must be >= 1")
        if workers not in ("process", "thread"):
            raise ValueError(f"workers must be 'process' or 'thread', not {workers!r}")
        self.workers = workers
        self.prewarm = prewarm
        self._spare: Optional[ProcessBackend] = None
        self.settings = settings if settings is not None else ZenohSettings(listen=DEFAULT_SERVE_LISTEN)
        self.pipeline_config = pipeline_config or PipelineConfig()
        self.max_queue = max_queue
        self.max_robots = max_robots
        self.max_input_bytes = max_input_bytes
        self.max_stamp_jump = max_stamp_jump
        self.drain_on_stop = drain_on_stop
        self.stop_timeout = stop_timeout
        self.data_dir = data_dir
        self.map_file = map_file
        if data_dir is not None and map_file is not None:
            raise BadInput("--map and --data-dir exclude each other: robots localizing on a frozen map "
                           "add nothing to it, so there is nothing to store")
        if map_file is not None:
            map_info = read_map(map_file)  # fail now, not in each robot's worker
            if not map_info.keyframes:
                raise DataError(f"map {map_file} holds no keyframes")
            log.info("localization mode: map %s (%d keyframes, robot %s)", map_file, len(map_info.keyframes),
                     map_info.robot)
        if pipeline_factory is None:
            if map_file is not None:
                pipeline_factory = functools.partial(localization_pipeline,
                                                     localization_config or LocalizationConfig(), str(map_file))
            elif data_dir is not None:
                pipeline_factory = functools.partial(durable_pipeline, self.pipeline_config, str(data_dir))
            else:
                pipeline_factory = functools.partial(default_pipeline, self.pipeline_config)
        self._pipeline_factory = pipeline_factory
        self._session = session
        self._owns_session = session is None
        self._lock = threading.Lock()
        self._robots: dict[str, _Robot] = {}
        self._subscribers: list = []
        self._queryables: list = []
        self._limiter = _LogLimiter(log)
        #: refusals that could not be attributed to a robot (bad key, or before its first valid message)
        self.unattributed: Counter = Counter()
        self._started_at: Optional[float] = None
        self._running = False
        self._stopped = False

    # -- lifecycle -----------------------------------------------------------------------------
    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise ServiceUnavailable("the service is not started")
        return self._session

    def __enter__(self) -> "ZenlocService":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> "ZenlocService":
        if self._running or self._stopped:
            raise RuntimeError("a ZenlocService can be started once")
        if self._session is None:
            try:
                self._session = zenoh.open(make_config(self.settings))
            except zenoh.ZError as exc:
                where = ", ".join(self.settings.listen + self.settings.connect) or "no endpoints"
                raise ServiceUnavailable(f"cannot open zenoh session ({where}): {exc}") from None
        if self.workers == "process" and self.prewarm:
            self._spare = ProcessBackend()
        self._started_at = time.monotonic()
        self._running = True
        s = self._session
        try:
            if self.data_dir is not None:
                try:
                    Path(self.data_dir).mkdir(parents=True, exist_ok=True)
                except OSError as exc:
                    raise DataError(f"cannot use data directory {self.data_dir}: {exc}") from None
                for name in stored_robots(self.data_dir):  # every stored robot is back before input flows
                    robot = self._get_or_create(name)
                    robot.restoring = True
                    robot.request(robot.resume)
            # Input first, zenloc/status last: a robot that sees zenloc/status answer
            # knows everything else is declared (declarations travel in order).
            # One subscriber for odometry and scans: zenoh-python runs each callback subscriber
            # on its own thread, so two subscribers (ODOM_ALL, SCAN_ALL) would interleave a
            # robot's odometry and scans differently from how they were sent.
            origin = zenoh.Locality.REMOTE if self._owns_session else zenoh.Locality.ANY
            self._subscribers.append(s.declare_subscriber(INPUT_ALL, self._on_input, allowed_origin=origin))
            self._queryables.append(s.declare_queryable(keys.POSE_QUERY_ALL, self._on_pose_query))
            self._queryables.append(s.declare_queryable(keys.TF_QUERY_ALL, self._on_tf_query))
            self._queryables.append(s.declare_queryable(keys.TRAJECTORY_QUERY_ALL, self._on_trajectory_query))
            self._queryables.append(s.declare_queryable(keys.ROBOT_STATUS_ALL, self._on_robot_status_query))
            self._queryables.append(s.declare_queryable(keys.MAP_QUERY_ALL, self._on_map_query))
            self._queryables.append(s.declare_queryable(keys.RELOCALIZE_QUERY_ALL, self._on_relocalize_query))
            self._queryables.append(s.declare_queryable(keys.EXPLORE_QUERY_ALL, self._on_explore_query))
            self._queryables.append(s.declare_queryable(keys.PLAN_QUERY_ALL, self._on_plan_query))
            self._queryables.append(s.declare_queryable(keys.status(), self._on_status_query))
        except BaseException:
            self.stop()
            raise
        log.info("zenloc %s serving (%s; listen %s; connect %s)", VERSION, self.settings.mode,
                 ", ".join(self.settings.listen) or "-", ", ".join(self.settings.connect) or "-")
        return self

    def stop(self, drain: Optional[bool] = None) -> None:
        """Stop input, stop workers (drain or discard), undeclare everything, close the session."""
        with self._lock:
            if self._stopped:
                return
            self._stopped = True
            self._running = False
            robots = list(self._robots.values())
            spare, self._spare = self._spare, None
        drain = self.drain_on_stop if drain is None else drain
        try:
            for ent in self._subscribers:  # no new input
                self._undeclare(ent)
            for robot in robots:
                robot.stop(discard=not drain)
            deadline = time.monotonic() + self.stop_timeout
            for robot in robots:
                robot.thread.join(max(0.0, deadline - time.monotonic()))
                if robot.thread.is_alive():
                    log.warning("robot %s: worker still busy after %.0f s; leaving it (daemon thread)",
                                robot.name, self.stop_timeout)
            for robot in robots:
                robot.close(max(1.0, deadline - time.monotonic()))
                robot.undeclare()
            if spare is not None:
                spare.close(2.0)
            for ent in self._queryables:  # after the workers: pending trajectory queries got answered
                self._undeclare(ent)
            self._subscribers.clear()
            self._queryables.clear()
        finally:
            if self._owns_session and self._session is not None:
                try:
                    self._session.close()
                except Exception:
                    log.debug("session close failed", exc_info=True)
            log.info("zenloc service stopped")

    @staticmethod
    def _undeclare(ent) -> None:
        try:
            ent.undeclare()
        except Exception:
            log.debug("undeclare failed", exc_info=True)

    def run_forever(self, stop_event: Optional[threading.Event] = None, status_every: float = 30.0) -> None:
        """Block until ``stop_event`` is set or Ctrl-C, logging a status line every ``status_every`` s."""
        stop_event = stop_event or threading.Event()
        try:
            while not stop_event.wait(status_every):
                self.log_status()
        except KeyboardInterrupt:
            log.info("interrupted")

    def log_status(self) -> None:
        status = self.status()
        if not status.robots:
            log.info("up %.0f s, no robots yet%s", status.uptime_s, self._unattributed_text())
        for r in status.robots:
            if r.mode == "localization":
                state = f"localization ({'localized' if r.localized else 'NOT localized'}, " \
                        f"{r.relocalizations} relocalizations)"
            else:
                precision = "-" if r.loop_precision is None else f"{100 * r.loop_precision:.1f} %"
                state = (f"{r.keyframes} keyframes, loops {r.loop_closures_accepted} accepted / "
                         f"{r.loop_closures_rejected} rejected / {r.loop_closures_pending} pending, "
                         f"precision {precision}")
            log.info("robot %s: odom %d (%d rejected), scans %d processed / %d received (%d rejected), "
                     "%s, queue %d%s", r.name, r.odom_received, r.odom_rejected,
                     r.scans_processed, r.scans_received, r.scans_rejected, state, r.queue_depth,
                     f", errors {r.errors_by_code}" if r.errors_by_code else "")
        if status.robots and self.unattributed:
            log.info("%s", self._unattributed_text().strip(", "))

    def _unattributed_text(self) -> str:
        return f", unattributed refusals {dict(self.unattributed)}" if self.unattributed else ""

    # -- introspection -------------------------------------------------------------------------
    @property
    def robots(self) -> list[str]:
        with self._lock:
            return list(self._robots)

    def robot_status(self, robot: str) -> RobotStatus:
        return self._robot(robot).status()

    def status(self) -> ServiceStatus:
        with self._lock:
            robots = list(self._robots.values())
            unattributed = dict(self.unattributed)
        uptime = 0.0 if self._started_at is None else time.monotonic() - self._started_at
        return ServiceStatus(version=VERSION, uptime_s=uptime, robots=[r.status() for r in robots],
                             unattributed_errors=unattributed)

    def wait_idle(self, timeout: float = 10.0) -> bool:
        """True once every robot's queue is empty and its worker idle (for tests and tools)."""
        deadline = time.monotonic() + timeout
        with self._lock:
            robots = list(self._robots.values())
        return all(r.wait_idle(max(0.0, deadline - time.monotonic())) for r in robots)

    def _robot(self, name: str) -> _Robot:
        with self._lock:
            robot = self._robots.get(name)
            known = list(self._robots)
        if robot is None:
            shown = ", ".join(known[:10]) + (" ..." if len(known) > 10 else "")
            raise UnknownRobot(f"unknown robot {name!r} (known: {shown or 'none'})")
        return robot

    def _get_or_create(self, name: str) -> _Robot:
        with self._lock:
            robot = self._robots.get(name)
            if robot is not None:
                return robot
            if not self._running:
                raise ServiceUnavailable("the service is shutting down")
            if len(self._robots) >= self.max_robots:
                raise Backpressure(f"the service is at its limit of {self.max_robots} robots; "
                                   f"robot {name!r} refused")
            robot = _Robot(self, name, self._backend(name))
            self._robots[name] = robot
            robot.start()
        log.info("new robot %s", name)
        return robot

    def _backend(self, name: str):
        """A backend for a new robot (called with self._lock held)."""
        if self.workers == "thread":
            return LocalBackend(self._pipeline_factory(name))
        backend, self._spare = self._spare, None
        if backend is None or not backend.alive():
            if backend is not None:
                backend.close(0.5)
            backend = ProcessBackend()
        if self.prewarm and len(self._robots) + 1 < self.max_robots:
            self._spare = ProcessBackend()  # Popen returns at once; the child imports meanwhile
        return backend.assign(name, self._pipeline_factory)

    # -- input ---------------------------------------------------------------------------------
    def _on_input(self, sample: zenoh.Sample) -> None:
        if not self._running:
            return
        try:
            key = str(sample.key_expr)
            kind = _input_kind(key)
            if kind != "output":
                self._accept(kind, key, sample.payload)
        except Exception:  # nothing may escape into zenoh's thread
            log.exception("unexpected error handling input on %s", sample.key_expr)

    def _accept(self, kind: str, key: str, payload: zenoh.ZBytes) -> None:
        robot: Optional[_Robot] = None
        name = _robot_chunk(key)
        msg = data = None
        unread = False
        try:
            with self._lock:
                robot = self._robots.get(name) if name is not None else None
            if robot is not None:
                robot.note_received(kind)
            if kind is None:
                raise InvalidKey(f"key {key[:200]!r} is not a zenloc input key "
                                 f"(zenloc/<robot>/odom or zenloc/<robot>/scan/<sensor>)")
            parsed = keys.parse(key)
            size = len(payload)
            if size > self.max_input_bytes:
                raise MessageTooLarge(f"{size}-byte {kind} message exceeds this service's input limit "
                                      f"of {self.max_input_bytes} bytes")
            data = payload.to_bytes()
            if robot is None:  # only a valid message makes a robot: decode it here, once
                msg = wire.decode(data, expected=Odometry2D if kind == "odom" else _SCAN_TYPES)
                robot = self._get_or_create(parsed.robot)
                robot.note_received(kind)
            unread = msg is None
            robot.submit(kind, data if unread else msg, key, parsed.sensor)
        except (ProtoError, ZenlocError) as exc:
            if unread:  # refused by the queue, before anything read it
                self._refuse_unread(robot, name, kind, key, data, exc)
            else:
                self._refuse(robot, name, kind, key, exc, seq=getattr(msg, "seq", None))
                if kind == "scan" and isinstance(msg, _SCAN_TYPES) and name is not None:
                    self._ack(name, msg, accepted=False, processing_ms=0.0)

    def _refuse_unread(self, robot: Optional[_Robot], name: Optional[str], kind: Optional[str], key: str,
                       payload, exc: BaseException) -> None:
        """Refuse an input without decoding it (a queue full, a shutdown): its seq and stamp come
        from its header, so the sender still learns which scan was refused. Never blocks: this
        runs on the input thread every robot shares."""
        if isinstance(payload, bytes):
            _, seq, stamp = wire.peek(payload)
        else:
            seq, stamp = getattr(payload, "seq", None), payload.stamp
        self._refuse(robot, name, kind, key, exc, seq=seq)
        if kind == "scan" and name is not None and seq is not None and stamp is not None and stamp > 0:
            self._ack(name, _Unread(seq, stamp), accepted=False, processing_ms=0.0, block=False)

    def _refuse(self, robot: Optional[_Robot], name: Optional[str], kind: Optional[str], key: str,
                exc: BaseException, *, seq: Optional[int] = None) -> None:
        """Count, log (rate-limited) and answer one refused input."""
        code = getattr(exc, "code", "internal")
        if robot is not None:
            robot.note_rejected(kind, code)
        else:
            with self._lock:
                self.unattributed[code] += 1
        self._limiter.warning((name or "?", kind, code),
                              f"refused {kind or 'input'} on {key[:200]!r}: [{code}] {exc}")
        if name is None:
            return  # no valid robot name: there is no key to answer on
        reply = wire.encode(ErrorReply.from_exception(exc, key=key, seq=seq))
        try:
            if robot is not None:
                robot.err_pub.put(reply)
            else:
                self.session.put(keys.errors(name), reply)
        except Exception:
            log.debug("could not publish error reply", exc_info=True)

    def _ack(self, name: str, msg, *, accepted: bool, processing_ms: float,
             pose: Optional[PoseEstimate2D] = None, block: bool = True) -> None:
        """ScanAck for ``msg`` (anything with seq and stamp). ``block=False``: drop it rather than
        wait when the robot does not read its acks (the caller is the shared input thread)."""
        with self._lock:
            robot = self._robots.get(name)
        try:
            data = wire.encode(ScanAck(seq=msg.seq, stamp=msg.stamp, accepted=accepted, pose=pose,
                                       processing_ms=max(0.0, float(processing_ms))))
            if robot is not None and block:
                robot.ack_pub.put(data)
            else:
                self.session.put(keys.ack(name), data, congestion_control=zenoh.CongestionControl.BLOCK
                                 if block else zenoh.CongestionControl.DROP)
        except Exception:
            log.debug("could not publish ack", exc_info=True)

    # -- queries -------------------------------------------------------------------------------
    def _targets(self, query: zenoh.Query, key_of: Callable[[str], str]) -> tuple[list[tuple[_Robot, str]], bool]:
        """Robots a query addresses, with the key to reply on; (targets, concrete)."""
        qkey = str(query.key_expr)
        if not _has_wildcard(qkey):
            return [(self._robot(keys.parse(qkey).robot), qkey)], True
        ke = zenoh.KeyExpr(qkey)
        with self._lock:
            robots = list(self._robots.values())
        return [(r, key_of(r.name)) for r in robots if ke.intersects(key_of(r.name))], False

    @staticmethod
    def _reply_error(query: zenoh.Query, exc: BaseException) -> None:
        try:
            query.reply_err(wire.encode(ErrorReply.from_exception(exc, key=str(query.key_expr))))
        except Exception:
            log.debug("could not send error reply", exc_info=True)

    def _query_failed(self, query: zenoh.Query, exc: BaseException) -> None:
        if not isinstance(exc, (ProtoError, ZenlocError)):
            log.exception("unexpected error answering %s", query.selector, exc_info=exc)
        else:
            # a client asking too early or for a robot we do not know: routine, not a warning
            self._limiter.warning(("query", getattr(exc, "code", "internal")),
                                  f"query {str(query.selector)[:200]!r}: [{exc.code}] {exc}", logging.INFO)
        self._reply_error(query, exc)

    def _answer_snapshots(self, query: zenoh.Query, key_of: Callable[[str], str], parse: Callable[[zenoh.Query], object],
                          reply_of: Callable[[_Robot, object], bytes]) -> None:
        """Answer from each addressed robot's snapshot on zenoh's thread (never waits on a
        worker): ``reply_of(robot, parse(query))``; a wildcard query skips robots with nothing
        yet, a concrete one is told why."""
        try:
            arg = parse(query)
            targets, concrete = self._targets(query, key_of)
            for robot, key in targets:
                try:
                    query.reply(key, reply_of(robot, arg))
                except NotReady:
                    if concrete:
                        raise
        except Exception as exc:
            self._query_failed(query, exc)
        finally:
            query.drop()

    def _on_pose_query(self, query: zenoh.Query) -> None:
        self._answer_snapshots(query, keys.pose, lambda q: parse_pose_query(str(q.parameters)).stamp,
                               _Robot.pose_reply)

    def _on_tf_query(self, query: zenoh.Query) -> None:
        self._answer_snapshots(query, keys.tf, _check_no_parameters, lambda robot, _: robot.tf_reply())

    def _on_trajectory_query(self, query: zenoh.Query) -> None:
        targets = self._worker_targets(query, keys.trajectory)
        if targets is not None:
            self._answer_on_workers(query, targets, lambda robot: wire.encode(robot.trajectory()))

    def _on_map_query(self, query: zenoh.Query) -> None:
        """zenloc/<robot>/map[?format=file|grid|png]: a 2D robot's map file (SQLite bytes), a
        turntable robot's traversability grid (TraversabilityMap, or PNG bytes)."""
        targets, req = self._parsed_targets(query, keys.map, parse_map_query)
        if targets is not None:
            self._answer_on_workers(query, targets, lambda robot: robot.backend.map_reply(req.format))

    def _on_explore_query(self, query: zenoh.Query) -> None:
        """zenloc/<robot>/explore: the next scan position (ExploreTarget, with the path to it)."""
        targets = self._worker_targets(query, keys.explore)
        if targets is not None:
            self._answer_on_workers(query, targets, lambda robot: robot.backend.explore())

    def _on_plan_query(self, query: zenoh.Query) -> None:
        """zenloc/<robot>/plan?x=&y=: an A* path on the traversability grid (Path2D)."""
        targets, req = self._parsed_targets(query, keys.plan, parse_plan_query)
        if targets is not None:
            self._answer_on_workers(query, targets, lambda robot: robot.backend.plan(req.x, req.y))

    def _parsed_targets(self, query: zenoh.Query, key_of: Callable[[str], str], parse):
        """(robots addressed, parsed parameters); (None, None) when answered with an error."""
        try:
            req = parse(str(query.parameters))
            return self._targets(query, key_of)[0], req
        except Exception as exc:
            self._query_failed(query, exc)
            query.drop()
            return None, None

    def _worker_targets(self, query: zenoh.Query, key_of: Callable[[str], str]):
        """The robots a parameterless worker query addresses; None when it was answered with an error."""
        try:
            _check_no_parameters(query)
            return self._targets(query, key_of)[0]
        except Exception as exc:
            self._query_failed(query, exc)
            query.drop()
            return None

    def _on_relocalize_query(self, query: zenoh.Query) -> None:
        try:
            req = parse_relocalize_query(str(query.parameters))
            targets, _ = self._targets(query, keys.relocalize)
        except Exception as exc:
            self._query_failed(query, exc)
            query.drop()
            return

        def answer(robot: _Robot) -> bytes:
            r = robot.backend.relocalize(req.hint, req.sigma_xy, req.sigma_theta)
            pose = _estimate(r["stamp"], r["pose"], r["covariance"], "relocalize") if r["success"] else None
            log.info("robot %s: relocalization %s in %.2f s (%s)", robot.name,
                     "succeeded" if r["success"] else "failed", r["seconds"], r["reason"])
            return wire.encode(RelocalizeResult2D(success=r["success"], pose=pose, score=max(0.0, r["score"]),
                                                  confidence=min(1.0, max(0.0, r["confidence"])),
                                                  reason=r["reason"][:2000], seconds=r["seconds"],
                                                  candidates=r["candidates"]))

        self._answer_on_workers(query, targets, answer)

    def _answer_on_workers(self, query: zenoh.Query, targets, make: Callable[[_Robot], bytes]) -> None:
        """Reply to ``query`` from each target robot's worker (it owns the pipeline), between two
        of its messages; the query is finalized (dropped) once every addressed robot replied."""
        if not targets:
            query.drop()
            return
        remaining = [len(targets)]
        lock = threading.Lock()

        def done() -> None:
            with lock:
                remaining[0] -= 1
                last = remaining[0] == 0
            if last:
                query.drop()

        def answer(robot: _Robot, key: str) -> None:
            try:
                query.reply(key, make(robot))
            except Exception as exc:
                self._query_failed(query, exc)
            finally:
                done()

        for robot, key in targets:
            try:
                robot.request(lambda r=robot, k=key: answer(r, k))
            except ZenlocError as exc:
                self._reply_error(query, exc)
                done()

    def _on_robot_status_query(self, query: zenoh.Query) -> None:
        try:
            _check_no_parameters(query)
            targets, _ = self._targets(query, keys.robot_status)
            for robot, key in targets:
                query.reply(key, wire.encode(robot.status()))
        except Exception as exc:
            self._query_failed(query, exc)
        finally:
            query.drop()

    def _on_status_query(self, query: zenoh.Query) -> None:
        try:
            _check_no_parameters(query)
            query.reply(keys.status(), wire.encode(self.status()))
        except Exception as exc:
            self._query_failed(query, exc)
        finally:
            query.drop()


def main(conf: zenoh.Config, pipeline_config: PipelineConfig | None = None, *,
         stop_event: Optional[threading.Event] = None, status_every: float = 30.0, **service_kwargs) -> None:
    """Serve on a session opened from ``conf`` until ``stop_event`` is set or Ctrl-C."""
    with zenoh.open(conf) as session:
        with ZenlocService(pipeline_config=pipeline_config, session=session, **service_kwargs) as service:
            service.run_forever(stop_event, status_every)
