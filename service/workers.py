"""Where a robot's pipeline runs: a thread of the service, or a child process of its own.

    RobotHost        one robot's pipeline, whatever its sensor: the robot's odometry goes to
                     a DeadReckoning until its first scan, whose sensor kind (proto.registry)
                     picks the pipeline (PipelineSettings.make); durable robots are journaled
                     to, and restored from, their store (service/store.py) here
    ProcessBackend   the same operations, run by a child Python process over a socket pair

Python's GIL makes the choice of where matter: the matcher releases and re-takes the GIL
many times per scan, and a zenoh callback waiting for it can be starved for the whole scan
(~5 ms), so the pose queryable only keeps a ~1 ms p99 when the heavy work runs in another
process. It also lets robots use separate cores. The robot's queue, counters, snapshot and
publishing stay in the service process either way (service/robot.py).
"""

from __future__ import annotations

import logging
import os
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Union

import numpy as np

from pipelines.contract import Capability, Counters, OdometryOutcome, Outcome, Pipeline
from pipelines.fusion import DeadReckoning
from pipelines.localization2d import LaserLocalization, LocalizationConfig
from pipelines.mapping2d import LaserMapping, PipelineConfig
from proto.errors import BadInput, InternalError, NotReady, ZenlocError, error_class
from proto.registry import plural, sensor_kind
from proto.se2 import tangent_to_world

__all__ = ["PipelineSettings", "RobotHost", "ProcessBackend", "WorkerFailed", "WORKER_NICE"]

log = logging.getLogger("zenloc.service")

# Scan matching is throughput work, answering queries latency work: the child runs niced.
WORKER_NICE = 10

#: how each pipeline kind is described in replies ("robot 'r1' maps with a spinning laser")
_DOING = {"laser2d": "maps with a 2D laser", "sweep": "maps with a spinning laser",
          "turntable": "maps with a turntable scanner"}


class WorkerFailed(InternalError):
    """The pipeline raised something that is not a ZenlocError (a bug), or its process died."""


@dataclass(frozen=True)
class PipelineSettings:
    """What a robot's pipeline is made from (picklable: it travels to the worker process)."""

    mapping: PipelineConfig = field(default_factory=PipelineConfig)
    localization: LocalizationConfig = field(default_factory=LocalizationConfig)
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

    @property
    def fuser(self):
        """The filter a robot's odometry drives before its first scan (its pipeline keeps it)."""
        return self.localization.fuser if self.map_file is not None else self.mapping.fuser

    def make(self, name: str, kind: str) -> Pipeline:
        """The pipeline for a robot whose scans are of sensor ``kind``."""
        what = {"laser2d": "2D laser scans", "sweep": "sweeps", "turntable": "turntable frames"}.get(kind, kind)
        if kind == "laser2d":
            if self.map_file is not None:
                from service.store import read_map  # noqa: PLC0415

                return LaserLocalization(name, read_map(self.map_file), self.localization)
            return LaserMapping(name, self.mapping)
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
Factory = Union[PipelineSettings, Callable[[str], Pipeline]]


