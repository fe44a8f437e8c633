"""Malformed input for every key the zenloc service listens on (issue 7), and the harness
that sends it while a valid robot replays a real log.

    clean = run_replay(log, "intel")                        # the reference trajectory
    cases = generate(seed=0, ctx=Context.of(log, "intel", 600))
    fuzzed = run_replay(log, "intel", cases, 600)           # the same replay, under fire
    fuzzed.verdicts, fuzzed.trajectory, fuzzed.crashes ...

Every case is bad and says which ErrorReply code the service must answer with. Its key
names the valid robot (``valid``: the interesting case, it must not disturb that robot), a
robot the service does not know (``ghost``: answered on its errors key without creating it)
or no valid robot at all (``bad_name``: no errors key, so only counted in the status).
Stamps of well-formed messages follow the replay (``Context.live``), so a bad message that
slipped through would land among the valid robot's own and disturb it.
"""

from __future__ import annotations

import json
import math
import random
import threading
import time
from collections import Counter, defaultdict
from dataclasses import dataclass
from typing import Callable, Iterator, Optional

import numpy as np
import zenoh

from proto import keys, wire
from proto.models import (MAX_BEAMS, MAX_IMAGE_SIDE, MAX_STRIPE_ROWS, MAX_SWEEP_LINES, MAX_SWEEP_POINTS, ErrorReply,
                          LaserScan2D, LineLaserScanner, Odometry2D, Pose2D, Pose3D, PoseEstimate2D, RobotStatus,
                          ScanAck, ServiceStatus, SpinningSweep, Trajectory2D, TurntableFrame)
from formats.carmen import CarmenLog
from client.replay import ReplayResult
from client.robot import query_one, query_trajectory, wait_for_service
from service.replay import replay_carmen
from service.server import DEFAULT_MAX_INPUT_BYTES, ZenlocService
from client.session import loopback_pair, open_session
from tests.test_proto_samples import frame_kwargs, sweep_kwargs
from tests.test_service_badinput import _set  # a header field set by its dotted path
from tests.test_service_support import _PREFIX, raw, reframe, room_ranges, split_frame

#: seqs of fuzz scans start here, far above any log's, so an ack or error names its case
FUZZ_SEQ0 = 1_000_000_000
GHOSTS = tuple(f"ghost{i:02d}" for i in range(16))
# robot chunks zenoh carries but proto.names refuses (zenoh itself refuses '#', '?', '$x', 'a*')
BAD_NAMES = ("a b", "a.b", "\u00e9t\u00e9", "tab\there", "new\nline", "x" * 65, "100%", "a:b", "~", "a;b=c",
             "nul\x00", "*")
BAD_SENSORS = ("front laser", "s.1", "\u00fcber", "y" * 65, "a=b")
SCAN_TYPES = ("LaserScan2D", "SpinningSweep", "TurntableFrame")

# --------------------------------------------------------------------------- cases


@dataclass
class Case:
    id: int
    category: str
    target: str  # "valid", "ghost" or "bad_name": whose key it is
    key: str     # the put key, or the queried key
    code: str    # the ErrorReply code the service must answer
    label: str   # which key kind it exercises, for the report ("odom", "scan SpinningSweep", "pose?", ...)
    what: str    # the variant, for a reader of a failure
    payload: Optional[bytes] = None  # None: a query
    parameters: str = ""
    seq: Optional[int] = None      # a scan's seq: an ErrorReply or ack with it is this case's
    stamp: Optional[float] = None  # odometry's stamp: a pose published at it = the case was accepted

    @property
    def query(self) -> bool:
        return self.payload is None

    @property
    def answered(self) -> bool:
        """Whether an ErrorReply must come: a query always gets one; a put whose key names no
        valid robot has no errors key to be answered on (it is only counted)."""
        return self.query or self.target != "bad_name"

    @property
    def selector(self) -> str:
        return self.key + (f"?{self.parameters}" if self.parameters else "")


@dataclass(frozen=True)
class Context:
    robot: str     # the valid robot
    sensor: str    # its laser
    t0: float      # its stamps span [t0, t1]
    t1: float
    n: int         # cases in all: case i gets the live stamp i / n of the way through

    @classmethod
    def of(cls, log: CarmenLog, robot: str, n: int, sensor: str = "laser") -> "Context":
        stamps = [r.stamp for r in log.records]
        return cls(robot, sensor, min(stamps), max(stamps), n)

    def live(self, i: int) -> float:
        """Near where the replay is when case i goes out; on a half microsecond (no log stamp is)."""
        t = self.t0 + (self.t1 - self.t0) * min(1.0, i / max(self.n, 1))
        return round(t, 6) + 5e-7


def head(log: CarmenLog, seconds: float) -> CarmenLog:
    """The log's first ``seconds`` (the replay's segment)."""
    end = min(r.stamp for r in log.records) + seconds
    return CarmenLog(log.path, [r for r in log.records if r.stamp <= end], log.repaired_stamps, log.odom_from_laser)


COV = np.diag([0.01, 0.01, 0.002])


def odometry(stamp: float) -> Odometry2D:
    return Odometry2D(stamp=stamp, x=1.0, y=-0.5, theta=0.3, covariance=COV, vx=0.2, vy=0.0, omega=0.01)


