"""The zenloc service: zenoh in, one pipeline per robot, zenoh out.

    robots ── zenloc/<robot>/odom, zenloc/<robot>/scan/<sensor> ──► one callback subscriber
              (zenoh's input thread, shared by every robot): key, size, queue room - a known
              robot's bytes are queued as they came; a new robot's first message is decoded
              here (only a valid message makes a robot)
    service/robot.py    per robot: bounded queue ─► worker thread (decode, validate, order
                        checks) ─► its pipeline (service/workers.py: on one of a pool of
                        worker processes the robots share, or a thread) ─► pose, tf, ack
                        and error publishing
    service/queries.py  the queryables: pose and tf from snapshots (never waiting on a worker),
                        trajectory, map, relocalize, explore, plan on the robot's worker,
                        robot and service status

Bad input never reaches a pipeline: it is counted, logged (rate-limited) and
answered with an ErrorReply on the robot's errors key (or only logged and
counted when the key does not even name a valid robot). A full queue refuses a
message unread, answering it from its header (wire.peek).

Embedding::

    with ZenlocService(ZenohSettings(listen=["tcp/127.0.0.1:7447"])) as service:
        service.run_forever()
"""

from __future__ import annotations

import dataclasses
import logging
import os
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Optional

import zenoh
from pydantic import BaseModel, ConfigDict, Field

from client.session import DEFAULT_SERVE_LISTEN, ZenohSettings, make_config
from proto import keys, wire
from proto.errors import (Backpressure, BadInput, DataError, InvalidKey, MessageTooLarge, ProtoError,
                          ServiceUnavailable, UnknownRobot, ZenlocError)
from proto.models import ErrorReply, PoseEstimate2D, RobotStatus, ScanAck, ServiceStatus
from proto.names import is_valid_name
from proto.registry import ODOMETRY_TYPES, SCAN_TYPES
from service.queries import QueryHandlers
from service.robot import Robot
from service.fleet import Fleet, default_host_id
from service.store import is_url, map_keyframes, stored_robots
from service.workers import Factory, PipelineSettings, WorkerPool, pool_size

if TYPE_CHECKING:  # the config models' modules import the pipelines (gtsam, scipy): not in this process
    from pipelines.localization2d import LocalizationConfig
    from pipelines.mapping2d import PipelineConfig

__all__ = ["VERSION", "ServiceConfig", "ZenlocService", "main"]

log = logging.getLogger("zenloc.service")

try:
    from importlib.metadata import version as _version

    VERSION = _version("zenloc")
except Exception:  # not installed (running from a checkout)
    VERSION = "0.1.0"

DEFAULT_MAX_QUEUE = 256
DEFAULT_MAX_ROBOTS = 128   # the pool holds a robot in ~1.3 MB (benchmarks/bench_memory.py: 100 robots, 551 MB)
# A MAX_BEAMS scan is ~33 KiB, a 60 x 1,081 spinning-laser sweep ~260 KiB; 4 MiB leaves a
# denser 3D sensor room and still bounds what one message can cost.
DEFAULT_MAX_INPUT_BYTES = 4 << 20
# Logs have gaps (fr-clinic: 198 s without a message); an hour more than the wall time since
# is still a log, a stamp 1e6 s ahead a broken clock or a bad message.
DEFAULT_MAX_STAMP_JUMP = 3600.0