class RobotHost:
    """One robot's pipeline and the operations the service calls on it (plain-data results)."""

    def __init__(self, name: str, factory: Factory):
        self.name = name
        self.factory = factory
        self.store = None
        self.pipeline: Optional[Pipeline] = None
        self.before: Optional[DeadReckoning] = None
        if not isinstance(factory, PipelineSettings):
            self.pipeline = factory(name)
            return
        self.before = DeadReckoning(factory.fuser)
        if factory.store_target is not None:
            self._open_store(factory.store_target)

    def _open_store(self, target: str) -> None:
        """A durable robot: its store, locked now (a worker of a killed service may still be
        finishing a scan on it); a stored robot is restored at once."""
        from service.store import describe, open_store  # noqa: PLC0415

        f = self.factory
        self.store = open_store(target, self.name, holder=f.holder, lock_timeout=f.lock_timeout, steal=f.steal,
                                terminate_after=f.terminate_after)
        path = describe(target)
        stored = self.store.load()
        if stored.scans:
            pipe = self.factory.make(self.name, "laser2d")
            pipe.restore(stored)
            self.pipeline = pipe
            log.warning("robot %s: resumed from %s (%d keyframes, %d factors, %d scans)", self.name, path,
                        len(stored.keyframes), len(stored.factors), len(stored.scans))

    # -- input -------------------------------------------------------------------------------
    def add_odometry(self, stamp: float, x: float, y: float, theta: float) -> OdometryOutcome:
        return (self.pipeline or self.before).add_odometry(stamp, (x, y, theta))

    def _pipeline_for(self, msg) -> Pipeline:
        kind = sensor_kind(type(msg))
        pipe = self.pipeline
        if pipe is None:
            pipe = self.factory.make(self.name, kind)
            pipe.continue_from(self.before)
            self.pipeline, self.before = pipe, None
        elif pipe.kind != kind:
            raise BadInput(f"robot {self.name!r} {_DOING.get(pipe.kind, pipe.kind)}; "
                           f"{plural(type(msg))} are refused")
        return pipe

    def add(self, msg) -> tuple[Outcome, Counters]:
        """One scan (LaserScan2D, SpinningSweep, TurntableFrame); stored before it returns."""
        pipe = self._pipeline_for(msg)
        out = pipe.add(msg)
        if self.store is not None:
            self.store.append(pipe.changes())     # COMMIT before the service acks the scan
        return out, pipe.counters()

    # -- status and queries --------------------------------------------------------------------
    def counters(self) -> Counters:
        return Counters() if self.pipeline is None else self.pipeline.counters()

    def trajectory(self):
        if self.pipeline is None:
            return np.zeros(0), np.zeros((0, 3))
        stamps, poses = self.pipeline.trajectory()
        return np.asarray(stamps, float), np.asarray(poses, float).reshape(-1, 3)

    def loops(self) -> tuple[float, np.ndarray]:
        """(stamp of the newest scan, (K, 4) loop-closure segments); none for a pipeline without loops."""
        pipe = self.pipeline
        if pipe is None or not hasattr(pipe, "loop_segments"):
            return 0.0, np.zeros((0, 4))
        stamp = pipe.counters().last_scan_stamp or 0.0
        return float(stamp), np.asarray(pipe.loop_segments(), float).reshape(-1, 4)

    def _needs(self, capability: Capability, what: str, hint: str = "") -> Pipeline:
        pipe = self.pipeline
        if pipe is None:
            raise NotReady(f"robot {self.name!r} has sent no scan yet: no {what}")
        if capability not in pipe.capabilities:
            doing = "localizes on a saved map" if pipe.counters().mode == "localization" else \
                _DOING.get(pipe.kind, pipe.kind)
            raise BadInput(f"robot {self.name!r} {doing}: no {what}{hint}")
        return pipe

    def _formats(self) -> str:
        caps = self.pipeline.capabilities
        names = [f for f, c in (("file", Capability.MAP_FILE), ("grid", Capability.TRAVERSABILITY),
                                ("png", Capability.OCCUPANCY), ("png", Capability.TRAVERSABILITY),
                                ("ply", Capability.CLOUD)) if c in caps]
        names = list(dict.fromkeys(names))
        return f" (ask for format={' or '.join(names)})" if names else " (it makes no map of its own)"

    def map_reply(self, fmt: Optional[str]) -> bytes:
        """zenloc/<robot>/map: a 2D robot's map file or occupancy PNG, a turntable robot's
        traversability grid (message or PNG), a 3D robot's cloud (PLY)."""
        from proto import wire  # noqa: PLC0415

        caps = self.pipeline.capabilities if self.pipeline is not None else frozenset()
        if fmt is None:
            fmt = "grid" if Capability.TRAVERSABILITY in caps else "file"
        hint = self._formats() if self.pipeline is not None else ""
        if fmt == "ply":
            from formats.clouds import ply_bytes  # noqa: PLC0415

            pts = self._needs(Capability.CLOUD, "3D cloud", hint).world_points()
            if not len(pts):
                raise NotReady(f"robot {self.name!r} has no complete scan yet: no cloud")
            return ply_bytes(pts)
        if fmt == "file":
            return self._map_file(self._needs(Capability.MAP_FILE, "map file of its own", hint).snapshot())
        if fmt == "png" and Capability.TRAVERSABILITY not in caps:
            return self._needs(Capability.OCCUPANCY, "occupancy grid", hint).occupancy().to_png()
        pipe = self._needs(Capability.TRAVERSABILITY, "traversability map", hint)
        return pipe.grid().to_png(None) if fmt == "png" else wire.encode(pipe.traversability_map())

    def _map_file(self, snapshot) -> bytes:
        """A map as a zenloc map file (what ``zenloc map save`` writes)."""
        from service.store import SQLiteStore  # noqa: PLC0415

        with tempfile.TemporaryDirectory(prefix="zenloc-map-") as d:
            path = Path(d) / "map.zlmap"
            with SQLiteStore(path, self.name) as store:
                store.write_map(snapshot)
            return path.read_bytes()

    def explore(self) -> bytes:
        from proto import wire  # noqa: PLC0415

        what = "traversability map, exploration or plans"
        return wire.encode(self._needs(Capability.EXPLORE, what, " (it has no turntable scanner)").explore_target())

    def plan(self, x: float, y: float) -> bytes:
        from proto import wire  # noqa: PLC0415

        what = "traversability map, exploration or plans"
        return wire.encode(self._needs(Capability.PLAN, what, " (it has no turntable scanner)").plan_path(x, y))

    def relocalize(self, hint, sigma_xy: float, sigma_theta: float) -> dict:
        pipe = self.pipeline
        if pipe is not None and Capability.RELOCALIZE not in pipe.capabilities and pipe.kind == "laser2d":
            raise BadInput(f"robot {self.name!r} is mapping, not localizing on a saved map "
                           "(serve --map FILE): there is no saved map to search")
        pipe = self._needs(Capability.RELOCALIZE, "map to relocalize on")
        cov = None if hint is None else np.diag([sigma_xy ** 2, sigma_xy ** 2, sigma_theta ** 2])
        r = pipe.relocalize(None if hint is None else np.asarray(hint, float), cov)
        pose, cov = np.asarray(r.pose, float), np.asarray(r.covariance, float)
        if not (np.isfinite(pose).all() and np.isfinite(cov).all()):   # a failure with no guess at all
            pose, cov = np.zeros(3), np.diag([1e6, 1e6, 1e2])
        B = tangent_to_world(float(pose[2]))  # the wire's covariances are world-additive
        return {"success": bool(r.success), "pose": pose, "covariance": B @ cov @ B.T,
                "score": float(r.score), "confidence": float(r.confidence), "reason": r.reason,
                "seconds": float(r.seconds), "candidates": int(r.candidates_tried),
                "stamp": float(pipe._last_scan_stamp)}

    def close(self, timeout: float = 0.0) -> None:
        if self.store is not None:
            self.store.close()
            self.store = None


