"""A simulated Project 88 robot exploring a rendered flat through the service's queries only.

The seed's loop (its figure 8), with zenloc doing the thinking:

    scan (one turn of the turntable: stripes rendered at the true pose, odometry published)
    ─► zenloc/<robot>/explore ─► done? stop : follow the path it returns ─► scan again

Motion: the robot turns towards each waypoint and drives to it by dead reckoning on its
estimated pose (zenloc/<robot>/pose); the wheels slip (the true motion differs from the
commanded one by the seed's 0.5 % linear and 0.7 % rotational drift plus a little noise),
and odometry reports the commanded motion: the service has to correct it from the scans.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from proto.se2 import compose, wrap
from proto import keys, wire
from proto.models import ExploreTarget, Odometry2D, PoseEstimate2D, ScanAck, Trajectory2D, TraversabilityMap
from client.robot import query_one, wait_for_service
from tests.render_tri import Camera, Scene, render_stripes, turntable_frame


@dataclass(frozen=True)
class Wheels:
    linear_drift: float = 0.005       # the seed's measured 0.5 % (odometry under-reads distance)
    rotational_drift: float = 0.007   # and 0.7 % of rotation
    noise: float = 0.001              # m per step, random (a stepper drive: little beyond the drift)
    turn_noise: float = 0.0005        # rad per step, random
    step: float = 0.05                # m (or rad / 4) of motion per odometry message


@dataclass
class ExploreRun:
    scans: int
    done: bool
    true_poses: list = field(default_factory=list)      # at each scan
    estimated: list = field(default_factory=list)       # the service's pose at each scan
    graph: list = field(default_factory=list)           # the graph's pose of each scan
    driven: float = 0.0
    min_clearance: float = math.inf
    closest_at: np.ndarray | None = None              # true pose where it came closest to an obstacle
    grid: TraversabilityMap | None = None
    seconds: float = 0.0
    targets: list = field(default_factory=list)

    def pose_errors(self, graph: bool = False) -> np.ndarray:
        """Position error of the published pose (or the graph's) at each scan."""
        t, e = np.array(self.true_poses), np.array(self.graph if graph else self.estimated)
        return np.hypot(*(t[:, :2] - e[:, :2]).T)


class SimRobot:
    def __init__(self, session: zenoh.Session, name: str, scene: Scene, start, *, camera: Camera = Camera(),
                 steps: int = 180, wheels: Wheels = Wheels(), seed: int = 0, timeout: float = 30.0):
        self.session, self.name, self.scene, self.camera = session, name, scene, camera
        self.steps, self.wheels, self.timeout = steps, wheels, timeout
        self.rng = np.random.default_rng(seed)
        self.truth = np.asarray(start, float).copy()
        self.odom = self.truth.copy()           # odometry frame = map frame at the start
        self.t = 1000.0
        self.seq = 0
        self.scan_id = 0
        self.driven = 0.0
        self.min_clearance = math.inf
        self.closest_at = self.truth.copy()
        self._acks: dict[int, ScanAck] = {}
        self._cond = threading.Condition()

    # -- transport --------------------------------------------------------------------------
    def __enter__(self) -> "SimRobot":
        block = zenoh.CongestionControl.BLOCK
        self._sub = self.session.declare_subscriber(keys.ack(self.name), self._on_ack)
        self._odom_pub = self.session.declare_publisher(keys.odom(self.name), congestion_control=block)
        self._scan_pub = self.session.declare_publisher(keys.scan(self.name, "turntable"), congestion_control=block)
        wait_for_service(self.session, self.timeout, (self._odom_pub, self._scan_pub))
        return self

    def __exit__(self, *exc) -> None:
        for x in (self._sub, self._odom_pub, self._scan_pub):
            x.undeclare()

    def _on_ack(self, sample: zenoh.Sample) -> None:
        ack = wire.decode(sample.payload.to_bytes(), ScanAck)
        with self._cond:
            self._acks[ack.seq] = ack
            self._cond.notify_all()

    def _publish_odom(self) -> None:
        self.t += 0.02
        self._odom_pub.put(wire.encode(Odometry2D(stamp=self.t, x=float(self.odom[0]), y=float(self.odom[1]),
                                                  theta=float(self.odom[2]))))

    # -- the robot ----------------------------------------------------------------------------
    def scan(self) -> None:
        """One turn of the turntable, frame by frame, each acknowledged before the next."""
        for k in range(self.steps):
            theta = 2 * math.pi * k / self.steps
            stripes, _ = render_stripes(self.scene, self.truth, theta, self.camera, jitter=0.1,
                                        seed=int(self.rng.integers(1 << 31)))
            self._publish_odom()
            self.t += 0.02
            frame = turntable_frame(stripes, theta, self.camera, stamp=self.t, seq=self.seq,
                                    scan_id=self.scan_id, step=k, steps=self.steps)
            self._scan_pub.put(wire.encode(frame))
            self._wait_ack(self.seq)
            self.seq += 1
        self.scan_id += 1

    def _wait_ack(self, seq: int) -> ScanAck:
        deadline = time.monotonic() + self.timeout
        with self._cond:
            while seq not in self._acks:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no ack for frame {seq}")
                self._cond.wait(left)
            ack = self._acks.pop(seq)
        if not ack.accepted:
            raise RuntimeError(f"frame {seq} refused")
        return ack

    def estimate(self) -> np.ndarray:
        p = query_one(self.session, keys.pose(self.name), PoseEstimate2D, self.timeout)
        return np.array([p.x, p.y, p.theta])

    def move(self, d: float, turn: float) -> None:
        """Command a turn in place then a straight drive; odometry reports the command, the
        true motion slips."""
        w = self.wheels
        for kind, amount in (("turn", turn), ("drive", d)):
            n = max(1, int(math.ceil(abs(amount) / (w.step if kind == "drive" else w.step * 4))))
            for _ in range(n):
                a = amount / n
                cmd = np.array([a, 0.0, 0.0]) if kind == "drive" else np.array([0.0, 0.0, a])
                slip = (np.array([1 + w.linear_drift, 1, 1 + w.rotational_drift]) * cmd
                        + self.rng.normal(0, 1, 3) * (abs(a) > 0) * [w.noise, 0.5 * w.noise, w.turn_noise])
                self.truth = compose(self.truth, slip)
                self.odom = compose(self.odom, cmd)
                self.driven += abs(a) if kind == "drive" else 0.0
                c = float(self.scene.clearance(self.truth[None, :2])[0])
                if c < self.min_clearance:
                    self.min_clearance, self.closest_at = c, self.truth.copy()
                self._publish_odom()

    def follow(self, points: np.ndarray, max_leg: float = math.inf) -> None:
        """Drive along the waypoints (map frame) from the service's estimate of where it is,
        at most ``max_leg`` metres: dead reckoning drifts with distance, so a long way is
        done in hops with a scan (and a fresh plan) between them."""
        pts = np.asarray(points, float)
        if len(pts) > 1 and math.isfinite(max_leg):
            run = np.r_[0.0, np.cumsum(np.hypot(*np.diff(pts, axis=0).T))]
            pts = pts[: max(2, int(np.searchsorted(run, max_leg, side="right")))]
        # the grid path has a waypoint per cell: keep the corners
        keep = [0] + [i for i in range(1, len(pts) - 1)
                      if np.linalg.norm(np.diff(pts[i - 1:i + 2], 2, axis=0)) > 1e-6] + [len(pts) - 1]
        est = self.estimate()
        for p in pts[keep][1:]:
            dx, dy = p - est[:2]
            d = math.hypot(dx, dy)
            if d < 1e-3:
                continue
            turn = wrap(math.atan2(dy, dx) - est[2])
            self.move(d, float(turn))
            # dead reckoning between scans: the commanded motion is what the robot believes
            est = compose(est, [0.0, 0.0, turn])
            est = compose(est, [d, 0.0, 0.0])


def explore(session: zenoh.Session, name: str, scene: Scene, start, *, max_scans: int = 20, max_leg: float = 1.5,
            **kw) -> ExploreRun:
    t0 = time.perf_counter()
    with SimRobot(session, name, scene, start, **kw) as robot:
        run = ExploreRun(scans=0, done=False)
        while run.scans < max_scans:
            robot.scan()
            run.scans += 1
            run.true_poses.append(robot.truth.copy())
            run.estimated.append(robot.estimate())
            traj = query_one(session, keys.trajectory(name), Trajectory2D, robot.timeout)
            run.graph.append(np.asarray(traj.poses)[-1].copy())
            target = query_one(session, keys.explore(name), ExploreTarget, robot.timeout)
            if target.done:
                run.done = True
                break
            run.targets.append((target.target.x, target.target.y))
            if target.path is None or not target.path.success:
                break            # a frontier it cannot reach: nothing more to do
            robot.follow(target.path.points, max_leg)
        run.driven, run.min_clearance, run.closest_at = robot.driven, robot.min_clearance, robot.closest_at
        run.grid = query_one(session, keys.map(name) + "?format=grid", TraversabilityMap, robot.timeout)
    run.seconds = time.perf_counter() - t0
    return run


def coverage(scene: Scene, grid: TraversabilityMap, start, radius: float = 0.15) -> dict:
    """Share of the truly free floor reachable from the start that the grid's safe floor
    connected to the start covers, and those safe cells that are not truly free (unsafe)."""
    from scipy import ndimage

    from proto.models import GRID_CODES

    cells = np.asarray(grid.cells)
    h, w = cells.shape
    safe = (cells == GRID_CODES["reachable"]) | (cells == GRID_CODES["safe"])
    yy, xx = np.mgrid[0:h, 0:w]
    xy = np.column_stack([grid.origin_x + (xx.ravel() + 0.5) * grid.resolution,
                          grid.origin_y + (yy.ravel() + 0.5) * grid.resolution])
    free = scene.free(xy, radius).reshape(h, w)
    labels, _ = ndimage.label(free)
    s = np.floor((np.asarray(start[:2]) - [grid.origin_x, grid.origin_y]) / grid.resolution).astype(int)
    true_reach = labels == labels[s[1], s[0]] if free[s[1], s[0]] else free
    # what the map says a robot can reach from the start (the final position may be boxed in)
    mapped, _ = ndimage.label(safe)
    claimed = (mapped == mapped[s[1], s[0]]) & safe if safe[s[1], s[0]] else cells == GRID_CODES["reachable"]
    return {"coverage": float((claimed & true_reach).sum() / max(true_reach.sum(), 1)),
            # safe cells where the robot's disc would touch something (a collision if it went there)
            "unsafe_cells": int((claimed & ~scene.free(xy, radius).reshape(h, w)).sum()),
            "reachable_m2": float(claimed.sum() * grid.resolution ** 2),
            "free_m2": float(true_reach.sum() * grid.resolution ** 2)}