def laser(stamp: float, seq: int, sensor: str = "laser") -> LaserScan2D:
    ranges, amin, inc = room_ranges(180)
    return LaserScan2D(stamp=stamp, seq=seq, frame_id=sensor, mount=Pose2D(x=0.1), angle_min=amin,
                       angle_increment=inc, range_min=0.05, range_max=30.0, ranges=ranges, odom=Pose2D(x=1.0))


def sweep(stamp: float, seq: int) -> SpinningSweep:
    kw = sweep_kwargs()
    return SpinningSweep(**{**kw, "stamp": stamp, "seq": seq, "line_stamps": kw["line_stamps"] - kw["stamp"] + stamp})


def frame(stamp: float, seq: int, image: bool = False) -> TurntableFrame:
    return TurntableFrame(**frame_kwargs(image=image, stamp=stamp, seq=seq))


def _scan_of(type_name: str, stamp: float, seq: int, rng: random.Random):
    if type_name == "LaserScan2D":
        return laser(stamp, seq)
    if type_name == "SpinningSweep":
        return sweep(stamp, seq)
    return frame(stamp, seq, image=rng.random() < 0.3)


def _fields(msg) -> dict:
    return {k: getattr(msg, k) for k in type(msg).model_fields}


def _construct(msg, **over) -> bytes:
    """``msg`` with fields replaced, unvalidated, encoded: what a buggy sender could put on the wire."""
    return wire.encode(type(msg).model_construct(**{**_fields(msg), **over}))


def _float_paths(node, prefix: str = "") -> list[str]:
    """Dotted paths of every float in a wire header (array descriptors skipped)."""
    out = []
    for k, v in node.items():
        if isinstance(v, dict) and "$nd" not in v:
            out += _float_paths(v, f"{prefix}{k}.")
        elif type(v) is float:
            out.append(prefix + k)
    return out


def _float_arrays(msg) -> list[str]:
    return [k for k, v in _fields(msg).items() if isinstance(v, np.ndarray) and v.dtype.kind == "f"]


def _poison(a: np.ndarray, value: float, rng: random.Random) -> np.ndarray:
    """``a`` with one element (or all) set to ``value``; a covariance stays symmetric."""
    mask = np.zeros(a.shape, bool)
    if rng.random() < 0.5:
        mask.reshape(-1)[rng.randrange(a.size)] = True
    else:
        mask[...] = True
    if a.shape == (3, 3):
        mask |= mask.T
    return np.where(mask, value, a).astype(a.dtype)