#: the operations a backend offers (RobotHost's methods, called by name in the child)
OPS = ("add_odometry", "add", "counters", "trajectory", "map_reply", "explore", "plan", "relocalize", "loops")


def worker_main(conn, name: str, factory: Factory) -> None:
    """Serve (op, args) requests on ``conn`` with a RobotHost until "close" or EOF."""
    try:
        host = RobotHost(name, factory)
    except Exception as exc:
        logging.getLogger("zenloc.worker").exception("robot %s: cannot create its pipeline", name)
        conn.send(("err", (getattr(exc, "code", "internal") if isinstance(exc, ZenlocError) else "internal",
                           f"cannot create pipeline: {type(exc).__name__}: {exc}")))
        return
    conn.send(("ok", None))
    while True:
        try:
            op, args = conn.recv()
        except (EOFError, OSError):
            return
        if op == "close":
            host.close()
            return
        try:
            if op not in OPS:
                raise InternalError(f"unknown operation {op!r}")
            reply = ("ok", getattr(host, op)(*args))
        except ZenlocError as exc:
            reply = ("err", (exc.code, str(exc)))
        except Exception as exc:
            logging.getLogger("zenloc.worker").exception("robot %s: %s failed", name, op)
            reply = ("err", ("internal", f"{type(exc).__name__}: {exc}"))
        try:
            conn.send(reply)
        except (EOFError, OSError):
            return


def _die_with_parent() -> None:
    """Exit when the service process is gone (even by kill -9), so an orphan never keeps
    working on a robot whose store a restarted service resumes. (Not PR_SET_PDEATHSIG: it
    fires when the creating *thread* exits, and backends are created on zenoh's threads.)
    The store's flock covers the scan an orphan may still be finishing."""
    import threading
    import time

    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.2)
        os._exit(1)

    threading.Thread(target=watch, name="zenloc-parent-watch", daemon=True).start()


