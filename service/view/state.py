"""What the view knows of each robot, and what each consumer (a page, the Foxglove bridge, the
recorder) has not seen yet.

Updates come from zenoh's threads (source.py) and only overwrite: a robot's pose is its newest
one, whatever came in between, so a consumer taking ``changes`` once per frame gets at most
one pose per robot per frame, however fast the robots publish (coalescing). A pose arrives as
its bytes (``offer_pose``: a few microseconds on zenoh's thread) and is decoded only when a
consumer takes it, once, whichever consumer comes first: a robot publishing at 50 Hz costs
the view one decode per frame, not 50 a second. No zenoh here.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from proto import wire
from proto.errors import ProtoError, ZenlocError
from proto.models import PoseEstimate2D, RobotStatus, Transform2D

__all__ = ["PoseSample", "MapLayer", "RobotState", "Changes", "Cursor", "ViewState", "ellipse95"]

#: chi-square quantile of 2 degrees of freedom at 95 %: the ellipse's squared Mahalanobis radius
CHI2_95_2D = 5.991464547107979


def ellipse95(cov_xy) -> tuple[float, float, float]:
    """(semi-major m, semi-minor m, angle rad) of the 95 % ellipse of a 2x2 position covariance."""
    c = np.asarray(cov_xy, float).reshape(2, 2)
    c = 0.5 * (c + c.T)
    w, v = np.linalg.eigh(c)
    w = np.maximum(w, 0.0)
    return (float(math.sqrt(CHI2_95_2D * w[1])), float(math.sqrt(CHI2_95_2D * w[0])),
            float(math.atan2(v[1, 1], v[0, 1])))


@dataclass(frozen=True)
class PoseSample:
    stamp: float
    x: float
    y: float
    theta: float
    covariance: tuple            # 9 floats, row-major [x, y, theta]
    frame_id: str
    source: str
    received: float              # time.time() when it arrived here

    @classmethod
    def of(cls, est: PoseEstimate2D, received: float) -> "PoseSample":
        return cls(est.stamp, est.x, est.y, est.theta, tuple(np.asarray(est.covariance, float).ravel().tolist()),
                   est.frame_id, est.source, received)


@dataclass(frozen=True)
class MapLayer:
    """A robot's map as the view shows it. ``png``: the picture for the page (north up, one
    pixel per cell); ``cells``: (H, W) values, row 0 at ``origin`` (y up), for Foxglove's Grid
    (occupancy: -1 unknown, 0 free, 100 occupied; traversability: proto's GRID_CODES); a 3D
    robot's ``points`` (N, 3) float32 besides its top-down picture."""

    robot: str
    revision: int
    kind: str                    # "occupancy", "traversability", "cloud"
    origin: tuple[float, float]
    resolution: float
    width: int
    height: int
    png: bytes
    cells: np.ndarray
    points: Optional[np.ndarray] = None


@dataclass
class RobotState:
    name: str
    pose: Optional[PoseSample] = None
    tf: Optional[Transform2D] = None
    trail: deque = field(default_factory=deque)
    map: Optional[MapLayer] = None
    loops: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    status: Optional[RobotStatus] = None
    kind: str = "laser2d"
    revision: int = -1           # the newest MapRevision announced (0: it has a map, revision unknown)
    fetched: int = -1            # the revision of the map we hold (-1: none asked for yet)
    scans_per_s: Optional[float] = None
    pose_query_ms: Optional[float] = None
    map_query_ms: Optional[float] = None   # how long its last map took to come (made on its worker)
    # the global sequence number of each part's last change
    pose_seq: int = 0
    tf_seq: int = 0
    map_seq: int = 0
    loops_seq: int = 0
    status_seq: int = 0
    poses_seen: int = 0          # pose messages received (coalesced ones included)
    raw: Optional[bytes] = None  # the newest pose's bytes, not decoded yet
    raw_at: float = 0.0


@dataclass
class Changes:
    """What changed since a consumer's last look (each robot at most once per part)."""

    poses: list[tuple[str, PoseSample]] = field(default_factory=list)
    tfs: list[tuple[str, Transform2D]] = field(default_factory=list)
    maps: list[MapLayer] = field(default_factory=list)
    loops: list[tuple[str, np.ndarray]] = field(default_factory=list)
    status: list[RobotState] = field(default_factory=list)

    def __bool__(self) -> bool:
        return bool(self.poses or self.tfs or self.maps or self.loops or self.status)


@dataclass
class Cursor:
    """One consumer's place: the global sequence number it has seen up to."""

    seen: int = 0


class ViewState:
    """Every robot the view follows; thread-safe, each call short."""

    def __init__(self, trail: int = 2000, trail_step: float = 0.02, max_robots: int = 1024):
        self.trail = trail
        self.trail_step = trail_step
        self.max_robots = max_robots
        self.lock = threading.Lock()
        self.robots: dict[str, RobotState] = {}
        self.seq = 0
        self.bad_messages = 0    # what arrived and could not be decoded (counted, ignored)
        self.bad_by_kind: dict[str, int] = {}
        self.unanswered = 0      # queries zenoh ended without an answer (timeouts)
        self.refused_robots = 0  # beyond max_robots
        self.service_version: Optional[str] = None
        self.connected = False
        self._scans: dict[str, tuple[float, int]] = {}

    def _robot(self, name: str) -> Optional[RobotState]:
        r = self.robots.get(name)
        if r is None:
            if len(self.robots) >= self.max_robots:
                self.refused_robots += 1
                return None
            r = self.robots[name] = RobotState(name, trail=deque(maxlen=self.trail or None))
        return r

    def _next(self) -> int:
        self.seq += 1
        return self.seq

    # -- updates (source.py) ------------------------------------------------------------------
    def offer_pose(self, name: str, data: bytes, received: float) -> None:
        """A pose as it came (decoded later, once, by ``_settle``)."""
        with self.lock:
            r = self._robot(name)
            if r is None:
                return
            r.raw, r.raw_at = data, received
            r.poses_seen += 1
            r.pose_seq = self._next()

    def _settle(self) -> None:
        """Decode the poses offered since the last look (outside the lock: zenoh's threads never
        wait for a decode)."""
        with self.lock:
            pending = [(r.name, r.raw, r.raw_at) for r in self.robots.values() if r.raw is not None]
            for r in self.robots.values():
                r.raw = None
        for name, data, at in pending:
            try:
                est = wire.decode(data, expected=PoseEstimate2D)
            except (ProtoError, ZenlocError):
                self.note_bad("pose")
                continue
            self.set_pose(name, est, at, count=False)

    def set_pose(self, name: str, est: PoseEstimate2D, received: Optional[float] = None, count: bool = True) -> None:
        sample = PoseSample.of(est, time.time() if received is None else received)
        with self.lock:
            r = self._robot(name)
            if r is None:
                return
            if r.pose is not None and est.stamp < r.pose.stamp:
                return  # an older one overtaken on the way: keep the newest
            if r.pose is not None and r.pose.frame_id != est.frame_id:
                r.trail.clear()  # odom -> map: the earlier points were in another frame
            r.pose = sample
            r.poses_seen += count
            if self.trail:
                last = r.trail[-1] if r.trail else None
                if last is None or math.hypot(est.x - last[0], est.y - last[1]) >= self.trail_step:
                    r.trail.append((est.x, est.y))
            r.pose_seq = self._next()

    def set_tf(self, name: str, tf: Transform2D) -> None:
        with self.lock:
            r = self._robot(name)
            if r is not None:
                r.tf = tf
                r.tf_seq = self._next()

    def announce(self, name: str, revision: int, kind: Optional[str]) -> None:
        """A MapRevision: the robot's map changed (the source fetches it when it may); revision 0
        and kind None: it has a map, of a revision not known yet."""
        with self.lock:
            r = self._robot(name)
            if r is not None:
                r.revision = max(r.revision, revision)
                if kind is not None:
                    r.kind = kind

    def set_map(self, layer: MapLayer) -> None:
        with self.lock:
            r = self._robot(layer.robot)
            if r is not None:
                r.map = layer
                r.map_seq = self._next()

    def set_loops(self, name: str, segments: np.ndarray) -> None:
        with self.lock:
            r = self._robot(name)
            if r is not None:
                r.loops = np.asarray(segments, float).reshape(-1, 4)
                r.loops_seq = self._next()

    def mark_fetched(self, name: str, revision: int) -> None:
        with self.lock:
            r = self.robots.get(name)
            if r is not None:
                r.fetched = max(r.fetched, revision)

    def set_status(self, statuses: list[RobotStatus], now: Optional[float] = None,
                   version: Optional[str] = None) -> None:
        now = time.monotonic() if now is None else now
        with self.lock:
            if version is not None:
                self.service_version = version
            for st in statuses:
                r = self._robot(st.name)
                if r is None:
                    continue
                prev = self._scans.get(st.name)
                if prev is not None and now > prev[0]:
                    r.scans_per_s = max(0.0, (st.scans_processed - prev[1]) / (now - prev[0]))
                self._scans[st.name] = (now, st.scans_processed)
                r.status = st
                r.status_seq = self._next()

    def set_pose_latency(self, name: str, ms: float) -> None:
        with self.lock:
            r = self.robots.get(name)
            if r is not None:
                r.pose_query_ms = ms
                r.status_seq = self._next()

    def set_map_latency(self, name: str, ms: float) -> None:
        with self.lock:
            r = self.robots.get(name)
            if r is not None:
                r.map_query_ms = ms
                r.status_seq = self._next()

    def note_bad(self, what: str) -> None:
        """Something arrived that could not be read (counted by what it was, ignored)."""
        with self.lock:
            self.bad_messages += 1
            self.bad_by_kind[what[:32]] = self.bad_by_kind.get(what[:32], 0) + 1

    def note_unanswered(self) -> None:
        with self.lock:
            self.unanswered += 1

    # -- reading (consumers) ------------------------------------------------------------------
    def wanted_maps(self, now: float, next_fetch: dict[str, float], min_interval: float = 0.0
                    ) -> list[tuple[str, int, str]]:
        """(robot, revision, kind) of maps newer than the one held whose robot may be asked
        again (``next_fetch[robot]`` passed, plus ``min_interval``), the longest waiting first."""
        with self.lock:
            out = [(r.name, r.revision, r.kind) for r in self.robots.values()
                   if r.revision > r.fetched and now >= next_fetch.get(r.name, -math.inf) + min_interval]
        return sorted(out, key=lambda w: next_fetch.get(w[0], -math.inf))

    def settle(self) -> None:
        """Decode what was offered (the view's frame clock calls it once per frame)."""
        self._settle()

    def changes(self, cursor: Cursor, settle: bool = True) -> Changes:
        """What changed since ``cursor`` last looked; moves the cursor. ``settle=False``: only
        what the frame clock decoded (a page's loop: one decode per robot per frame, whoever reads)."""
        out = Changes()
        if settle:
            self._settle()
        with self.lock:
            seen = cursor.seen
            if self.seq == seen:
                return out
            for r in self.robots.values():
                if r.pose_seq > seen and r.pose is not None:
                    out.poses.append((r.name, r.pose))
                if r.tf_seq > seen and r.tf is not None:
                    out.tfs.append((r.name, r.tf))
                if r.map_seq > seen and r.map is not None:
                    out.maps.append(r.map)
                if r.loops_seq > seen:
                    out.loops.append((r.name, r.loops))
                if r.status_seq > seen:
                    out.status.append(r)
            cursor.seen = self.seq
        return out

    def trail_of(self, name: str) -> list[tuple[float, float]]:
        with self.lock:
            r = self.robots.get(name)
            return list(r.trail) if r is not None else []

    def names(self) -> list[str]:
        with self.lock:
            return sorted(self.robots)
