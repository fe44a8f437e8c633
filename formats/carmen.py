"""CARMEN log reader (the robot side of a replay).

Reads FLASER, ODOM and ROBOTLASER1 lines from plain, .gz or .bz2 logs, in file
order. Two things real logs need:

* Intel's timestamps lost the leading zeros of their microseconds in 631 places
  (``.845370`` written for ``.084537``), so time seems to jump backwards. The
  written value is always too large, so a stamp that exceeds its successor is
  replaced by the largest leading-zero reading that fits; motion uses the
  repaired ``stamp`` while results are reported under ``stamp_written``, the
  text of the log, which is what the ground-truth relations use.
* Some logs (ROBOTLASER1) carry odometry only inside the laser lines; then the
  odometry stream is taken from there.
"""

from __future__ import annotations

import bz2
import gzip
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np


class LogFormatError(ValueError):
    """A line of the log cannot be read."""


@dataclass(frozen=True, slots=True)
class OdomRecord:
    stamp: float          # repaired, monotonic (s)
    stamp_written: float  # as written in the log
    x: float
    y: float
    theta: float
    tv: float | None = None
    rv: float | None = None


@dataclass(frozen=True, slots=True)
class ScanRecord:
    stamp: float
    stamp_written: float
    seq: int
    angle_min: float
    angle_increment: float
    range_max: float
    ranges: np.ndarray      # float32
    odom: tuple[float, float, float]   # robot odometry pose at scan time
    laser: tuple[float, float, float]  # laser pose (odometry) at scan time
    mount: tuple[float, float, float]  # laser in base_link, from laser vs robot pose


@dataclass
class CarmenLog:
    path: Path
    records: list            # OdomRecord | ScanRecord in file order
    repaired_stamps: int     # how many stamps the leading-zero repair changed
    odom_from_laser: bool    # True when the log had no ODOM lines

    @property
    def scans(self) -> list[ScanRecord]:
        return [r for r in self.records if isinstance(r, ScanRecord)]

    @property
    def odometry(self) -> list[OdomRecord]:
        return [r for r in self.records if isinstance(r, OdomRecord)]

    @property
    def duration(self) -> float:
        stamps = [r.stamp for r in self.records]
        return (max(stamps) - min(stamps)) if stamps else 0.0


def _open_text(path: Path):
    name = path.name
    if name.endswith(".bz2"):
        return bz2.open(path, "rt", encoding="ascii", errors="replace")
    if name.endswith(".gz"):
        return gzip.open(path, "rt", encoding="ascii", errors="replace")
    return open(path, "rt", encoding="ascii", errors="replace")


def _leading_zero_readings(text: str) -> list[float]:
    """Values the stamp may have had before its microseconds lost leading zeros."""
    sec, _, frac = text.partition(".")
    out = [float(text)]
    if len(frac) != 6:
        return out
    zeros = len(frac) - len(frac.rstrip("0"))
    for k in range(1, zeros + 1):
        out.append(int(sec) + int(frac[: 6 - k]) * 1e-6)
    return out


def _repair_stamps(texts: list[str]) -> tuple[list[float], int]:
    written = [float(t) for t in texts]
    out: list[float] = []
    repaired = 0
    prev = -math.inf
    for i, text in enumerate(texts):
        value = written[i]
        # Compare with the smallest of the next few: a run of damaged stamps
        # (all too large) must not hide the damage of the first one.
        nxt = min(written[i + 1 : i + 6], default=math.inf)
        if value > nxt or value < prev:
            fits = [c for c in _leading_zero_readings(text) if prev <= c <= nxt]
            if fits:
                value = max(fits)
            elif value < prev:
                value = prev  # unrepairable: hold time still rather than go back
        if value != written[i]:
            repaired += 1
        out.append(value)
        prev = value
    return out, repaired


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _mount_from(laser, robot) -> tuple[float, float, float]:
    """Laser pose expressed in the robot frame (constant on a rigid mount)."""
    dx, dy = laser[0] - robot[0], laser[1] - robot[1]
    c, s = math.cos(robot[2]), math.sin(robot[2])
    return (c * dx + s * dy, -s * dx + c * dy, _wrap(laser[2] - robot[2]))