def worker_entry() -> None:
    """Child process entry: ``python -c "import service.workers as w; w.worker_entry()" FD``."""
    import signal
    from multiprocessing.connection import Connection

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent owns Ctrl-C and stops us
    _die_with_parent()
    # Scan matching is throughput work; answering queries is latency work. A lower
    # priority lets the kernel run the service's query threads the moment they wake.
    try:
        os.nice(WORKER_NICE)
    except OSError:
        pass
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s zenloc worker: %(message)s")
    if os.environ.get("ZENLOC_WORKER_STORE") == "postgresql":  # a spare: ready for its robot's store too
        try:
            import service.store_pg  # noqa: F401, PLC0415
        except ImportError:
            pass
    conn = Connection(int(sys.argv[1]))
    try:
        name, factory = conn.recv()
    except (EOFError, OSError):
        return
    worker_main(conn, name, factory)


class ProcessBackend:
    """RobotHost's operations, run by a child Python process over a socket pair.

    A plain subprocess (not multiprocessing's spawn/forkserver): nothing of the
    parent's __main__ is re-run, and nothing is forked from a process that runs
    zenoh's threads. The child needs ~1.5 s to import the pipeline; messages
    queue meanwhile.
    """

    def __init__(self):
        """Start the interpreter now (it imports the pipeline meanwhile); assign() gives it a robot."""
        import socket
        import subprocess
        from multiprocessing.connection import Connection

        self.name = "(spare)"
        parent_sock, child_sock = socket.socketpair()
        fd = child_sock.fileno()
        paths = [os.getcwd() if p == "" else p for p in sys.path]
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in paths if os.path.isdir(p)))
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-c", "import service.workers as w; w.worker_entry()", str(fd)],
                pass_fds=(fd,), env=env, stdin=subprocess.DEVNULL)
        finally:
            child_sock.close()
        self.conn = Connection(parent_sock.detach())
        self.assigned = False
        self.ready = False
        self.dead = False

    def assign(self, name: str, factory: Factory) -> "ProcessBackend":
        self.name = name
        self.assigned = True
        try:
            self.conn.send((name, factory))
        except OSError:
            self.dead = True
        return self

    def alive(self) -> bool:
        return not self.dead and self.proc.poll() is None

    def _recv(self):
        try:
            return self.conn.recv()
        except (EOFError, OSError):
            self.dead = True
            try:
                self.proc.wait(1.0)
            except Exception:
                pass
            raise WorkerFailed(f"robot {self.name!r}: its pipeline process died "
                               f"(exit code {self.proc.returncode})") from None

    @staticmethod
    def _result(status: str, value):
        if status == "ok":
            return value
        code, message = value
        cls = WorkerFailed if code == "internal" else error_class(code)
        exc = cls(message)
        exc.code = code
        raise exc

    def _call(self, op: str, *args):
        if self.dead:
            raise WorkerFailed(f"robot {self.name!r}: its pipeline process is gone "
                               f"(exit code {self.proc.returncode})")
        if not self.ready:
            status, value = self._recv()
            if status != "ok":
                self.dead = True
            self._result(status, value)
            self.ready = True
        try:
            self.conn.send((op, args))
        except OSError:
            self.dead = True
            raise WorkerFailed(f"robot {self.name!r}: its pipeline process is gone") from None
        return self._result(*self._recv())

    def close(self, timeout: float = 5.0) -> None:
        import subprocess

        try:
            if self.assigned:
                self.conn.send(("close", ()))
            else:
                self.conn.close()  # a spare waits for its robot: EOF ends it
        except OSError:
            pass
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            log.warning("robot %s: pipeline process did not exit; killing it", self.name)
            self.proc.kill()
            self.proc.wait(2.0)
        if not self.conn.closed:
            self.conn.close()


def _op(name: str):
    def call(self, *args):
        return self._call(name, *args)

    call.__name__ = name
    call.__doc__ = f"RobotHost.{name}, in the child process."
    return call


for _name in OPS:
    setattr(ProcessBackend, _name, _op(_name))