class _Generator:
    def __init__(self, seed: int, ctx: Context):
        self.rng = random.Random(seed)
        self.ctx = ctx

    # -- targets and keys ----------------------------------------------------------------------
    def target(self, p_valid: float = 0.55) -> str:
        return "valid" if self.rng.random() < p_valid else "ghost"

    def robot(self, target: str) -> str:
        return self.ctx.robot if target == "valid" else self.rng.choice(GHOSTS)

    def input_kind(self) -> str:
        """"odom" or one of SCAN_TYPES."""
        return self.rng.choice(("odom",) + SCAN_TYPES)

    def input_key(self, target: str, kind: str) -> str:
        robot = self.robot(target)
        if kind == "odom":
            return keys.odom(robot)
        return keys.scan(robot, self.ctx.sensor if target == "valid" else self.rng.choice(("laser", "spin", "cam")))

    def message(self, kind: str, i: int, stamp: Optional[float] = None):
        stamp = self.ctx.live(i) if stamp is None else stamp
        return odometry(stamp) if kind == "odom" else _scan_of(kind, stamp, FUZZ_SEQ0 + i, self.rng)

    def case(self, i: int, category: str, target: str, kind: str, payload: bytes, code: str, what: str, *,
             key: Optional[str] = None, msg=None) -> Case:
        """A put case; ``msg``: the message the payload was made from (its seq or stamp name the case's
        error reply, ack or published pose)."""
        label = "odom" if kind == "odom" else f"scan {kind}"
        return Case(i, category, target, key or self.input_key(target, kind), code, label, what, payload,
                    seq=getattr(msg, "seq", None) if kind != "odom" else None,
                    stamp=msg.stamp if kind == "odom" and msg is not None else None)

    # -- categories ------------------------------------------------------------------------------
    def random_bytes(self, i: int) -> Case:
        target, kind = self.target(), self.input_kind()
        n = self.rng.choice((0, 1, 7, 8, 9)) if self.rng.random() < 0.2 else self.rng.randrange(10, 4096)
        data = bytearray(self.rng.randbytes(n))
        if data[:2] == b"ZL":
            data[0] ^= 0xFF
        return self.case(i, "random_bytes", target, kind, bytes(data), "decode", f"{n} random bytes")

    def truncated(self, i: int) -> Case:
        target, kind = self.target(), self.input_kind()
        msg = self.message(kind, i)
        data = wire.encode(msg)
        cut = self.rng.randrange(len(data))
        return self.case(i, "truncated", target, kind, data[:cut], "decode", f"cut at {cut} of {len(data)} bytes",
                         msg=msg)

    def framing(self, i: int) -> Case:
        """Valid messages with a broken frame: version, type id, magic, lengths, padding, JSON."""
        target, kind = self.target(), self.input_kind()
        msg = self.message(kind, i)
        data = wire.encode(msg)
        magic, version, type_id, hlen = _PREFIX.unpack_from(data)
        body = data[_PREFIX.size:]
        choice = self.rng.randrange(9)
        if choice == 0:
            v = self.rng.choice([0, 2, 3, 127, 255])
            out, what = _PREFIX.pack(magic, v, type_id, hlen) + body, f"wire version {v}"
        elif choice == 1:
            t = self.rng.choice([t for t in range(256) if t not in wire._BY_ID])
            out, what = _PREFIX.pack(magic, version, t, hlen) + body, f"unknown type id {t}"
        elif choice == 2:
            out, what = self.rng.choice([b"LZ", b"zl", b"\0\0"]) + data[2:], "bad magic"
        elif choice == 3:
            h = self.rng.choice([hlen + 1 + self.rng.randrange(1 << 20), 2**32 - 1])
            out, what = _PREFIX.pack(magic, version, type_id, h) + body, f"header length {h} (beyond the end)"
        elif choice == 4:
            out, what = data + self.rng.randbytes(self.rng.randrange(1, 64)), "trailing garbage"
        elif choice == 5:
            out, what = self._bad_header(data), "header not a JSON object"
        elif choice == 6:
            head = data[_PREFIX.size:_PREFIX.size + hlen]
            dup = head[:-1] + b',"' + next(iter(json.loads(head))).encode() + b'":1}'
            out, what = _PREFIX.pack(magic, version, type_id, len(dup)) + dup + data[_PREFIX.size + hlen:], \
                "duplicate header key"
            if b'"$nd"' in dup:  # arrays follow: the header grew, so re-align them
                out = self._realign(dup, data, type_id)
        elif choice == 7:
            depth = self.rng.choice([10_000, 100_000])
            head = b'{"x":' + b"[" * depth + b"]" * depth + b"}"
            out, what = _PREFIX.pack(magic, version, type_id, len(head)) + head, f"header nested {depth} deep"
        else:
            head = b'{"seq":' + b"9" * self.rng.choice([5000, 50_000]) + b"}"
            out, what = _PREFIX.pack(magic, version, type_id, len(head)) + head, "a 5,000+ digit integer"
        return self.case(i, "framing", target, kind, out, "decode", what, msg=msg)

    def _bad_header(self, data: bytes) -> bytes:
        magic, version, type_id, _ = _PREFIX.unpack_from(data)
        head = self.rng.choice([b"[1,2,3]", b'"text"', b"null", b"\xff\xfe{}", b"{", b"{'a': 1}", b"", b"NaN"])
        return _PREFIX.pack(magic, version, type_id, len(head)) + head

    @staticmethod
    def _realign(head: bytes, data: bytes, type_id: int) -> bytes:
        _, _, _, _, arrays = split_frame(data)
        out = _PREFIX.pack(b"ZL", wire.WIRE_VERSION, type_id, len(head)) + head
        return out + bytes(-len(out) % 8) + arrays

    def nan_inf(self, i: int) -> Case:
        """NaN / inf in a float field of the header (JSON literal: decode; 1e400: validation) or an array."""
        target, kind = self.target(), self.input_kind()
        msg = self.message(kind, i)
        data = wire.encode(msg)
        arrays = _float_arrays(msg)
        if arrays and self.rng.random() < 0.4:
            name = self.rng.choice(arrays)
            value = self.rng.choice([math.nan, math.inf, -math.inf])
            out = _construct(msg, **{name: _poison(getattr(msg, name), value, self.rng)})
            return self.case(i, "nan_inf", target, kind, out, "validation", f"{value} in array {name}", msg=msg)
        path = self.rng.choice(_float_paths(split_frame(data)[3]))
        if self.rng.random() < 0.5:
            value = self.rng.choice([math.nan, math.inf, -math.inf])
            out = reframe(data, _set(path, value), allow_nan=True)
            return self.case(i, "nan_inf", target, kind, out, "decode", f"JSON {value} in {path}", msg=msg)
        token = self.rng.choice(["1e400", "-1e400", "1e309"])
        return self.case(i, "nan_inf", target, kind, reframe(data, _set(path, raw(token))), "validation",
                         f"{token} (overflows to inf) in {path}", msg=msg)

    def wrong_length(self, i: int) -> Case:
        target, kind = self.target(), self.input_kind()
        msg = self.message(kind, i)
        rng = self.rng
        f32, f64 = np.float32, np.float64
        if kind == "odom":
            shape = rng.choice([(2, 2), (3,), (9,), (3, 3, 1), (4, 4), (0,), (1, 3)])
            over, what = {"covariance": np.zeros(shape)}, f"covariance of shape {shape}"
        elif kind == "LaserScan2D":
            shape = rng.choice([(0,), (2, 180), (180, 1, 1), (1, 1, 1, 1)])
            over, what = {"ranges": np.ones(shape, f32)}, f"ranges of shape {shape}"
        elif kind == "SpinningSweep":
            lines = msg.lines
            choice = rng.randrange(4)
            if choice == 0:
                over, what = {"line_angles": np.zeros(lines + rng.choice([-1, 1, 5]), f64)}, "line_angles length"
            elif choice == 1:
                over, what = {"line_stamps": msg.line_stamps[:-1]}, "line_stamps one short"
            elif choice == 2:
                over, what = {"ranges": np.ones(msg.ranges.size, f32)}, "ranges 1-D"
            else:
                over, what = {"ranges": np.ones((lines, 0), f32)}, "no beams"
        else:
            if msg.image is not None:
                shape = rng.choice([(47, 64, 3), (48, 65), (48, 64, 2), (48, 64, 3, 1), (48,)])
                over, what = {"image": np.zeros(shape, np.uint8)}, f"image of shape {shape}"
            else:
                name = rng.choice(["stripe_rows", "stripe_columns", "stripe_peaks"])
                over, what = {name: getattr(msg, name)[:-1]}, f"{name} one short"
        return self.case(i, "wrong_length", target, kind, _construct(msg, **over), "validation", what, msg=msg)

    def bad_values(self, i: int) -> Case:
        """Out-of-range numbers: negative ranges, range limits, increments, covariances, seq, names..."""
        target, kind = self.target(), self.input_kind()
        msg = self.message(kind, i)
        data = wire.encode(msg)
        rng = self.rng
        generic = [
            ("extra field", lambda: reframe(data, _set("intensity", 1.0))),
            ("missing field", lambda: reframe(data, lambda h: h.pop("stamp"))),
            ("text for a number", lambda: reframe(data, _set("stamp", "soon"))),
            ("list for a number", lambda: reframe(data, _set("stamp", [1.0]))),
        ]
        if kind == "odom":
            specific = [
                ("asymmetric covariance", lambda: _construct(msg, covariance=COV + np.triu(np.ones((3, 3)), 1))),
                ("covariance not PSD", lambda: _construct(msg, covariance=-COV)),
                ("bool for a number", lambda: reframe(data, _set("x", {"a": True}))),
            ]
        else:
            specific = [
                ("negative seq", lambda: reframe(data, _set("seq", -rng.randrange(1, 10**6)))),
                ("seq beyond int64", lambda: reframe(data, _set("seq", 2**63 + rng.randrange(10**6)))),
                ("bad frame_id", lambda: reframe(data, _set("frame_id", rng.choice(["a/b", "", "x" * 65, "*"])))),
            ]
            if kind in ("LaserScan2D", "SpinningSweep"):
                ranges = msg.ranges
                specific += [
                    ("negative ranges", lambda: _construct(msg, ranges=-np.abs(ranges) - np.float32(0.5))),
                    ("a negative range", lambda: _construct(msg, ranges=np.where(
                        np.arange(ranges.size).reshape(ranges.shape) == rng.randrange(ranges.size),
                        np.float32(-1.0), ranges).astype(np.float32))),
                    ("range_max beyond 1000 m", lambda: reframe(data, _set("range_max", rng.choice([1e3 + 1, 1e9])))),
                    ("range_max <= range_min", lambda: reframe(data, _set("range_min", 31.0))),
                    ("negative range_min", lambda: reframe(data, _set("range_min", -0.5))),
                    ("zero angle_increment", lambda: reframe(data, _set("angle_increment", 0.0))),
                    ("angle_increment beyond 0.2", lambda: reframe(data, _set("angle_increment", 0.5))),
                    ("field of view over 2 pi", lambda: reframe(data, _set("angle_min", 7.0))),
                ]
            if kind == "SpinningSweep":
                specific += [
                    ("line_stamps decreasing", lambda: _construct(msg, line_stamps=msg.line_stamps[::-1].copy())),
                    ("line_stamps after stamp", lambda: _construct(msg, line_stamps=msg.line_stamps + 5.0)),
                ]
            if kind == "TurntableFrame":
                specific += [
                    ("step >= steps", lambda: reframe(data, _set("step", 400))),
                    ("zero steps", lambda: reframe(data, _set("steps", 0))),
                    ("turntable_angle 100 rad", lambda: reframe(data, _set("turntable_angle", 100.0))),
                    ("negative boom", lambda: reframe(data, _set("scanner.boom", -0.1))),
                    ("unknown laser colour", lambda: reframe(data, _set("scanner.laser_colour", "ultraviolet"))),
                ]
                if msg.image is None:
                    specific += [
                        ("negative stripe rows", lambda: _construct(msg, stripe_rows=-msg.stripe_rows - 1)),
                        ("stripe outside the image", lambda: _construct(msg, stripe_columns=msg.stripe_columns + 1e4)),
                        ("image and stripes", lambda: _construct(msg, image=np.zeros((48, 64), np.uint8))),
                    ]
        what, make = rng.choice(generic + specific)
        return self.case(i, "bad_values", target, kind, make(), "validation", what, msg=msg)

    def stamps(self, i: int) -> Case:
        """Zero, negative and absurd absolute stamps (any robot); far past or future (the valid robot)."""
        rng, ctx = self.rng, self.ctx
        target, kind = self.target(0.6), self.input_kind()
        if kind == "SpinningSweep" and rng.random() < 0.3:
            msg = self.message(kind, i)
            out = _construct(msg, line_stamps=msg.line_stamps - rng.choice([11.0, 60.0, 1e6]))
            return self.case(i, "stamps", target, kind, out, "validation", "sweep spans over 10 s", msg=msg)
        choice = rng.randrange(4 if target == "valid" else 2)
        if choice >= 2:  # relative to the valid robot's own stream: with the type it maps with
            kind = rng.choice(["odom", "LaserScan2D"])
        if choice == 0:
            stamp, code, what = rng.choice([0.0, -1.0, -ctx.t0, -1e300]), "validation", "stamp <= 0"
        elif choice == 1:
            stamp = rng.choice([1e12, 1.7e18, 1e300]) * (1 + rng.random() * 1e-3)
            code, what = "validation", f"stamp {stamp:.3g} (ms or ns since the epoch?)"
        elif choice == 2:
            stamp = rng.choice([1.0 + i * 1e-3, ctx.t0 - 1e5 - i, ctx.t0 - 1.0 - i * 1e-3])
            code, what = "time_backwards", f"stamp {stamp - ctx.t0:+.3g} s from the log's start"
        else:
            stamp = ctx.t1 + rng.choice([1e6, 3e7, 1e8]) + i * 1e-3
            code, what = "stamp_jump", f"stamp {stamp - ctx.t1:+.3g} s after the log's end"
        msg = self.message(kind, i, stamp=1.0)  # a valid message: its stamp goes in below
        if kind == "SpinningSweep":
            data = _construct(msg, stamp=stamp, line_stamps=msg.line_stamps - msg.stamp + stamp)
        else:
            data = reframe(wire.encode(msg), _set("stamp", stamp))
        return self.case(i, "stamps", target, kind, data, code, what, msg=msg.model_copy(update={"stamp": stamp}))

    def huge(self, i: int) -> Case:
        """Arrays beyond the model's limits (validation), messages beyond the service's 4 MiB (oversized)."""
        target, kind = self.target(), self.input_kind()
        msg = self.message(kind, i)
        rng = self.rng
        limit = DEFAULT_MAX_INPUT_BYTES
        if rng.random() < 0.3:  # beyond the input limit: refused before any parsing
            n = limit + rng.randrange(1, 1 << 19)
            if rng.random() < 0.5:
                return self.case(i, "huge", target, kind, bytes(n), "oversized", f"{n} zero bytes", msg=msg)
            head = wire.encode(msg)
            return self.case(i, "huge", target, kind, head + bytes(n - len(head)), "oversized",
                             f"a valid frame padded to {n} bytes", msg=msg)
        if kind == "odom":
            n = rng.choice([4, 100, 600])
            return self.case(i, "huge", target, kind, _construct(msg, covariance=np.eye(n)), "validation",
                             f"{n}x{n} covariance", msg=msg)
        if kind == "LaserScan2D":
            n = rng.choice([MAX_BEAMS + 1, 100_000, 1_000_000])
            out = _construct(msg, ranges=np.ones(n, np.float32), angle_increment=1e-6)
            return self.case(i, "huge", target, kind, out, "oversized" if len(out) > limit else "validation",
                             f"{n} beams", msg=msg)
        if kind == "SpinningSweep":
            lines, beams = rng.choice([(MAX_SWEEP_LINES + 1, 1), (2, MAX_BEAMS + 1), (1100, 1000)])
            t = np.linspace(msg.stamp - 1.0, msg.stamp, lines)
            out = _construct(msg, ranges=np.ones((lines, beams), np.float32), line_angles=np.zeros(lines),
                             line_stamps=t, angle_increment=1e-6)
            code = "oversized" if len(out) > limit else "validation"
            assert code == "oversized" or lines * beams <= MAX_SWEEP_POINTS or lines > MAX_SWEEP_LINES
            return self.case(i, "huge", target, kind, out, code, f"{lines} x {beams} sweep", msg=msg)
        side = MAX_IMAGE_SIDE + 1
        if rng.random() < 0.5:
            out = _construct(msg, image=np.zeros((2, side), np.uint8), stripe_rows=None, stripe_columns=None,
                             stripe_peaks=None, scanner=LineLaserScanner(pu=64, pv=48))
            return self.case(i, "huge", target, kind, out, "validation", f"image {side} wide", msg=msg)
        n = MAX_STRIPE_ROWS + 1
        out = _construct(msg, image=None, stripe_rows=np.zeros(n, np.float32), stripe_columns=np.zeros(n, np.float32),
                         stripe_peaks=np.zeros(n, np.float32))
        return self.case(i, "huge", target, kind, out, "validation", f"{n} stripe rows", msg=msg)

    def wrong_type(self, i: int) -> Case:
        """Another message on the key: a non-input model (decode), or - on the valid robot - a
        well-formed scan of another type or from another sensor than the one it maps with."""
        target, kind = self.target(0.6), self.input_kind()
        rng = self.rng
        stamp = self.ctx.live(i)
        if target == "valid" and kind != "odom" and rng.random() < 0.5:
            if kind == "LaserScan2D":
                msg = laser(stamp, FUZZ_SEQ0 + i, "laser2")
                key = keys.scan(self.ctx.robot, rng.choice(["laser2", "rear", self.ctx.sensor + "_b"]))
                return self.case(i, "wrong_type", target, kind, wire.encode(msg), "validation",
                                 "a second laser on the robot", key=key, msg=msg)
            msg = self.message(kind, i)
            return self.case(i, "wrong_type", target, kind, wire.encode(msg), "validation",
                             f"a {kind} to a robot that maps with a 2D laser", msg=msg)
        others = [PoseEstimate2D(stamp=stamp, x=0.0, y=0.0, theta=0.0, covariance=COV, source="fused"),
                  Pose2D(x=1.0), Pose3D(z=1.0), ScanAck(seq=1, stamp=stamp, accepted=True, processing_ms=1.0),
                  ErrorReply(code="decode", message="x", stamp=1.0), RobotStatus(name="r1"),
                  ServiceStatus(version="1", uptime_s=1.0),
                  Trajectory2D(robot="r1", stamps=[stamp], poses=[[0.0, 0.0, 0.0]]), LineLaserScanner()]
        if kind == "odom":
            others += [laser(stamp, FUZZ_SEQ0 + i), sweep(stamp, FUZZ_SEQ0 + i), frame(stamp, FUZZ_SEQ0 + i)]
        else:
            others += [odometry(stamp)]
        msg = rng.choice(others)
        return self.case(i, "wrong_type", target, kind, wire.encode(msg), "decode",
                         f"{type(msg).__name__} on the {'odom' if kind == 'odom' else 'scan'} key")

    def bad_key(self, i: int) -> Case:
        """Invalid robot names (no errors key: counted), invalid sensor names and key layouts (answered)."""
        rng = self.rng
        kind = self.input_kind()
        msg = self.message(kind, i)
        payload = wire.encode(msg)
        if rng.random() < 0.5:
            name = rng.choice(BAD_NAMES)
            key = (f"zenloc/{name}/odom" if kind == "odom" else
                   f"zenloc/{name}/scan/{rng.choice(['laser', '*'] if name == '*' else ['laser'])}")
            return self.case(i, "bad_key", "bad_name", kind, payload, "invalid_key", f"robot name {name!r}", key=key,
                             msg=msg)
        target = self.target()
        robot = self.robot(target)
        if kind != "odom" and rng.random() < 0.5:
            sensor = rng.choice(BAD_SENSORS)
            return self.case(i, "bad_key", target, kind, payload, "invalid_key", f"sensor name {sensor!r}",
                             key=f"zenloc/{robot}/scan/{sensor}", msg=msg)
        layout = rng.choice(["odometry", "odom/extra", "scan", "scan/laser/extra", "Odom", "scans/laser",
                             "odom/laser"])
        return Case(i, "bad_key", target, f"zenloc/{robot}/{layout}", "invalid_key", "bad layout",
                    f"layout <robot>/{layout}", payload, seq=getattr(msg, "seq", None),
                    stamp=msg.stamp if kind == "odom" else None)

    # -- queries ---------------------------------------------------------------------------------
    QUERY_PARAMS = {
        "pose": ["stamp=abc", "stamp=nan", "stamp=inf", "stamp=-inf", "stamp=-5", "stamp=0", "stamp=1e400",
                 "stamp=", "stamp", "stamp=1;stamp=2", "stmap=976052900", "x=1", "stamp=0x10", "stamp=1 2"],
        "trajectory": ["x=1", "verbose", "since=976052900", "a=b;c=d", "format=tum"],
        "status": ["x=1", "verbose=true", "robot=intel"],
        "map": ["format=jpeg", "format=", "format=PNG", "fmt=png", "format=png;format=png", "format=file&x=1",
                "format"],
        "relocalize": ["x=1", "x=1;y=2", "x=1;y=2;theta=inf", "x=a;y=b;theta=c", "sigma_xy=-1", "sigma_xy=0",
                       "sigma_xy=1e9", "sigma_theta=100", "x=1;y=2;theta=3;sigma_xy=nan", "hint=1",
                       "x=1e400;y=0;theta=0"],
        "plan": ["", "x=1", "y=2", "x=nan;y=0", "x=1e400;y=0", "x=a;y=b", "x=1;y=2;z=3", "x=1;x=2;y=0"],
        "explore": ["x=1", "target=0", "now"],
        "tf": ["stamp=1", "frame=odom", "x"],
    }

    def query(self, i: int) -> Case:
        rng, ctx = self.rng, self.ctx
        leaf = rng.choice(sorted(self.QUERY_PARAMS) + ["service status"])
        target = rng.choice(["valid"] * 6 + ["ghost"] * 3 + ["bad_name"])
        if leaf == "service status":
            return Case(i, "bad_query", "service", keys.status(), "validation", "zenloc/status?", "parameters",
                        parameters=rng.choice(["x=1", "verbose", "robots=all"]))
        robot = {"valid": ctx.robot, "ghost": rng.choice(GHOSTS)}.get(target) or rng.choice(BAD_NAMES[:7])
        key = f"zenloc/{robot}/{leaf}"
        choice = rng.random()
        if choice < 0.6 or (target == "valid" and leaf not in ("pose", "map", "plan", "explore")):
            params = rng.choice(self.QUERY_PARAMS[leaf])
            return Case(i, "bad_query", target, key, "validation", f"{leaf}?", f"?{params}", parameters=params)
        # parameters that parse, on a robot that cannot answer them
        if target == "valid":
            if leaf == "pose":
                stamp = rng.choice([1.0, ctx.t1 + 1e6, 1e300])
                return Case(i, "query_no_answer", target, key, "not_ready", "pose?", "a stamp outside the history",
                            parameters=f"stamp={stamp!r}")
            params = {"map": "format=grid", "plan": "x=1.0;y=2.0", "explore": ""}[leaf]
            return Case(i, "query_no_answer", target, key, "validation", f"{leaf}?",
                        f"{leaf} of a 2D laser robot (turntable only)", parameters=params)
        params = "x=1;y=2" if leaf == "plan" else ""
        code = "unknown_robot" if target == "ghost" else "invalid_key"
        return Case(i, "query_no_answer", target, key, code, f"{leaf}?", f"robot {robot!r}", parameters=params)


