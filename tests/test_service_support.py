"""Helpers for the service tests (no tests here): a service + client pair on loopback,
collectors for what the service publishes, synthetic messages and malformed frames."""

from __future__ import annotations

import contextlib
import json
import math
import re
import struct
import threading
import time
from typing import Callable

import numpy as np
import pytest
import zenoh

from proto import keys, wire
from proto.errors import ProtoError
from proto.models import ErrorReply, LaserScan2D, Odometry2D, Pose2D
from pipelines.mapping2d import LaserMapping
from client.robot import wait_for_service
from service.server import ZenlocService
from client.session import loopback_pair, open_session

BLOCK = zenoh.CongestionControl.BLOCK
T0 = 1_000_000.0  # a plausible UNIX-ish stamp


# --------------------------------------------------------------------------- messages


def room_ranges(n: int = 360, half=(4.0, 3.0), at=(0.0, 0.0)) -> tuple[np.ndarray, float, float]:
    """Ranges from ``at`` inside an axis-aligned rectangular room; (ranges, angle_min, increment)."""
    inc = 2 * math.pi / n
    a = -math.pi + inc * np.arange(n)
    c, s = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (half[0] - at[0]) / c, np.where(c < 0, (-half[0] - at[0]) / c, np.inf))
        ty = np.where(s > 0, (half[1] - at[1]) / s, np.where(s < 0, (-half[1] - at[1]) / s, np.inf))
    return np.minimum(tx, ty).astype(np.float32), -math.pi, inc


def odom(i: int, x: float = 0.0, dt: float = 0.1) -> Odometry2D:
    return Odometry2D(stamp=T0 + i * dt, x=x, y=0.0, theta=0.0)


def scan(i: int, seq: int | None = None, dt: float = 0.1, x: float = 0.0, with_odom: bool = True) -> LaserScan2D:
    """A scan in the room; ``with_odom=False`` leaves the odometry lookup to the service."""
    ranges, amin, inc = room_ranges(at=(x, 0.0))
    return LaserScan2D(stamp=T0 + i * dt, seq=i if seq is None else seq, angle_min=amin, angle_increment=inc,
                       range_min=0.05, range_max=30.0, ranges=ranges, odom=Pose2D(x=x) if with_odom else None)


# --------------------------------------------------------------------------- frames


_PREFIX = struct.Struct("<2sBBI")


