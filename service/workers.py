"""Where robots' pipelines run: a pool of worker processes the robots share, or a thread of the
service (``workers="thread"``, for tests).

    PipelineSettings  what a robot's pipeline is made from; picklable, it travels to the worker,
                      and its config classes are imported only where the pipeline runs
    WorkerPool        the worker processes, as many as the cores by default (``pool``), started
                      with the service; a new robot is pinned to the least-loaded live one
    WorkerProcess     one of them, and the connection to it
    ProcessBackend    one robot's handle onto the worker it is pinned to: RobotHost's operations
                      (service/host.py), run there; ``close`` drops the robot, not the process

Why processes: Python's GIL. The matcher releases and re-takes the GIL many times per scan,
and a zenoh callback waiting for it can be starved for the whole scan (~5 ms), so the pose
queryable only keeps its latency when the heavy work runs in another process; processes also
use the other cores. Why shared: a worker process costs ~150 MB of imports (gtsam, scipy,
filterpy) before any data, so one per robot made 8 robots take 1.7 GB; a pool of one per core
uses every core and pays the imports once per core, and a robot adds only its own state. The
robot's queue, counters, snapshots and publishing stay in the service process either way
(service/robot.py).

Isolation within a worker: every request names its robot, and its reply (the value, or what it
raised, as ("err", (code, message))) goes to that robot's request alone; no robot's request
touches another robot's RobotHost. A worker process that dies (a crash in native code, the
OOM killer, kill -9) takes every robot pinned to it: the pool starts another in its place, and
each of those robots is re-pinned and restored from its store by its supervision
(service/robot.py: Robot.supervise), the message it died under tried once more.

This module imports no pipeline code (nor gtsam, scipy, filterpy): the service process never
loads them when the pipelines run in workers (tests/test_workers_imports.py).
"""

from __future__ import annotations

import itertools
import logging
import os
import pickle
import queue
import sys
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any, Callable, Optional, Union

from proto.errors import BadInput, InternalError, ServiceUnavailable, error_class

__all__ = ["PipelineSettings", "WorkerPool", "WorkerProcess", "ProcessBackend", "WorkerFailed", "WORKER_NICE",
           "pool_size", "RobotHost"]

log = logging.getLogger("zenloc.service")

# Scan matching is throughput work, answering queries latency work: workers run niced.
WORKER_NICE = 10

#: how each pipeline kind is described in replies ("robot 'r1' maps with a spinning laser")
_DOING = {"laser2d": "maps with a 2D laser", "sweep": "maps with a spinning laser",
          "turntable": "maps with a turntable scanner"}


def __getattr__(name: str):
    """``service.workers.RobotHost``, where it used to be (it lives in service/host.py, which
    imports the pipelines: only on first use)."""
    if name == "RobotHost":
        from service.host import RobotHost  # noqa: PLC0415

        return RobotHost
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class WorkerFailed(InternalError):
    """The pipeline raised something that is not a ZenlocError (a bug), or its process died."""


def _as_config(value, module: str, cls: str):
    """``value`` (None: the defaults, a dict: JSON, or the model itself) as the config model
    ``module.cls``, imported now (where the pipeline runs)."""
    import importlib  # noqa: PLC0415

    model = getattr(importlib.import_module(module), cls)
    return model() if value is None else model.model_validate(value)