#: (category, weight): how the cases are split
CATEGORIES = (("random_bytes", 10), ("truncated", 10), ("framing", 10), ("nan_inf", 14), ("wrong_length", 8),
              ("bad_values", 12), ("stamps", 10), ("huge", 4), ("wrong_type", 6), ("bad_key", 8), ("query", 10))


def generate(seed: int, ctx: Context) -> Iterator[Case]:
    """``ctx.n`` seeded cases (payloads are made one at a time: some are 4 MiB)."""
    gen = _Generator(seed, ctx)
    names, weights = zip(*CATEGORIES)
    for i in range(ctx.n):
        yield getattr(gen, gen.rng.choices(names, weights)[0])(i)


# --------------------------------------------------------------------------- the harness


@dataclass
class Verdict:
    case: Case
    result: str = "unanswered"  # "expected" (or counted, for bad_name puts), "other", "unanswered"
    got: Optional[str] = None   # the code answered
    accepted: bool = False      # the service took it: a pose at its stamp, an accepting ack, an ok reply


@dataclass
class Run:
    robot: str
    replay: Optional[ReplayResult]
    replay_error: Optional[BaseException]
    trajectory: Optional[Trajectory2D]  # fetched after the last fuzz case
    status: Optional[ServiceStatus]
    robot_status: Optional[RobotStatus]
    verdicts: list[Verdict]
    unmatched: list[ErrorReply]  # error replies no case accounts for (a valid message refused?)
    ghosts_created: list[str]
    alive: bool          # status, robot status, pose and trajectory answered at the end
    restarted: bool      # the service's uptime went back
    wall_s: float

    @property
    def crashes(self) -> int:
        """Service restarts and worker deaths: a worker's failure is answered as "internal"."""
        internal = 0 if self.status is None else sum(r.errors_by_code.get("internal", 0) for r in self.status.robots)
        internal += 0 if self.status is None else self.status.unattributed_errors.get("internal", 0)
        return internal + int(self.restarted) + int(not self.alive)

    def valid_refused(self) -> list[str]:
        """Why the valid robot did not take every one of its own messages (empty: it did)."""
        r, st, out = self.replay, self.robot_status, []
        if r is None or st is None:
            return [f"no replay result ({self.replay_error!r})"]
        if not (r.scans_total == r.scans_sent == r.scans_acked == st.scans_processed) or r.scans_refused:
            out.append(f"scans: {r.scans_total} in the log, {r.scans_sent} sent, {r.scans_acked} acked, "
                       f"{r.scans_refused} refused, {st.scans_processed} processed")
        if st.odom_received - st.odom_rejected != r.odom_sent:
            out.append(f"odometry: {r.odom_sent} sent, {st.odom_received - st.odom_rejected} taken")
        return out