def _align8(n: int) -> int:
    return -(-n // 8) * 8


def split_frame(data: bytes) -> tuple[bytes, int, int, dict, bytes]:
    magic, version, type_id, hlen = _PREFIX.unpack_from(data)
    head_end = _PREFIX.size + hlen
    header = json.loads(data[_PREFIX.size:head_end])
    arrays = data[_align8(head_end):] if _align8(head_end) < len(data) else b""
    return magic, version, type_id, header, arrays


def raw(token: str) -> str:
    """A header value written verbatim into the JSON text (e.g. ``raw("1e400")``)."""
    return f"@@raw:{token}@@"


def reframe(data: bytes, mutate: Callable[[dict], None], *, allow_nan: bool = False) -> bytes:
    """Re-pack a valid encoding after ``mutate(header)`` (arrays untouched)."""
    magic, version, type_id, header, arrays = split_frame(data)
    mutate(header)
    text = json.dumps(header, separators=(",", ":"), allow_nan=allow_nan)
    head = re.sub(r'"@@raw:([^@]*)@@"', r"\1", text).encode()
    out = _PREFIX.pack(magic, version, type_id, len(head)) + head
    if arrays or '"$nd"' in head.decode():
        out += bytes(_align8(len(out)) - len(out)) + arrays
    return out


# --------------------------------------------------------------------------- collecting


class Collector:
    """Everything published on ``key`` (decoded when possible), with waits."""

    def __init__(self, session: zenoh.Session, key: str, expected=None):
        self.expected = expected
        self.items: list = []
        self.keys: list[str] = []
        self.cond = threading.Condition()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        try:
            item = wire.decode(data, expected=self.expected)
        except ProtoError:
            item = data
        with self.cond:
            self.items.append(item)
            self.keys.append(str(sample.key_expr))
            self.cond.notify_all()

    def wait_for(self, pred: Callable[[list], bool], timeout: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout
        with self.cond:
            while not pred(self.items):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self.cond.wait(remaining)
            return True

    def wait_count(self, n: int, timeout: float = 5.0) -> list:
        assert self.wait_for(lambda items: len(items) >= n, timeout), \
            f"got {len(self.items)} of {n} messages: {self.items[:5]}"
        return list(self.items)

    def snapshot(self) -> list:
        with self.cond:
            return list(self.items)

    def close(self) -> None:
        self.sub.undeclare()


class Harness:
    """A service and a client session on loopback; everything is closed by the fixture."""

    def __init__(self, stack: contextlib.ExitStack, **service_kwargs):
        self.stack = stack
        service_settings, client_settings = loopback_pair()
        service_kwargs.setdefault("workers", "thread")
        self.service: ZenlocService = stack.enter_context(ZenlocService(service_settings, **service_kwargs))
        self.client: zenoh.Session = stack.enter_context(open_session(client_settings))
        wait_for_service(self.client, 10.0)

    def collect(self, key: str, expected=None) -> Collector:
        c = Collector(self.client, key, expected)
        self.stack.callback(c.close)
        return c

    def errors(self, robot: str) -> Collector:
        return self.collect(keys.errors(robot), ErrorReply)

    def put(self, key: str, payload) -> None:
        self.client.put(key, payload, congestion_control=BLOCK)

    def send(self, robot: str, msg) -> None:
        key = keys.odom(robot) if isinstance(msg, Odometry2D) else keys.scan(robot, "laser")
        self.put(key, wire.encode(msg))

    def get(self, selector: str, timeout: float = 5.0) -> list:
        """[(ok: bool, decoded reply)] for every reply."""
        out = []
        for reply in self.client.get(selector, timeout=timeout):
            if reply.ok is not None:
                out.append((True, wire.decode(reply.ok.payload.to_bytes())))
            else:
                out.append((False, wire.decode(reply.err.payload.to_bytes(), expected=ErrorReply)))
        return out

    def get_one(self, selector: str, timeout: float = 5.0):
        replies = self.get(selector, timeout)
        assert len(replies) == 1, replies
        return replies[0]

    def idle(self, timeout: float = 10.0, **received: int) -> None:
        """Until each robot=n has received n messages (valid or not) and every worker is idle."""
        def arrived() -> bool:
            for robot, n in received.items():
                if robot not in self.service.robots:
                    return False
                st = self.service.robot_status(robot)
                if st.odom_received + st.scans_received < n:
                    return False
            return True

        assert wait_until(arrived, timeout), f"messages did not arrive: {received}"
        assert self.service.wait_idle(timeout), "service did not go idle"

    def assert_serves(self, robot: str = "good", i: int = 0) -> None:
        """A valid robot still gets its pose published after whatever happened before."""
        poses = self.collect(keys.pose(robot))
        before = len(poses.snapshot())
        self.send(robot, Odometry2D(stamp=T0 + 1000.0 + i, x=float(i), y=0.0, theta=0.0))
        poses.wait_count(before + 1)


@pytest.fixture
def harness():
    stacks: list[contextlib.ExitStack] = []

    def make(**service_kwargs) -> Harness:
        stack = contextlib.ExitStack()
        stacks.append(stack)
        return Harness(stack, **service_kwargs)

    yield make
    for stack in reversed(stacks):
        stack.close()


# --------------------------------------------------------------------------- pipelines


class SlowPipeline(LaserMapping):
    """A real pipeline that takes ``delay`` s per message (module level: picklable)."""

    delay = 0.05

    def add_odometry(self, stamp, pose):
        time.sleep(self.delay)
        return super().add_odometry(stamp, pose)

    def add_scan(self, stamp, points, odom_pose=None):
        time.sleep(self.delay)
        return super().add_scan(stamp, points, odom_pose)


def slow_for_some(name: str) -> LaserMapping:
    """Robots named slow* get a SlowPipeline, the others a normal one."""
    return SlowPipeline(name) if name.startswith("slow") else LaserMapping(name)


class CrashingPipeline(LaserMapping):
    """Raises a non-ZenlocError on every scan (a bug in the pipeline)."""

    def add_scan(self, stamp, points, odom_pose=None):
        raise RuntimeError("boom")


def crashing(name: str) -> LaserMapping:
    return CrashingPipeline(name)


#: calls seen by RecordingPipeline, per robot (thread workers only: same process)
RECORDED: dict[str, list[tuple[str, float]]] = {}


class RecordingPipeline(LaserMapping):
    """Records the order in which odometry and scans reach the pipeline."""

    def add_odometry(self, stamp, pose):
        RECORDED.setdefault(self.name, []).append(("odom", stamp))
        return super().add_odometry(stamp, pose)

    def add_scan(self, stamp, points, odom_pose=None):
        RECORDED.setdefault(self.name, []).append(("scan", stamp))
        return super().add_scan(stamp, points, odom_pose)


def wait_until(pred: Callable[[], bool], timeout: float = 5.0, period: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(period)
    return pred()


def status_of(h: Harness, robot: str):
    ok, st = h.get_one(keys.robot_status(robot))
    assert ok, st
    return st