@dataclass(frozen=True)
class PipelineSettings:
    """What a robot's pipeline is made from (picklable: it travels to the worker process).

    ``mapping`` (pipelines.mapping2d.PipelineConfig) and ``localization``
    (pipelines.localization2d.LocalizationConfig) may be the models or their JSON (dicts, as
    ``zenloc serve --config`` reads them): the service process need not import the pipeline
    to hold them, and the worker checks them (service/host.py: settings_json) before any robot."""

    mapping: Any = None                 # None: PipelineConfig's defaults
    localization: Any = None            # None: LocalizationConfig's defaults
    map_file: Optional[str] = None      # serve --map: every 2D laser robot localizes on it
    data_dir: Optional[str] = None      # serve --data-dir: every robot kept in DIR/<robot>.zlmap
    store: Optional[str] = None         # serve --store DIR|postgresql://...: the same, either backend
    holder: Optional[str] = None        # this host's name in a PostgreSQL store's leases (default host:pid)
    lock_timeout: float = 10.0          # how long a new writer waits for the robot's previous one
    steal: bool = False                 # fleet: then take the PostgreSQL lease all the same (fenced)
    terminate_after: Optional[float] = None  # fleet, the previous owner's host is gone: end its sessions

    @property
    def store_target(self) -> Optional[str]:
        """Where durable robots are kept (a directory or a postgresql:// URL), or None."""
        return self.store if self.store is not None else self.data_dir

    def mapping_config(self):
        """The PipelineConfig (imports the 2D mapping pipeline)."""
        return _as_config(self.mapping, "pipelines.mapping2d", "PipelineConfig")

    def localization_config(self):
        """The LocalizationConfig (imports the 2D localization pipeline)."""
        return _as_config(self.localization, "pipelines.localization2d", "LocalizationConfig")

    @property
    def fuser(self):
        """The filter a robot's odometry drives before its first scan (its pipeline keeps it)."""
        return (self.localization_config() if self.map_file is not None else self.mapping_config()).fuser

    def make(self, name: str, kind: str):
        """The pipeline for a robot whose scans are of sensor ``kind`` (imported now)."""
        what = {"laser2d": "2D laser scans", "sweep": "sweeps", "turntable": "turntable frames"}.get(kind, kind)
        if kind == "laser2d":
            if self.map_file is not None:
                from pipelines.localization2d import LaserLocalization  # noqa: PLC0415
                from service.store import read_map  # noqa: PLC0415

                return LaserLocalization(name, read_map(self.map_file), self.localization_config())
            from pipelines.mapping2d import LaserMapping  # noqa: PLC0415

            return LaserMapping(name, self.mapping_config())
        if self.map_file is not None:
            raise BadInput(f"robot {name!r}: this service localizes 2D laser robots on a saved map "
                           f"(serve --map); {what} are refused")
        if self.store_target is not None:
            raise BadInput(f"the durable store (--data-dir, --store) keeps 2D laser robots only, for now; {what} are "
                           "refused (serve without --data-dir for this robot)")
        if kind == "sweep":
            from pipelines.sweeps import SweepMapping  # noqa: PLC0415

            return SweepMapping(name)
        if kind == "turntable":
            from pipelines.turntable import TurntableMapping  # noqa: PLC0415

            return TurntableMapping(name)
        raise BadInput(f"no pipeline for sensor kind {kind!r}")


#: a robot's pipeline comes from settings (picked by its first scan) or, in tests, from a
#: callable that makes one kind for every robot at once (a module-level one: picklable)
Factory = Union[PipelineSettings, Callable[[str], Any]]


def _result(status: str, value):
    """A reply's value, or the error it carries raised (code "internal": WorkerFailed)."""
    if status == "ok":
        return value
    code, message = value
    cls = WorkerFailed if code == "internal" else error_class(code)
    exc = cls(message)
    exc.code = code
    raise exc


