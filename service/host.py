"""What runs where a robot's pipeline runs: in a pool worker process (service/workers.py), or,
with ``workers="thread"``, in the service process itself.

    RobotHost      one robot's pipeline, whatever its sensor: the robot's odometry goes to a
                   DeadReckoning until its first scan, whose sensor kind (proto.registry) picks
                   the pipeline (PipelineSettings.make); durable robots are journaled to, and
                   restored from, their store (service/store.py) here
    worker_main    a pool worker's loop: many robots' RobotHosts, each request naming its robot
    worker_entry   the worker process's entry (``python -c "import service.host as h; h.worker_entry()" FD``)

This module is where the pipelines (and with them gtsam, scipy, filterpy) are imported: the
service process imports it only for thread workers. A 2D worker imports the 2D pipelines at
start; sweeps and turntables (open3d) only when such a robot comes.
"""

from __future__ import annotations

import logging
import os
import pickle
import sys
import tempfile
from pathlib import Path
from typing import Optional

import numpy as np

from pipelines.contract import Capability, Counters, OdometryOutcome, Outcome, Pipeline
from pipelines.fusion import DeadReckoning
import pipelines.localization2d  # noqa: F401  (imported now, while the worker waits for its first robot)
import pipelines.mapping2d  # noqa: F401
from proto.errors import BadInput, InternalError, NotReady, ZenlocError, first_problem
from proto.registry import plural, sensor_kind
from proto.se2 import tangent_to_world
from service.workers import _DOING, WORKER_NICE, Factory, PipelineSettings

__all__ = ["RobotHost", "OPS", "settings_json", "worker_main", "worker_entry"]

log = logging.getLogger("zenloc.service")


class RobotHost:
    """One robot's pipeline and the operations the service calls on it (plain-data results).

    ``background`` (a pool worker's hosts): a 2D mapping pipeline's loop searches leave the
    scan's path (LaserMapping.background) and the worker does them in ``idle`` when no request
    waits; otherwise each runs in the scan that made its keyframe."""

    def __init__(self, name: str, factory: Factory, background: bool = False):
        self.name = name
        self.background = background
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
            self.pipeline = self._background(pipe)
            log.warning("robot %s: resumed from %s (%d keyframes, %d factors, %d scans)", self.name, path,
                        len(stored.keyframes), len(stored.factors), len(stored.scans))

    # -- input -------------------------------------------------------------------------------
    def add_odometry(self, stamp: float, x: float, y: float, theta: float) -> OdometryOutcome:
        return (self.pipeline or self.before).add_odometry(stamp, (x, y, theta))

    def _pipeline_for(self, msg) -> Pipeline:
        kind = sensor_kind(type(msg))
        pipe = self.pipeline
        if pipe is None:
            pipe = self._background(self.factory.make(self.name, kind))
            pipe.continue_from(self.before)
            self.pipeline, self.before = pipe, None
        elif pipe.kind != kind:
            raise BadInput(f"robot {self.name!r} {_DOING.get(pipe.kind, pipe.kind)}; "
                           f"{plural(type(msg))} are refused")
        return pipe

    def _background(self, pipe: Pipeline) -> Pipeline:
        if self.background and hasattr(pipe, "run_deferred"):
            pipe.background = True
        return pipe

    def idle(self) -> bool:
        """One waiting loop search of this robot's, if it has one; True if it did one. Its
        loops join the graph with the robot's next batch, and reach the store with the next
        scan's rows (a crash before then loses only those loop chances, not the map)."""
        pipe = self.pipeline
        if pipe is None or not getattr(pipe, "deferred", 0):
            return False
        pipe.run_deferred(1)
        return True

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


#: the operations a robot's handle offers (RobotHost's methods, called by name in the worker)
OPS = ("add_odometry", "add", "counters", "trajectory", "map_reply", "explore", "plan", "relocalize", "loops")

#: the packages a worker reports as loaded (``info``): what the import rules are about
WATCHED = ("gtsam", "scipy", "filterpy", "open3d", "matplotlib", "cv2", "psycopg")


def settings_json(factory: Factory) -> Optional[dict]:
    """The pipeline configs of ``factory`` checked and with every default filled in, as JSON
    ({"mapping": ..., "localization": ...}); None for a test's pipeline factory. A bad config
    is BadInput (the service's start fails with it, before any robot)."""
    if not isinstance(factory, PipelineSettings):
        return None
    from pydantic import ValidationError  # noqa: PLC0415

    out = {}
    for part, get in (("mapping", factory.mapping_config), ("localization", factory.localization_config)):
        try:
            out[part] = get().model_dump(mode="json")
        except ValidationError as exc:
            what = "pipeline" if part == "mapping" else "localization"
            raise BadInput(f"invalid {what} config: {first_problem(exc)}") from None
    return out


def _memory_kb() -> tuple[int, int]:
    """(VmRSS, VmHWM) of this process, in KiB."""
    got = {}
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(("VmRSS:", "VmHWM:")):
                    got[line.split(":")[0]] = int(line.split()[1])
    except OSError:
        pass
    return got.get("VmRSS", 0), got.get("VmHWM", 0)