def read_carmen(path: str | Path, max_seconds: float | None = None) -> CarmenLog:
    """Read a CARMEN log; ``max_seconds`` keeps only its first seconds of data."""
    path = Path(path)
    raw: list[tuple] = []
    stamps: list[str] = []
    have_odom = False
    with _open_text(path) as f:
        for lineno, line in enumerate(f, 1):
            parts = line.split()
            if not parts or parts[0] not in ("ODOM", "FLASER", "ROBOTLASER1"):
                continue
            try:
                kind = parts[0]
                if kind == "ODOM":
                    have_odom = True
                    vals = [float(v) for v in parts[1:7]]
                    raw.append(("ODOM", vals))
                    stamps.append(parts[7])
                elif kind == "FLASER":
                    n = int(parts[1])
                    ranges = np.asarray(parts[2 : 2 + n], dtype=np.float32)
                    pose = [float(v) for v in parts[2 + n : 8 + n]]
                    if len(ranges) != n or len(pose) != 6:
                        raise LogFormatError("short FLASER line")
                    raw.append(("FLASER", n, ranges, pose))
                    stamps.append(parts[8 + n])
                else:
                    start, fov, res, rmax = (float(v) for v in parts[2:6])
                    n = int(parts[8])
                    ranges = np.asarray(parts[9 : 9 + n], dtype=np.float32)
                    m = int(parts[9 + n])
                    k = 10 + n + m
                    pose = [float(v) for v in parts[k : k + 6]]
                    tv, rv = float(parts[k + 6]), float(parts[k + 7])
                    if len(ranges) != n or len(pose) != 6:
                        raise LogFormatError("short ROBOTLASER1 line")
                    raw.append(("ROBOTLASER1", start, res, rmax, ranges, pose, tv, rv))
                    stamps.append(parts[k + 11])
            except (ValueError, IndexError) as exc:
                raise LogFormatError(f"{path.name}:{lineno}: cannot read {parts[0]} line: {exc}") from exc

    # Repair each stream on its own: across streams the log is only roughly
    # ordered (FR079's laser stamps lag its odometry), within one it is exact.
    fixed = [0.0] * len(stamps)
    repaired = 0
    for is_odom in (True, False):
        idx = [i for i, item in enumerate(raw) if (item[0] == "ODOM") == is_odom]
        values, count = _repair_stamps([stamps[i] for i in idx])
        repaired += count
        for i, v in zip(idx, values):
            fixed[i] = v
    records: list = []
    seq = 0
    t0 = min(fixed) if fixed else 0.0
    for item, stamp, text in zip(raw, fixed, stamps):
        if max_seconds is not None and stamp - t0 > max_seconds:
            break
        written = float(text)
        kind = item[0]
        if kind == "ODOM":
            x, y, th, tv, rv, _ = item[1]
            records.append(OdomRecord(stamp, written, x, y, th, tv, rv))
            continue
        if kind == "FLASER":
            _, n, ranges, pose = item
            laser, robot = tuple(pose[:3]), tuple(pose[3:6])
            # FLASER: 180 beams over 180 deg or 360 over 180 deg, centred.
            inc = math.pi / n if n in (180, 360) else math.radians(1.0)
            amin = -math.pi / 2 if n in (180, 360) else -(n - 1) * inc / 2
            rmax = 80.0
            tv = rv = None
        else:
            _, amin, inc, rmax, ranges, pose, tv, rv = item
            laser, robot = tuple(pose[:3]), tuple(pose[3:6])
        # ROS carries a scan's angles as float32 (1e-7 rad); the log's text has 1e-6 rad. Kept at
        # float32, a log and the same log as a ROS bag are one input, bit for bit: loop decisions
        # are thresholds, and a 1e-7 rad difference tips some of them over a long log.
        amin, inc = float(np.float32(amin)), float(np.float32(inc))
        if not have_odom:
            records.append(OdomRecord(stamp, written, *robot, tv, rv))
        records.append(
            ScanRecord(
                stamp=stamp,
                stamp_written=written,
                seq=seq,
                angle_min=amin,
                angle_increment=inc,
                range_max=rmax,
                ranges=ranges,
                odom=robot,
                laser=laser,
                mount=_mount_from(laser, robot),
            )
        )
        seq += 1
    return CarmenLog(path, records, repaired, not have_odom)


def iter_scans(log: CarmenLog) -> Iterator[ScanRecord]:
    return (r for r in log.records if isinstance(r, ScanRecord))


def feed(pipe, records, until: float | None = None) -> Iterator[tuple[ScanRecord, np.ndarray, object]]:
    """Drive a pipeline (LaserMapping, LaserLocalization) with log records, transport-free:
    odometry as it comes, each scan as points; yields (record, points, outcome) per scan.
    ``until``: stop at the first record after this stamp."""
    from frontends.scan2d import ranges_to_points  # noqa: PLC0415 (the reader itself needs no frontend)

    max_range = pipe.config.laser.max_range
    for r in records:
        if until is not None and r.stamp > until:
            return
        if isinstance(r, OdomRecord):
            pipe.add_odometry(r.stamp, (r.x, r.y, r.theta))
            continue
        pts = ranges_to_points(r.ranges, r.angle_min, r.angle_increment, 0.0, r.range_max, r.mount, max_range)
        yield r, pts, pipe.add_scan(r.stamp, pts, r.odom)