class WorkerProcess:
    """One pool worker: a child Python process hosting many robots (service/host.py:
    worker_main), and the connection to it.

    A plain subprocess (not multiprocessing's spawn/forkserver): nothing of the parent's
    __main__ is re-run, and nothing is forked from a process that runs zenoh's threads. It
    needs ~1.5 s to import the pipelines; requests queue meanwhile.

    Many robot threads call into one worker. Each request carries an id; a writer thread sends
    the requests in the order they were made, a reader thread hands each reply to the request
    it answers (a Future). Not one lock around send and receive: the worker is serial either
    way, but with the lock it would idle between two requests until the service's next robot
    thread wakes up and gets the GIL (shared with every robot's thread and zenoh's), and
    Python's Lock does not hand over in the order threads came; with ids the requests wait in
    the socket in arrival order and the worker goes from one to the next at once. And nothing
    but a robot's own wait blocks: ``submit`` only queues (never a socket write that a busy
    worker's full buffer could hold up, e.g. under the service's lock). A request's args and
    its reply's value are pickled apart from the frame (service/host.py: worker_main).
    """

    def __init__(self, index: int, hello: Factory | None = None):
        import socket
        import subprocess
        from multiprocessing.connection import Connection

        self.index = index
        parent_sock, child_sock = socket.socketpair()
        fd = child_sock.fileno()
        paths = [os.getcwd() if p == "" else p for p in sys.path]
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in paths if os.path.isdir(p)))
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-c", "import service.host as h; h.worker_entry()", str(fd)],
                pass_fds=(fd,), env=env, stdin=subprocess.DEVNULL)
        finally:
            child_sock.close()
        self.pid = self.proc.pid
        self.started = time.monotonic()
        self.conn = Connection(parent_sock.detach())
        self.handles: set[int] = set()   # the robots pinned here (their handle ids; the pool's lock)
        self._lock = threading.Lock()    # guards _pending and dead
        self._pending: dict[int, Future] = {}
        self._ids = itertools.count(1)
        self._out: queue.SimpleQueue = queue.SimpleQueue()
        self.dead = False
        self.returncode: Optional[int] = None
        threading.Thread(target=self._write, name=f"zenloc-pool{index}-send", daemon=True).start()
        threading.Thread(target=self._read, name=f"zenloc-pool{index}-recv", daemon=True).start()
        #: its first reply: the pipeline settings checked (service/host.py: settings_json), its pid
        self.hello = self.submit("hello", 0, (hello,))

    def __repr__(self) -> str:
        return f"<pool worker {self.index} pid {self.pid}{' dead' if self.dead else ''}>"

    def alive(self) -> bool:
        return not self.dead and self.proc.poll() is None

    def why_dead(self) -> str:
        code = self.proc.poll() if self.returncode is None else self.returncode
        return f"its pipeline process (pid {self.pid}, shared by the robots of pool worker {self.index}) died " \
               f"(exit code {code})"

    def submit(self, op: str, robot: int, args: tuple = ()) -> Future:
        """Send (op, robot, args); the Future gets the reply ((status, value)), or WorkerFailed
        if the process dies first. Never blocks."""
        fut: Future = Future()
        with self._lock:
            if self.dead:
                fut.set_exception(WorkerFailed(self.why_dead()))
                return fut
            rid = next(self._ids)
            self._pending[rid] = fut
        self._out.put((rid, op, robot, args))
        return fut

    def _write(self) -> None:
        while True:
            item = self._out.get()
            if item is None:
                break
            rid, op, robot, args = item
            try:  # the args apart from the frame: one that does not pickle fails its request alone
                blob = pickle.dumps(args, protocol=pickle.HIGHEST_PROTOCOL)
            except Exception as exc:
                self._fail(rid, InternalError(f"{op} could not be sent to the pipeline process: "
                                              f"{type(exc).__name__}: {exc}"))
                continue
            try:
                self.conn.send((rid, op, robot, blob))
            except (OSError, ValueError):   # gone (the reader says so), or closed by us
                break

    def _fail(self, rid: int, exc: BaseException) -> None:
        with self._lock:
            fut = self._pending.pop(rid, None)
        if fut is not None:
            fut.set_exception(exc)

    def _read(self) -> None:
        while True:
            try:
                rid, status, blob = self.conn.recv()
            except Exception:   # EOF: the process is gone (or we closed it)
                break
            try:
                value = pickle.loads(blob)
            except Exception as exc:  # (a class this process does not have): that request alone fails
                self._fail(rid, InternalError(f"the pipeline process's reply does not unpickle here: "
                                              f"{type(exc).__name__}: {exc}"))
                continue
            with self._lock:
                fut = self._pending.pop(rid, None)
            if fut is not None:
                fut.set_result((status, value))
        with self._lock:
            self.dead = True
            pending, self._pending = self._pending, {}
        try:
            self.returncode = self.proc.wait(1.0)
        except Exception:
            pass
        self._out.put(None)
        for fut in pending.values():
            fut.set_exception(WorkerFailed(self.why_dead()))

    def call(self, op: str, robot: int = 0, args: tuple = (), timeout: Optional[float] = None):
        """``submit`` and wait for the value (raised: its error, WorkerFailed if the process died)."""
        return _result(*self.submit(op, robot, args).result(timeout))

    def close(self, timeout: float = 5.0, ask: bool = True) -> None:
        """Ask it to stop (its robots' stores close), then wait, then kill."""
        import subprocess

        if self.proc.poll() is None:
            if ask:
                self._out.put((0, "close", 0, ()))
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                log.warning("pool worker %d (pid %d) did not exit; killing it", self.index, self.pid)
                self.proc.kill()
                self.proc.wait(2.0)
        self._out.put(None)
        try:
            self.conn.close()
        except OSError:
            pass