def _put(session: zenoh.Session, case: Case) -> None:
    session.put(case.key, case.payload, congestion_control=zenoh.CongestionControl.BLOCK)


def _query(session: zenoh.Session, case: Case, timeout: float) -> Verdict:
    v = Verdict(case)
    for reply in session.get(case.selector, timeout=timeout):
        if reply.ok is not None:
            v.accepted = True
            continue
        try:
            got = wire.decode(reply.err.payload.to_bytes(), expected=ErrorReply).code
        except Exception:  # not an ErrorReply: zenoh's own error, say
            got = "undecodable"
        if v.got is None:
            v.got, v.result = got, "expected" if got == case.code else "other"
    return v


def _match(puts: list[Case], replies: list[ErrorReply]) -> tuple[dict[int, Verdict], list[ErrorReply]]:
    """Each answered put to an ErrorReply on its key: by seq when the reply carries one,
    else by code from the key's replies; what no case claims is returned."""
    by_seq: dict[tuple, list] = defaultdict(list)
    pool: dict[str, list] = defaultdict(list)
    for r in replies:
        (by_seq[(r.key, r.seq)] if r.seq is not None else pool[r.key]).append(r)
    verdicts = {c.id: Verdict(c) for c in puts}

    def take(bucket: list, code: Optional[str]) -> Optional[ErrorReply]:
        for j, r in enumerate(bucket):
            if code is None or r.code == code:
                return bucket.pop(j)
        return None

    for second in (False, True):  # first the expected codes, then whatever is left on the key
        for c in puts:
            v = verdicts[c.id]
            if v.got is not None:
                continue
            r = take(by_seq.get((c.key, c.seq), []), None) if c.seq is not None else None
            r = r or take(pool.get(c.key, []), None if second else c.code)
            if r is not None:
                v.got, v.result = r.code, "expected" if r.code == c.code else "other"
    left = [r for b in list(by_seq.values()) + list(pool.values()) for r in b]
    return verdicts, left