def _info(hosts: dict) -> dict:
    rss, hwm = _memory_kb()
    return {"pid": os.getpid(), "robots": sorted(h.name for h in hosts.values()), "rss_kb": rss, "hwm_kb": hwm,
            "modules": [m for m in WATCHED if m in sys.modules],
            # each robot's loop searches still to do in the background (RobotHost.idle)
            "searches_waiting": {h.name: int(getattr(h.pipeline, "deferred", 0)) for h in hosts.values()}}


def worker_main(conn) -> None:
    """Serve requests on ``conn`` until "close" or EOF: ``(id, op, robot, args)`` in,
    ``(id, "ok", value)`` or ``(id, "err", (code, message))`` out, one at a time in the order
    they came; ``args`` and the value are pickled apart from the frame, so one that does not
    unpickle (or pickle) on the other side fails its request alone, not the connection.

    ``robot`` is the handle id the service gave the robot (a robot dropped and opened again
    gets a new one, so a late request of its old handle never reaches its new pipeline). Ops:
    "hello" (the settings, checked: settings_json), "info", "open" (name, factory: a RobotHost),
    "drop" (closed: its store too, and forgotten), and RobotHost's OPS. Whatever one robot's
    request raises is that request's reply; no other robot's RobotHost is touched."""
    wlog = logging.getLogger("zenloc.worker")
    hosts: dict[int, RobotHost] = {}
    turn = 0          # whose waiting loop search is next (round robin over the robots)
    try:
        while True:
            try:
                # Requests first; with none waiting, one robot's waiting loop search, then look
                # again (a search is tens of ms: a request waits for at most one).
                while not conn.poll(0 if hosts else None):
                    robots = list(hosts.values())
                    if not any(_idle(robots[(turn + i) % len(robots)], wlog) for i in range(len(robots))):
                        conn.poll(None)          # nothing to do: wait for the next request
                        break
                    turn += 1
                rid, op, robot, blob = conn.recv()
            except (EOFError, OSError):
                return
            if op == "close":
                return
            host = hosts.get(robot)
            name = getattr(host, "name", robot)
            try:
                args = pickle.loads(blob)
                if op == "open":
                    name = args[0]
                status, value = "ok", _serve(hosts, op, robot, host, args)
            except Exception as exc:
                status = "err"
                if op == "open":  # as a robot's own process answered it: the code, and what failed
                    wlog.exception("robot %s: cannot create its pipeline", name)
                    value = (exc.code if isinstance(exc, ZenlocError) else "internal",
                             f"cannot create pipeline: {type(exc).__name__}: {exc}")
                elif isinstance(exc, ZenlocError):
                    value = (exc.code, str(exc))
                else:
                    wlog.exception("robot %s: %s failed", name, op)
                    value = ("internal", f"{type(exc).__name__}: {exc}")
            try:
                out = pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)
            except Exception as exc:
                wlog.exception("robot %s: the reply to %s does not pickle", name, op)
                status, out = "err", pickle.dumps(("internal", f"its reply does not pickle: {type(exc).__name__}: "
                                                               f"{exc}"))
            try:
                conn.send((rid, status, out))
            except (EOFError, OSError):
                return
    finally:
        for host in hosts.values():
            try:
                host.close()
            except Exception:
                wlog.exception("robot %s: closing it failed", host.name)


def _idle(host: RobotHost, wlog) -> bool:
    """host.idle(), its exceptions logged (the pipeline undoes a failed search itself)."""
    try:
        return host.idle()
    except Exception:
        wlog.exception("robot %s: its background loop search failed", host.name)
        return False


def _serve(hosts: dict, op: str, robot: int, host: Optional[RobotHost], args: tuple):
    """One request's value (worker_main)."""
    if op == "hello":
        return {"pid": os.getpid(), "settings": settings_json(args[0])}
    if op == "info":
        return _info(hosts)
    if op == "open":
        name, factory = args
        if host is not None:
            raise InternalError(f"robot {name!r}: opened twice on one pipeline process")
        hosts[robot] = RobotHost(name, factory, background=True)
        return None
    if op == "drop":
        if host is not None:
            del hosts[robot]
            host.close()
        return None
    if host is None:
        raise InternalError(f"no robot {robot} on this pipeline process")
    if op not in OPS:
        raise InternalError(f"unknown operation {op!r}")
    return getattr(host, op)(*args)


def _die_with_parent() -> None:
    """Exit when the service process is gone (even by kill -9), so an orphan never keeps
    working on a robot whose store a restarted service resumes. (Not PR_SET_PDEATHSIG: it
    fires when the creating *thread* exits, and workers are started on whichever thread
    needs one.) The store's lock covers the scan an orphan may still be finishing."""
    import threading
    import time

    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.2)
        os._exit(1)

    threading.Thread(target=watch, name="zenloc-parent-watch", daemon=True).start()


def worker_entry() -> None:
    """The worker process's entry: ``python -c "import service.host as h; h.worker_entry()" FD``."""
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
    if os.environ.get("ZENLOC_WORKER_STORE") == "postgresql":  # ready for its robots' stores too
        try:
            import service.store_pg  # noqa: F401, PLC0415
        except ImportError:
            pass
    worker_main(Connection(int(sys.argv[1])))