class ProcessBackend:
    """One robot's handle onto the pool worker it is pinned to: RobotHost's operations
    (add_odometry, add, counters, trajectory, ...), run there under the handle's id.

    It opens the robot on the worker when made (a durable robot is restored from its store
    there, first thing); the first operation waits for that. ``close`` drops the robot from the
    worker (its store closes), not the process. ``alive()`` is False once the worker died or the
    robot could not be opened: its supervision (service/robot.py) then gets it another handle."""

    assigned = True   # (service/robot.py: backend_dead)
    _ids = itertools.count(1)

    def __init__(self, worker: WorkerProcess, name: str, factory: Factory,
                 release: Optional[Callable[["ProcessBackend"], None]] = None):
        self.worker = worker
        self.proc = worker.proc
        self.name = name
        self.id = next(ProcessBackend._ids)
        self._release = release
        self.ready = False
        self.dead = False
        self.closed = False
        self._opened = worker.submit("open", self.id, (name, factory))

    def __repr__(self) -> str:
        return f"<robot {self.name!r} on {self.worker!r}>"

    def alive(self) -> bool:
        return not self.dead and not self.closed and self.worker.alive()

    def why_dead(self) -> str:
        return self.worker.why_dead() if not self.worker.alive() else "its pipeline could not be made"

    def _wait(self, fut: Future):
        try:
            return _result(*fut.result())
        except WorkerFailed as exc:
            if not self.worker.alive():
                self.dead = True
                raise WorkerFailed(f"robot {self.name!r}: {exc}") from None
            raise

    def _call(self, op: str, *args):
        if self.closed:
            raise ServiceUnavailable(f"robot {self.name!r}: its pipeline was closed")
        if self.dead:
            raise WorkerFailed(f"robot {self.name!r}: {self.why_dead()}")
        if not self.ready:
            try:
                self._wait(self._opened)
            except Exception:
                self.dead = True     # supervision gets it another (and with it another try)
                raise
            self.ready = True
        return self._wait(self.worker.submit(op, self.id, args))

    def close(self, timeout: float = 5.0) -> None:
        """Drop the robot from its worker (waiting up to ``timeout`` for that; 0: queued only),
        not the process."""
        if self.closed:
            return
        self.closed = True
        if self._release is not None:
            self._release(self)
        if not self.worker.alive():
            return
        fut = self.worker.submit("drop", self.id)
        if timeout <= 0:
            return
        try:
            _result(*fut.result(timeout))
        except Exception as exc:
            log.debug("robot %s: dropping it from its pipeline process: %s", self.name, exc)


def _op(name: str):
    def call(self, *args):
        return self._call(name, *args)

    call.__name__ = name
    call.__doc__ = f"RobotHost.{name}, in the robot's worker process."
    return call


#: the operations a handle offers (service/host.py: OPS, RobotHost's methods)
_OPS = ("add_odometry", "add", "counters", "trajectory", "map_reply", "explore", "plan", "relocalize", "loops")
for _name in _OPS:
    setattr(ProcessBackend, _name, _op(_name))