def run_replay(log: CarmenLog, robot: str = "intel", cases: Iterator[Case] = (), n: int = 0, *,
               spread: float = 0.9, window: int = 8, timeout: float = 60.0, query_timeout: float = 5.0,
               settle: float = 20.0, on_case: Optional[Callable[[int], None]] = None) -> Run:
    """A service on loopback; ``robot`` replays ``log`` while ``cases`` (``n`` of them) go out
    from a second session, spread over the first ``spread`` of the replay's scans."""
    from tests.test_service_support import Collector  # noqa: PLC0415 (pytest fixtures come with it)

    total = len(log.scans)
    t_start = time.perf_counter()
    service_settings, client_settings = loopback_pair()
    with ZenlocService(service_settings) as service, open_session(client_settings) as robot_session, \
            open_session(client_settings) as fuzz:
        errors = Collector(fuzz, "zenloc/*/errors", ErrorReply)
        acks = Collector(fuzz, "zenloc/*/ack", ScanAck)
        poses = Collector(fuzz, "zenloc/*/pose", PoseEstimate2D)
        wait_for_service(fuzz, 10.0)
        uptime0 = query_one(fuzz, keys.status(), ServiceStatus).uptime_s
        acked, done, out = [0], threading.Event(), {}

        def replay() -> None:
            try:
                out["replay"] = replay_carmen(robot_session, robot, log, window=window, timeout=timeout,
                                              progress=lambda a, _t: acked.__setitem__(0, a))
            except BaseException as exc:  # reported in the Run, not lost in the thread
                out["error"] = exc
            finally:
                done.set()

        thread = threading.Thread(target=replay, name="fuzz-replay", daemon=True)
        thread.start()
        puts: list[Case] = []
        queried: list[Verdict] = []
        for case in cases:
            goal = 1 + int(case.id * spread * (total - 1) / max(n, 1))  # the robot exists from its first ack
            while acked[0] < goal and not done.is_set():
                time.sleep(0.002)
            if case.query:
                queried.append(_query(fuzz, case, query_timeout))
            else:
                _put(fuzz, case)
                case.payload = b""  # sent: let a 4 MiB payload go
                puts.append(case)
            if on_case is not None:
                on_case(case.id)
        thread.join(timeout * 10)
        answered = sum(c.answered for c in puts)
        errors.wait_for(lambda items: len(items) >= answered, settle)
        service.wait_idle(settle)
        time.sleep(0.3)  # stragglers: replies to valid messages would come now
        final: dict = {}
        try:
            final["status"] = query_one(fuzz, keys.status(), ServiceStatus)
            final["robot_status"] = query_one(fuzz, keys.robot_status(robot), RobotStatus)
            query_one(fuzz, keys.pose(robot), PoseEstimate2D)
            final["trajectory"] = query_trajectory(fuzz, robot)
        except Exception as exc:  # the service does not answer: that is the finding
            final["error"] = exc
        replies = [r for r in errors.snapshot() if isinstance(r, ErrorReply)]
        ack_list = [(k, a) for k, a in zip(acks.keys, acks.snapshot()) if isinstance(a, ScanAck)]
        pose_list = [(k, p) for k, p in zip(poses.keys, poses.snapshot()) if isinstance(p, PoseEstimate2D)]
        for c in (errors, acks, poses):
            c.close()
    return _verdicts(robot, out, final, puts, queried, replies, ack_list, pose_list, uptime0,
                     time.perf_counter() - t_start)