class ServiceConfig(BaseModel):
    """Everything ``zenloc serve --config FILE.json`` can set (flags override it)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    zenoh: ZenohSettings = ZenohSettings(listen=DEFAULT_SERVE_LISTEN)
    pipeline: dict[str, Any] = Field(
        default_factory=dict, description="the 2D mapping pipeline's config (pipelines.mapping2d.PipelineConfig, "
                                          "as JSON): checked by the pipeline workers as the service starts")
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
    fleet: bool = Field(False, description="one of several hosts sharing the PostgreSQL store: robots owned by "
                                           "rendezvous hashing over the live hosts (zenoh liveliness)")
    host_id: Optional[str] = Field(None, description="this host's name in the fleet and the store's leases "
                                                     "(default: hostname-pid)")
    data_dir: Optional[str] = Field(None, description="durable store directory: one DIR/<robot>.zlmap per robot, "
                                                      "written before each scan is acked, resumed on start")
    store: Optional[str] = Field(None, description="durable store: a directory (SQLite, as data_dir) or a "
                                                   "postgresql://user@host/db URL (PostgreSQL, for several "
                                                   "hosts); written before each scan is acked, resumed on start")
    map: Optional[str] = Field(None, description="a saved map (zenloc map save): every robot localizes on it, "
                                                 "frozen, instead of mapping")
    localization: dict[str, Any] = Field(
        default_factory=dict, description="localization on a saved map (pipelines.localization2d."
                                          "LocalizationConfig, as JSON): checked as the pipeline is")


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


def _robot_chunk(key: str) -> Optional[str]:
    """The robot name of a (possibly invalid) zenloc key, if that chunk is a valid name."""
    parts = key.split("/")
    if len(parts) >= 3 and parts[0] == keys.PREFIX and is_valid_name(parts[1]):
        return parts[1]
    return None


#: what the input subscriber listens to; _input_kind sorts it out
INPUT_ALL = keys.INPUT_ALL
_OUTPUT_KINDS = frozenset(("pose", "tf", "ack", "errors", "status", "trajectory", "map", "relocalize", "revision",
                           "loops"))


def _input_kind(key: str) -> Optional[str]:
    """ "odom", "scan", "output" (a zenloc output key: not for us) or None (not a zenloc key)."""
    parts = key.split("/", 3)
    if len(parts) >= 3 and parts[2] in ("odom", "scan"):
        return parts[2]
    if (len(parts) == 3 and parts[2] in _OUTPUT_KINDS) or (len(parts) == 2 and parts[1] == "status"):
        return "output"
    return None


@dataclass(frozen=True, slots=True)
class _Unread:
    """What a refused, undecoded scan's ack needs (from its header)."""
    seq: int
    stamp: float


# --------------------------------------------------------------------------- the service