class WorkerPool:
    """``size`` worker processes the robots share (service/host.py runs in each).

    ``start`` starts them all (``prewarm``; otherwise one, and the others as robots come); each
    is sent the pipeline settings first, which it checks (``wait_ready``: a bad config fails the
    service's start). ``assign`` pins a robot to the live worker with the fewest robots, and a
    worker found dead (``assign``, ``check``: the service's supervisor) is replaced by a new one
    in its place (at most once a second per place while some worker lives)."""

    RESPAWN_EVERY = 1.0

    def __init__(self, size: int, settings: Factory, *, prewarm: bool = True):
        if size < 1:
            raise ValueError(f"a worker pool needs at least one worker, not {size}")
        self.size = size
        self.settings = settings
        self.prewarm = prewarm
        self.workers: list[Optional[WorkerProcess]] = [None] * size
        self.restarts = 0
        self._lock = threading.Lock()
        self._closed = False

    def start(self) -> "WorkerPool":
        with self._lock:
            for i in range(self.size if self.prewarm else 1):
                self.workers[i] = WorkerProcess(i, self.settings)
        return self

    def wait_ready(self, timeout: float = 120.0) -> Optional[dict]:
        """Wait until the first worker has imported the pipelines and checked the settings:
        their JSON with every default filled in (None for a test's factory). Raises the
        settings' error (BadInput) or ServiceUnavailable if the worker could not start."""
        try:
            value = _result(*self.workers[0].hello.result(timeout))
        except WorkerFailed as exc:
            raise ServiceUnavailable(f"the pipeline worker process could not start: {exc}") from None
        except TimeoutError:
            raise ServiceUnavailable(f"the pipeline worker process did not start within {timeout:.0f} s") from None
        return value["settings"]

    def _replace_dead(self) -> None:
        """With the lock held: a new process in each dead worker's place."""
        if self._closed:
            return
        now = time.monotonic()
        anyone = any(w is not None and w.alive() for w in self.workers)
        for i, w in enumerate(self.workers):
            if w is None or w.alive() or (anyone and now - w.started < self.RESPAWN_EVERY):
                continue
            log.warning("pool worker %d (pid %d) died (exit code %s) with %d robots; starting another in its place",
                        i, w.pid, w.proc.poll(), len(w.handles))
            self.workers[i] = WorkerProcess(i, self.settings)
            self.restarts += 1
            anyone = True

    def assign(self, name: str, factory: Factory) -> ProcessBackend:
        """A handle for robot ``name`` on the least-loaded live worker (opened there at once)."""
        with self._lock:
            if self._closed:
                raise ServiceUnavailable("the service is shutting down")
            self._replace_dead()
            live = [w for w in self.workers if w is not None and w.alive()]
            idle = [i for i, w in enumerate(self.workers) if w is None]
            if idle and (not live or all(w.handles for w in live)):
                self.workers[idle[0]] = WorkerProcess(idle[0], self.settings)  # not prewarmed: one more
                live.append(self.workers[idle[0]])
            if not live:   # every one died within the second: one more try now
                self.workers = [None] * self.size
                self.workers[0] = WorkerProcess(0, self.settings)
                live = [self.workers[0]]
            worker = min(live, key=lambda w: (len(w.handles), w.index))
            backend = ProcessBackend(worker, name, factory, self._release)
            worker.handles.add(backend.id)
        return backend

    def _release(self, backend: ProcessBackend) -> None:
        with self._lock:
            backend.worker.handles.discard(backend.id)

    def check(self) -> None:
        """Replace the workers that died (called by the service's supervisor)."""
        with self._lock:
            self._replace_dead()

    def live(self) -> list[WorkerProcess]:
        with self._lock:
            return [w for w in self.workers if w is not None and w.alive()]

    def info(self, timeout: float = 10.0) -> list[dict]:
        """Each live worker's pid, robots, VmRSS and VmHWM (KiB) and heavy packages loaded."""
        out = []
        for w in self.live():
            try:
                out.append({"index": w.index, **w.call("info", timeout=timeout)})
            except Exception as exc:
                out.append({"index": w.index, "pid": w.pid, "error": str(exc)})
        return out

    def close(self, timeout: float = 5.0) -> None:
        with self._lock:
            self._closed = True
            workers = [w for w in self.workers if w is not None]
        for w in workers:
            w._out.put((0, "close", 0, ()))   # all at once: they close their robots' stores in parallel
        deadline = time.monotonic() + timeout
        for w in workers:
            w.close(max(0.5, deadline - time.monotonic()), ask=False)

    def __getitem__(self, i: int) -> Optional[WorkerProcess]:
        return self.workers[i]


def pool_size(pool: Optional[int]) -> int:
    """The pool's size: ``pool``, or one worker per core."""
    if pool is None:
        return max(1, os.cpu_count() or 1)
    if int(pool) < 1:
        raise BadInput(f"--pool: a pool needs at least one worker process, not {pool}")
    return int(pool)