def _robot_of(key: str) -> str:
    return key.split("/")[1]


def _verdicts(robot, out, final, puts, queried, replies, acks, poses, uptime0, wall) -> Run:
    verdicts, left = _match([c for c in puts if c.answered], replies)
    status = final.get("status")
    # bad_name puts have no errors key: the service's count of refusals it could not attribute
    unattributed = Counter() if status is None else Counter(status.unattributed_errors)
    expected_unattributed = Counter(c.code for c in puts if c.target != "valid")
    for c in puts:
        if not c.answered:
            v = verdicts[c.id] = Verdict(c)
            if unattributed[c.code] >= expected_unattributed[c.code]:
                v.result, v.got = "expected", c.code
    # accepted: an accepting ack for its seq, a pose at its stamp, a robot made from a ghost's key
    by_seq = {(_robot_of(c.key), c.seq): c for c in puts if c.seq is not None}
    by_stamp = {(_robot_of(c.key), c.stamp): c for c in puts if c.stamp is not None}
    for key, a in acks:
        c = by_seq.get((_robot_of(key), a.seq))
        if c is not None and a.accepted:
            verdicts[c.id].accepted = True
    for key, p in poses:
        c = by_stamp.get((_robot_of(key), p.stamp))
        if c is not None:
            verdicts[c.id].accepted = True
    robots = [] if status is None else [r.name for r in status.robots]
    ghosts = [r for r in robots if r != robot]
    for c in puts:
        if c.target == "ghost" and _robot_of(c.key) in ghosts and verdicts[c.id].got is None:
            verdicts[c.id].accepted = True
    all_verdicts = sorted(list(verdicts.values()) + queried, key=lambda v: v.case.id)
    alive = "error" not in final
    restarted = status is not None and status.uptime_s < uptime0
    return Run(robot, out.get("replay"), out.get("error") or final.get("error"), final.get("trajectory"), status,
               final.get("robot_status"), all_verdicts, left, ghosts, alive, restarted, wall)