class ZenlocService:
    """The localization service on one zenoh session; a context manager.

    ``session``: use an already open session (not closed here); otherwise one is
    opened from ``settings`` on start() and closed on stop().
    ``workers``: "process" (default) runs the robots' pipelines in a pool of worker processes
    they share (service/workers.py), so the GIL-bound matcher never delays queries, and this
    process imports no pipeline; "thread" keeps each in this process (tests).
    ``pool``: the number of worker processes (default: one per core); each robot is pinned to
    the least-loaded live one.
    ``pipeline_config``, ``localization_config``: the models, or their JSON (dicts, checked by
    the first worker as the service starts: a bad one fails start() with BadInput).
    ``pipeline_factory(name)``: every robot gets this pipeline at once, whatever its sensor
    (tests inject slow ones); with process workers it must be picklable (a module-level
    function or class). Without it a robot's first scan picks its pipeline
    (service/workers.py: PipelineSettings).
    ``prewarm``: start every worker of the pool with the service (one needs ~1.5 s of
    imports), so a new robot starts at once; otherwise one, and the others as robots come.
    ``spares``: ignored (the pool replaced the idle per-robot processes it counted).
    ``drain_on_stop``: process what is queued before stopping instead of discarding it.
    """

    def __init__(self, settings: ZenohSettings | None = None, pipeline_config: PipelineConfig | dict | None = None,
                 *,
                 max_queue: int = DEFAULT_MAX_QUEUE, max_robots: int = DEFAULT_MAX_ROBOTS,
                 max_input_bytes: int = DEFAULT_MAX_INPUT_BYTES, max_stamp_jump: float = DEFAULT_MAX_STAMP_JUMP,
                 session: zenoh.Session | None = None,
                 pipeline_factory: Callable[[str], object] | None = None,
                 workers: str = "process", prewarm: bool = True, drain_on_stop: bool = False,
                 stop_timeout: float = 10.0, data_dir: str | None = None, map_file: str | None = None,
                 localization_config: LocalizationConfig | dict | None = None, store: str | None = None,
                 holder: str | None = None, fleet: bool = False, lock_timeout: float = 10.0, spares: int = 0,
                 pool: int | None = None):
        if max_queue < 1 or max_robots < 1:
            raise ValueError("max_queue and max_robots must be >= 1")
        if workers not in ("process", "thread"):
            raise ValueError(f"workers must be 'process' or 'thread', not {workers!r}")
        self.workers = workers
        self.prewarm = prewarm
        self.pool_size = pool_size(pool)
        #: the worker processes (process workers; made by start())
        self.pool: Optional[WorkerPool] = None
        #: the pipeline configs with every default, as JSON (pipeline_json); None until started
        self._pipeline_json: Optional[dict] = None
        self.settings = settings if settings is not None else ZenohSettings(listen=DEFAULT_SERVE_LISTEN)
        self.pipeline_config = pipeline_config
        self.max_queue = max_queue
        self.max_robots = max_robots
        self.max_input_bytes = max_input_bytes
        self.max_stamp_jump = max_stamp_jump
        self.drain_on_stop = drain_on_stop
        self.stop_timeout = stop_timeout
        if store is not None and data_dir is not None and str(store) != str(data_dir):
            raise BadInput("--store and --data-dir name two stores: give one")
        #: where durable robots are kept: a directory (SQLite) or a postgresql:// URL, or None
        self.store = None if store is None and data_dir is None else str(store if store is not None else data_dir)
        self.data_dir = self.store if self.store is not None and not is_url(self.store) else None
        self.map_file = map_file
        #: several hosts on one PostgreSQL store (service/fleet.py): robots owned by rendezvous hashing
        self.fleet: Optional[Fleet] = None
        if fleet:
            if self.store is None or not is_url(self.store):
                raise BadInput("--fleet needs a PostgreSQL store (--store postgresql://...) that every host shares")
            self.fleet = Fleet(holder or default_host_id(), self._rebalance)
            holder = self.fleet.host_id
        self.holder = holder
        if self.store is not None and map_file is not None:
            raise BadInput("--map and --data-dir (--store) exclude each other: robots localizing on a frozen map "
                           "add nothing to it, so there is nothing to store")
        if map_file is not None:
            map_robot, map_keys = map_keyframes(map_file)  # fail now, not in each robot's worker
            if not map_keys:
                raise DataError(f"map {map_file} holds no keyframes")
            log.info("localization mode: map %s (%d keyframes, robot %s)", map_file, map_keys, map_robot)
        self._factory: Factory = pipeline_factory or PipelineSettings(
            pipeline_config, localization_config,
            None if map_file is None else str(map_file), store=self.store, holder=holder,
            lock_timeout=lock_timeout, steal=fleet)
        self.queries = QueryHandlers(self)
        self._session = session
        self._owns_session = session is None
        self._lock = threading.Lock()
        self._robots: dict[str, Robot] = {}
        self._subscribers: list = []
        self._queryables: list = []
        self.limiter = _LogLimiter(log)
        #: refusals that could not be attributed to a robot (bad key, or before its first valid message)
        self.unattributed: Counter = Counter()
        self._started_at: Optional[float] = None
        self._running = False
        self._stopped = False
        self._halt = threading.Event()  # stops the supervisor thread
        self._supervisor: Optional[threading.Thread] = None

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
        self._start_workers()  # first: a bad pipeline config fails here, before any session
        if self._session is None:
            try:
                self._session = zenoh.open(make_config(self.settings))
            except zenoh.ZError as exc:
                self._stop_pool()
                where = ", ".join(self.settings.listen + self.settings.connect) or "no endpoints"
                raise ServiceUnavailable(f"cannot open zenoh session ({where}): {exc}") from None
        self._started_at = time.monotonic()
        self._running = True
        s = self._session
        try:
            if self.data_dir is not None:
                try:
                    Path(self.data_dir).mkdir(parents=True, exist_ok=True)
                except OSError as exc:
                    raise DataError(f"cannot use data directory {self.data_dir}: {exc}") from None
            if self.fleet is not None:
                self.fleet.start(s)  # the live hosts first: they say which stored robots are ours
            if self.store is not None:
                self._restore_stored()  # every stored robot (of ours) is back before input flows
            # Input first, zenloc/status last: a robot that sees zenloc/status answer
            # knows everything else is declared (declarations travel in order).
            # One subscriber for odometry and scans: zenoh-python runs each callback subscriber
            # on its own thread, so two subscribers (ODOM_ALL, SCAN_ALL) would interleave a
            # robot's odometry and scans differently from how they were sent.
            origin = zenoh.Locality.REMOTE if self._owns_session else zenoh.Locality.ANY
            self._subscribers.append(s.declare_subscriber(INPUT_ALL, self._on_input, allowed_origin=origin))
            self._queryables.extend(self.queries.declare(s))
            if self.workers == "process":
                self._supervisor = threading.Thread(target=self._supervise, name="zenloc-supervisor", daemon=True)
                self._supervisor.start()
        except BaseException:
            self.stop()
            raise
        log.info("zenloc %s serving (%s; listen %s; connect %s)", VERSION, self.settings.mode,
                 ", ".join(self.settings.listen) or "-", ", ".join(self.settings.connect) or "-")
        return self

    def _start_workers(self) -> None:
        """The worker pool (process workers), its first worker ready: the pipeline settings
        checked there (thread workers: here), or BadInput."""
        if self.workers == "thread":
            from service.host import settings_json  # noqa: PLC0415 (thread workers: the pipelines live here)

            self._pipeline_json = settings_json(self._factory)
            return
        if self.store is not None and is_url(self.store):
            os.environ["ZENLOC_WORKER_STORE"] = "postgresql"  # pipeline processes import psycopg up front
        self.pool = WorkerPool(self.pool_size, self._factory, prewarm=self.prewarm).start()
        try:
            self._pipeline_json = self.pool.wait_ready()
        except BaseException:
            self._stop_pool()
            raise
        log.info("pipeline workers: %d process%s (pids %s)", self.pool_size, "es" if self.pool_size > 1 else "",
                 ", ".join(str(w.pid) for w in self.pool.live()))

    def _stop_pool(self, timeout: float = 2.0) -> None:
        if self.pool is not None:
            self.pool.close(timeout)

    def pipeline_json(self) -> Optional[dict]:
        """The robots' pipeline configs with every default filled in, as JSON ({"mapping": ...,
        "localization": ...}), as the pipelines got them; None for a test's pipeline factory."""
        return self._pipeline_json

    def stop(self, drain: Optional[bool] = None) -> None:
        """Stop input, stop workers (drain or discard), undeclare everything, close the session."""
        with self._lock:
            if self._stopped:
                return
            self._stopped = True
            self._running = False
            robots = list(self._robots.values())
        drain = self.drain_on_stop if drain is None else drain
        self._halt.set()
        if self.fleet is not None:
            self.fleet.stop()  # the others take this host's robots over once it has let them go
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
                # process workers: each robot's drop is queued on its worker (not waited for one
                # by one), and the pool's "close" after them; the pool waits for them all at once
                robot.close(0.0 if self.pool is not None else max(1.0, deadline - time.monotonic()))
                robot.undeclare()
            self._stop_pool(max(2.0, deadline - time.monotonic()))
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

    def _restore_stored(self) -> None:
        """Every stored robot this host owns and does not run yet: made now, restored on its worker."""
        for name in stored_robots(self.store):
            if self.fleet is not None and not self.fleet.owns(name):
                continue
            with self._lock:
                if name in self._robots:
                    continue
            self._get_or_create(name)  # restored from the store on its worker, first thing

    def owns(self, name: str) -> bool:
        """Is this host the one that takes ``name``'s input and answers its keys?"""
        return self.fleet is None or self.fleet.owns(name)

    def _rebalance(self) -> None:
        """The live hosts changed (service/fleet.py): let go of the robots another host owns now
        (flushed: their queue drained and acked, their store closed), take up the stored ones
        this host owns now."""
        if not self._running:
            return
        with self._lock:
            running = dict(self._robots)
        gone = [(n, r) for n, r in running.items() if not self.fleet.owns(n)]
        threads = [threading.Thread(target=self._release, args=item, daemon=True) for item in gone]
        for t in threads:  # in parallel: a new owner waits for each of them
            t.start()
        try:
            self._restore_stored()
        except ZenlocError as exc:
            log.error("fleet: cannot restore this host's robots: %s", exc)
        for t in threads:
            t.join()
        log.info("fleet: host %s runs %d robots (%d handed over) of live hosts %s", self.fleet.host_id,
                 len(self.robots), len(gone), ", ".join(self.fleet.hosts))

    def _release(self, name: str, robot: Robot) -> None:
        with self._lock:
            if self._robots.get(name) is robot:
                del self._robots[name]
        robot.stop(discard=False)          # flush: what it queued is processed, stored and acked
        robot.thread.join(self.stop_timeout)
        try:
            robot.close(5.0)               # the store closes: its lock goes, the new owner restores
        finally:
            robot.undeclare()
        log.warning("fleet: robot %s handed over to host %s", name, self.fleet.owner(name))

    SUPERVISE_EVERY = 0.2

    def _supervise(self) -> None:
        """Every SUPERVISE_EVERY s: a pool worker that died is started again, and each robot
        whose pipeline process died gets a new one at once, on its own thread
        (Robot.supervise), even when no message comes to find out."""
        while not self._halt.wait(self.SUPERVISE_EVERY):
            try:
                self.pool.check()
            except Exception:
                log.exception("the worker pool's supervision failed")
            for robot in self.robot_list():
                try:
                    if not robot.restart_requested and robot.backend_dead():
                        robot.restart_requested = True
                        robot.request(robot.supervise)
                except ServiceUnavailable:
                    pass
                except Exception:
                    log.exception("robot %s: supervision failed", robot.name)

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
        return self.robot(robot).status()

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

    def robot_list(self) -> list[Robot]:
        with self._lock:
            return list(self._robots.values())

    def robot(self, name: str) -> Robot:
        with self._lock:
            robot = self._robots.get(name)
            known = list(self._robots)
        if robot is None:
            shown = ", ".join(known[:10]) + (" ..." if len(known) > 10 else "")
            raise UnknownRobot(f"unknown robot {name!r} (known: {shown or 'none'})")
        return robot

    def _get_or_create(self, name: str) -> Robot:
        with self._lock:
            robot = self._robots.get(name)
            if robot is not None:
                return robot
            if not self._running:
                raise ServiceUnavailable("the service is shutting down")
            if len(self._robots) >= self.max_robots:
                raise Backpressure(f"the service is at its limit of {self.max_robots} robots; "
                                   f"robot {name!r} refused")
            robot = Robot(self, name, self._backend(name))
            self._robots[name] = robot
            if self.store is not None:  # first thing on its worker: what its store holds (if anything)
                robot.restoring = True
                robot.requests.append(robot.resume)
            robot.start()
        log.info("new robot %s", name)
        return robot

    def _backend(self, name: str):
        """A backend for a new robot (called with self._lock held)."""
        factory = self._factory
        if self.fleet is not None and isinstance(factory, PipelineSettings) and self.fleet.previous_owner_gone(name):
            # its previous owner's host is gone: an orphaned pipeline of it may still hold the
            # robot's lock; its database sessions are ended after a moment rather than waited for
            factory = dataclasses.replace(factory, terminate_after=0.5)
        if self.workers == "thread":
            from service.host import RobotHost  # noqa: PLC0415

            return RobotHost(name, factory)
        return self.pool.assign(name, factory)  # never blocks: the robot is opened there meanwhile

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
        robot: Optional[Robot] = None
        name = _robot_chunk(key)
        msg = data = None
        unread = False
        if name is not None and not self.owns(name):
            return  # another host's robot: its owner takes (and answers) it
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
                msg = wire.decode(data, expected=ODOMETRY_TYPES if kind == "odom" else SCAN_TYPES)
                robot = self._get_or_create(parsed.robot)
                robot.note_received(kind)
            unread = msg is None
            robot.submit(kind, data if unread else msg, key, parsed.sensor)
        except (ProtoError, ZenlocError) as exc:
            if unread:  # refused by the queue, before anything read it
                self._refuse_unread(robot, name, kind, key, data, exc)
            else:
                self._refuse(robot, name, kind, key, exc, seq=getattr(msg, "seq", None))
                if kind == "scan" and isinstance(msg, SCAN_TYPES) and name is not None:
                    self._ack(name, msg, accepted=False, processing_ms=0.0)

    def _refuse_unread(self, robot: Optional[Robot], name: Optional[str], kind: Optional[str], key: str,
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

    def _refuse(self, robot: Optional[Robot], name: Optional[str], kind: Optional[str], key: str,
                exc: BaseException, *, seq: Optional[int] = None) -> None:
        """Count, log (rate-limited) and answer one refused input."""
        code = getattr(exc, "code", "internal")
        if robot is not None:
            robot.note_rejected(kind, code)
        else:
            with self._lock:
                self.unattributed[code] += 1
        self.limiter.warning((name or "?", kind, code),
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


def main(conf: zenoh.Config, pipeline_config: PipelineConfig | None = None, *,
         stop_event: Optional[threading.Event] = None, status_every: float = 30.0, **service_kwargs) -> None:
    """Serve on a session opened from ``conf`` until ``stop_event`` is set or Ctrl-C."""
    with zenoh.open(conf) as session:
        with ZenlocService(pipeline_config=pipeline_config, session=session, **service_kwargs) as service:
            service.run_forever(stop_event, status_every)
