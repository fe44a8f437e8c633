"""Where a robot's pipeline runs: a thread of the service, or a child process of its own."""

from __future__ import annotations

import logging
import os
import sys
from typing import Callable

import numpy as np

from frontends.scan2d import ranges_to_points
from proto.se2 import tangent_to_world

from proto.errors import (Backpressure, BadInput, NotReady, ServiceUnavailable, TimeBackwards, UnknownRobot,
    ZenlocError)
from pipelines.mapping2d import PipelineConfig, RobotPipeline

log = logging.getLogger("zenloc.service")

# Scan matching is throughput work, answering queries latency work: the child runs niced.
WORKER_NICE = 10


# A robot's pipeline runs either in a thread of this process ("thread") or in a
# child process of its own ("process", the default). Python's GIL makes the
# choice matter: the matcher releases and re-takes the GIL many times per scan,
# and a zenoh callback waiting for it can be starved for the whole scan (~5 ms),
# so the pose queryable only keeps a ~1 ms p99 when the heavy work runs in
# another process. It also lets robots use separate cores. The robot's queue,
# counters, snapshot and publishing stay in this process either way.


def default_pipeline(config: PipelineConfig, name: str) -> RobotPipeline:
    return RobotPipeline(name, config)


class LocalBackend:
    """The pipeline operations a robot's worker needs, with plain-data results."""

    def __init__(self, pipeline: RobotPipeline):
        self.pipeline = pipeline

    def odometry(self, stamp: float, x: float, y: float, theta: float):
        pipe = self.pipeline
        pose, cov = pipe.add_odometry(stamp, (x, y, theta))
        return np.asarray(pose, float), np.asarray(cov, float), bool(pipe.fuser.initialized)

    def scan(self, stamp: float, ranges: np.ndarray, angle_min: float, angle_increment: float,
             range_min: float, range_max: float, mount, odom):
        pipe = self.pipeline
        points = ranges_to_points(ranges, angle_min, angle_increment, range_min, range_max, mount=mount,
                                  max_usable_range=pipe.config.laser.max_range)
        out = pipe.add_scan(stamp, points, None if odom is None else np.asarray(odom, float))
        return {"pose": np.asarray(out.pose, float), "covariance": np.asarray(out.covariance, float),
                "processing_ms": float(out.processing_ms), "keyframes": len(pipe.graph),
                "loops_accepted": pipe.loops_accepted, "loops_rejected": pipe.loops_rejected,
                "fused": self._fused(), **self._report()}

    def sweep(self, msg):
        """One spinning-laser sweep (proto.SpinningSweep). A robot's first sweep makes its
        pipeline a SweepPipeline (a robot has one sensor: the server refuses a second)."""
        from frontends.spin_geometry import from_message

        from pipelines.sweeps import SweepPipeline

        pipe = self._adopt(SweepPipeline, "sweeps")
        out = pipe.add_sweep(msg.stamp, from_message(msg, max_range=pipe.config.sweep.max_range),
                             viewpoint=tuple((msg.mount.matrix() @ msg.laser.matrix())[:3, 3]))
        return {"pose": np.asarray(out.pose, float), "covariance": np.asarray(out.covariance, float),
                "processing_ms": float(out.processing_ms), "keyframes": len(pipe.graph),
                "loops_accepted": pipe.loops_accepted, "loops_rejected": pipe.loops_rejected,
                "degenerate_scans": pipe.flag_counts.get("degenerate", 0),
                "sparse_scans": pipe.flag_counts.get("sparse", 0), "fused": self._fused()}

    def frame(self, msg):
        """One turntable frame (proto.TurntableFrame); a robot's first makes its pipeline a
        TurntablePipeline, as sweep() does."""
        from pipelines.turntable import TurntablePipeline

        pipe = self._adopt(TurntablePipeline, "turntable frames")
        out = pipe.add_frame(msg)
        return {"pose": np.asarray(out.pose, float), "covariance": np.asarray(out.covariance, float),
                "processing_ms": float(out.processing_ms), "keyframes": len(pipe.graph),
                "loops_accepted": 0, "loops_rejected": 0, "fused": self._fused()}

    def _fused(self):
        """(stamp, pose, covariance) the published pose is now, after the scan's correction;
        None before the filter has a map pose. Without it a robot that stands still while
        it scans (no odometry after the scan) would be answered the pose from before it."""
        pipe = self.pipeline
        if not pipe.fuser.initialized or not np.isfinite(pipe._last_odom_stamp):
            return None
        return (float(pipe._last_odom_stamp), np.asarray(pipe.fuser.pose, float),
                np.asarray(pipe.published_covariance(), float))

    def _adopt(self, cls, what: str):
        """The robot's pipeline as ``cls``: made from the fresh 2D one on the robot's first such
        message (its odometry so far carries over); refused once 2D scans were mapped."""
        pipe = self.pipeline
        if isinstance(pipe, cls):
            return pipe
        if not isinstance(pipe, RobotPipeline) or pipe.scans_processed or len(pipe.graph):
            raise BadInput(f"robot {pipe.name!r} already maps with another sensor (or localizes on a 2D "
                           f"map); {what} are refused")
        if pipe.journal is not None:
            raise BadInput(f"the durable store (--data-dir) keeps 2D laser robots only, for now; {what} are "
                           "refused (serve without --data-dir for this robot)")
        new = cls(pipe.name)
        new.odometry, new.fuser, new.fused = pipe.odometry, pipe.fuser, pipe.fused
        new._last_odom_stamp, new.odom_processed = pipe._last_odom_stamp, pipe.odom_processed
        self.pipeline = new
        return new

    def _turntable(self):
        pipe = self.pipeline
        if not hasattr(pipe, "add_frame"):
            raise BadInput(f"robot {pipe.name!r} has no turntable scanner: no traversability map, exploration "
                           "or plans")
        return pipe

    def map_reply(self, fmt) -> bytes:
        """zenloc/<robot>/map: the 2D map file or its occupancy grid as PNG; the turntable
        robot's traversability grid (message or PNG); a 3D robot's cloud as PLY."""
        pipe = self.pipeline
        turntable = hasattr(pipe, "add_frame")
        if fmt is None:
            fmt = "grid" if turntable else "file"
        if fmt == "ply":
            return self.cloud_ply()
        if fmt == "file":
            if turntable:
                raise BadInput(f"robot {pipe.name!r} maps with a turntable scanner: ask for "
                               "format=grid, png or ply")
            return self.map_bytes()
        if fmt == "png" and not turntable:
            return self.occupancy_png()
        return self.grid(fmt)

    def occupancy_png(self) -> bytes:
        """A 2D laser robot's occupancy grid (its keyframe scans at the graph's poses) as PNG."""
        from pipelines.durable import snapshot
        from pipelines.records import map_occupancy

        pipe = self.pipeline
        if not isinstance(pipe, RobotPipeline):
            kind = "a spinning laser: ask for format=ply" if hasattr(pipe, "add_sweep") else \
                "a saved map it localizes on: it makes no map of its own"
            raise BadInput(f"robot {pipe.name!r} has {kind}")
        if not len(pipe.graph):
            raise NotReady(f"robot {pipe.name!r} has no keyframes yet")
        return map_occupancy(snapshot(pipe)).to_png()

    def cloud_ply(self) -> bytes:
        """A 3D robot's world cloud (sweeps, or turntable scans) as a binary PLY."""
        from formats.clouds import ply_bytes

        pipe = self.pipeline
        if not hasattr(pipe, "world_points"):
            raise BadInput(f"robot {pipe.name!r} has a 2D laser: no 3D cloud (ask for format=file or png)")
        pts = pipe.world_points()
        if not len(pts):
            raise NotReady(f"robot {pipe.name!r} has no complete scan yet: no cloud")
        return ply_bytes(pts)

    def grid(self, fmt: str) -> bytes:
        """The traversability map: a TraversabilityMap message, or PNG bytes."""
        from proto import wire
        from proto.models import TraversabilityMap

        pipe = self._turntable()
        g = pipe.grid()
        if fmt == "png":
            return g.to_png(None)
        return wire.encode(TraversabilityMap(robot=pipe.name, stamp=pipe._grid_stamp, origin_x=float(g.origin[0]),
                                             origin_y=float(g.origin[1]), resolution=float(g.resolution),
                                             cells=g.as_codes(), scans=len(pipe.scans),
                                             points=int(sum(len(s.points) for s in pipe.scans))))

    def explore(self) -> bytes:
        from proto import wire
        from proto.models import ExploreTarget, Pose2D

        pipe = self._turntable()
        f, path = pipe.explore()
        stamp = pipe._grid_stamp
        if f is None:
            return wire.encode(ExploreTarget(robot=pipe.name, stamp=stamp, done=True))
        return wire.encode(ExploreTarget(
            robot=pipe.name, stamp=stamp, done=False, target=Pose2D(x=float(f.target[0]), y=float(f.target[1])),
            frontier_cells=len(f.cells), frontier_centroid=Pose2D(x=float(f.centroid[0]), y=float(f.centroid[1])),
            path=None if path is None else _path_message(pipe, path)))

    def plan(self, x: float, y: float) -> bytes:
        from maps.planning import PlanError
        from proto import wire
        from proto.models import Path2D, Pose2D

        pipe = self._turntable()
        try:
            path = pipe.plan_to((x, y))
        except PlanError as exc:
            return wire.encode(Path2D(robot=pipe.name, stamp=pipe._grid_stamp, success=False, reason=str(exc)[:2000],
                                      goal=Pose2D(x=x, y=y)))
        return wire.encode(_path_message(pipe, path))

    def _report(self) -> dict:
        """Status extras: loop precision (refreshed when the loops change, or every 200 scans:
        it re-reads the whole estimate) or, when localizing, the fix."""
        pipe = self.pipeline
        if hasattr(pipe, "localized"):
            return {"mode": "localization", "localized": bool(pipe.localized),
                    "relocalizations": int(pipe.relocalizations)}
        report = getattr(pipe, "loop_report", None)
        if report is None:
            return {}
        key = (pipe.loops_accepted, pipe.scans_processed // 200)
        if getattr(self, "_report_key", None) != key:
            self._report_key = key
            r = report()
            self._last_report = {"loops_pending": int(r.get("pending", 0)), "loop_precision": r.get("precision"),
                                 "loops_violated": int(r.get("violated", 0))}
        return self._last_report

    def trajectory(self):
        stamps, poses = self.pipeline.trajectory()
        return np.asarray(stamps, float), np.asarray(poses, float).reshape(-1, 3)

    def summary(self) -> dict:
        """Counters of a pipeline that may have been restored from its store."""
        pipe = self.pipeline
        last = pipe._last_scan_stamp
        return {"scans_processed": pipe.scans_processed, "keyframes": len(pipe.graph),
                "loops_accepted": pipe.loops_accepted, "loops_rejected": pipe.loops_rejected,
                "last_scan_stamp": float(last) if np.isfinite(last) else None}

    def map_bytes(self) -> bytes:
        """The robot's map as a zenloc map file (what ``zenloc map save`` writes)."""
        import tempfile
        from pathlib import Path

        from pipelines.durable import snapshot
        from service.store import SQLiteStore

        pipe = self.pipeline
        if not isinstance(pipe, RobotPipeline):
            if hasattr(pipe, "add_sweep"):
                raise BadInput(f"robot {pipe.name!r} maps with a spinning laser: map files hold 2D laser maps "
                               "only, for now")
            raise BadInput(f"robot {pipe.name!r} localizes on a saved map: it makes no map of its own")
        if not len(pipe.graph):
            raise NotReady(f"robot {pipe.name!r} has no keyframes yet")
        with tempfile.TemporaryDirectory(prefix="zenloc-map-") as d:
            path = Path(d) / "map.zlmap"
            with SQLiteStore(path, pipe.name) as store:
                store.write_map(snapshot(pipe))
            return path.read_bytes()

    def relocalize(self, hint, sigma_xy: float, sigma_theta: float) -> dict:
        pipe = self.pipeline
        if not hasattr(pipe, "relocalize"):
            raise BadInput(f"robot {pipe.name!r} is mapping, not localizing on a saved map "
                           "(serve --map FILE): there is no saved map to search")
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
        store = getattr(self.pipeline, "store", None)
        if store is not None:
            store.close()


def _path_message(pipe, path):
    from proto.models import Path2D, Pose2D

    pts = np.asarray(path.xy, float).reshape(-1, 2)
    return Path2D(robot=pipe.name, stamp=pipe._grid_stamp, success=True, reason="ok",
                  start=Pose2D(x=float(pts[0, 0]), y=float(pts[0, 1])) if len(pts) else None,
                  goal=Pose2D(x=float(pts[-1, 0]), y=float(pts[-1, 1])) if len(pts) else None,
                  points=pts, length=float(path.length))


class WorkerFailed(ZenlocError):
    """The pipeline raised something that is not a ZenlocError (a bug), or its process died."""

    code = "internal"


_ERROR_TYPES = {cls.__name__: cls for cls in (BadInput, TimeBackwards, UnknownRobot, Backpressure, NotReady,
                                              ServiceUnavailable, ZenlocError)}


def worker_main(conn, name: str, factory: Callable[[str], RobotPipeline]) -> None:
    """Serve (op, args) requests on ``conn`` with a LocalBackend until "close" or EOF."""
    try:
        backend = LocalBackend(factory(name))
    except Exception as exc:
        logging.getLogger("zenloc.worker").exception("robot %s: cannot create its pipeline", name)
        conn.send(("err", ("WorkerFailed", "internal", f"cannot create pipeline: {type(exc).__name__}: {exc}")))
        return
    conn.send(("ok", None))
    while True:
        try:
            op, args = conn.recv()
        except (EOFError, OSError):
            return
        if op == "close":
            backend.close()
            return
        try:
            reply = ("ok", getattr(backend, op)(*args))
        except ZenlocError as exc:
            reply = ("err", (type(exc).__name__, exc.code, str(exc)))
        except Exception as exc:
            logging.getLogger("zenloc.worker").exception("robot %s: %s failed", name, op)
            reply = ("err", ("WorkerFailed", "internal", f"{type(exc).__name__}: {exc}"))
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
    conn = Connection(int(sys.argv[1]))
    try:
        name, factory = conn.recv()
    except (EOFError, OSError):
        return
    worker_main(conn, name, factory)


class ProcessBackend:
    """LocalBackend's operations, run by a child Python process over a socket pair.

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

    def assign(self, name: str, factory: Callable[[str], RobotPipeline]) -> "ProcessBackend":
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
        cls_name, code, message = value
        exc = _ERROR_TYPES.get(cls_name, WorkerFailed)(message)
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

    def odometry(self, *args):
        return self._call("odometry", *args)

    def scan(self, *args):
        return self._call("scan", *args)

    def sweep(self, *args):
        return self._call("sweep", *args)

    def frame(self, *args):
        return self._call("frame", *args)

    def map_reply(self, *args):
        return self._call("map_reply", *args)

    def explore(self):
        return self._call("explore")

    def plan(self, *args):
        return self._call("plan", *args)

    def trajectory(self):
        return self._call("trajectory")

    def summary(self):
        return self._call("summary")

    def map_bytes(self):
        return self._call("map_bytes")

    def relocalize(self, *args):
        return self._call("relocalize", *args)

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