def trajectory_difference(a: Trajectory2D, b: Trajectory2D) -> tuple[float, float]:
    """(max translation m, max rotation rad) between two trajectories of the same stamps; inf if
    their stamps differ."""
    if len(a) != len(b) or not np.array_equal(np.asarray(a.stamps), np.asarray(b.stamps)):
        return math.inf, math.inf
    if not len(a):
        return 0.0, 0.0
    pa, pb = np.asarray(a.poses), np.asarray(b.poses)
    dxy = float(np.hypot(*(pa[:, :2] - pb[:, :2]).T).max())
    dth = float(np.abs((pa[:, 2] - pb[:, 2] + math.pi) % (2 * math.pi) - math.pi).max())
    return dxy, dth


def tally(verdicts: list[Verdict], by: Callable[[Case], str]) -> dict[str, Counter]:
    """Per group: sent, expected, other, unanswered, accepted."""
    out: dict[str, Counter] = defaultdict(Counter)
    for v in verdicts:
        row = out[by(v.case)]
        row["sent"] += 1
        row[v.result] += 1
        row["accepted"] += v.accepted
    return dict(sorted(out.items()))


def expected_errors_by_code(verdicts: list[Verdict], robot: str) -> Counter:
    """What the valid robot's errors_by_code must be: one per bad put on its keys."""
    return Counter(v.case.code for v in verdicts if not v.case.query and v.case.target == "valid")
