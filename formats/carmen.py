"""CARMEN log reader (the robot side of a replay).

Reads plain, .gz or .bz2 logs in file order: ODOM, the laser lines (FLASER/RLASER,
ROBOTLASER1/2, RAWLASER1-4) and PARAM; any other message type (SYNC, TRUEPOS, NMEA-*,
SONAR, ...) is skipped and counted in ``CarmenLog.skipped_types``. What real logs need:

* **Beam geometry.** ROBOTLASERn and RAWLASERn lines state their own start angle,
  resolution and maximum range: those are used. FLASER/RLASER lines carry only a beam
  count; the field of view follows from the count for the SICK LMS modes (180 or 100 deg
  at 1, 0.5 or 0.25 deg): an odd count has both ends included (n - 1 steps: 181, 361,
  721, 101, 201, 401 beams), an even count is CARMEN's old convention, n steps of fov/n
  starting at -fov/2 (180 and 360 beams over 180 deg, as this reader always read them).
  Other counts need ``fov_deg``; without it the log is refused with the line number.
* **No return.** A SICK LMS writes a fixed code where nothing came back (81.91 m, 8.191 m,
  Intel's 81.83 m). The maximum is the header's max_range where the line has one,
  otherwise the log's code: the most frequent per-scan maximum, accepted only if it is
  the maximum of at least 1% of the scans and at most a few distinct values (other codes)
  lie above it. ``range_max`` is then the largest float32 *below* that maximum, so a beam
  at or beyond it is "no return" both for LaserScan2D (values outside [range_min,
  range_max]) and for the frontends (``r < range_max``). The ranges stay as written.
* **Stamps.** Intel's timestamps lost the leading zeros of their microseconds in 631
  places (``.845370`` written for ``.084537``), so time seems to jump backwards. The
  written value is always too large, so a stamp that exceeds its successor is replaced by
  the largest leading-zero reading that fits; motion uses the repaired ``stamp`` while
  results are reported under ``stamp_written``, the text of the log, which is what the
  ground-truth relations use. Before that repair, a short run (<= 3 lines) of stamps
  that leaves its stream's clock by more than a minute and comes back (an ODOM stamped 0
  in a clock reading 1e9) is a glitch: those lines are skipped and counted. A clock that
  starts at or below 0 (a relative clock) is shifted by one constant so that its first
  stamp is 1 s (``stamp_offset``; ``stamp_written`` is not shifted). A stream whose
  stamps are unusable (all equal as written, or more than a quarter of its steps going
  backwards) puts the whole log in file order at ``scan_period`` per scan, with one
  warning.
* **Bad lines.** A truncated, non-numeric or miscounted line is skipped with its line
  number and reason (``bad_lines``, ``bad_line_samples``) and one warning; only a log
  with no readable line at all, or a laser whose field of view cannot be known, is an
  error (``strict=True``: the first bad line is).
* Some logs (ROBOTLASER1) carry odometry only inside the laser lines; then the
  odometry stream is taken from there. RAWLASERn lines carry no pose: the odometry
  pose of such a scan is interpolated from the ODOM lines.
"""

from __future__ import annotations

import bz2
import gzip
import logging
import math
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from proto.errors import DataError

log = logging.getLogger("zenloc.carmen")

# Limits of the wire model (proto/models.py), repeated here so the reader needs no proto import.
MAX_BEAMS = 8192
MAX_RANGE = 1000.0
MAX_ANGLE_INCREMENT = 0.2
TWO_PI = 2.0 * math.pi

DEFAULT_RANGE_MAX = 80.0  # a FLASER log without a detectable no-return code (this reader's old value)
DEFAULT_SCAN_PERIOD = 0.2  # s per scan when stamps are unusable: Intel runs at 0.197 s, FR079 at 0.215 s
GLITCH_GAP_S = 60.0        # a stamp this far from its stream's clock, and back, is a glitch (Intel's damage < 1 s)
GLITCH_MAX_RUN = 3         # at most this many lines in a row form one glitch; longer is the clock itself
BACKWARD_SHARE = 0.25      # more steps than this going backwards: the stream's stamps are unusable (Intel: 4.6%)
CODE_MIN_SHARE = 0.01      # a no-return code is the maximum of at least 1% of the scans (and of 2)
CODE_MAX_ABOVE = 8         # distinct values allowed above a code (SICK's error codes: 8183..8191)
SAMPLES = 10               # bad lines kept with their reason

# CARMEN laser numbering: 1 front, 2 rear, 3 and 4 further lasers. Per laser, its line
# types in order of preference (a log may carry one laser twice: ROBOTLASER1 and RAWLASER1).
LASER_TYPES = {
    1: ("ROBOTLASER1", "FLASER", "RAWLASER1"),
    2: ("ROBOTLASER2", "RLASER", "RAWLASER2"),
    3: ("RAWLASER3",),
    4: ("RAWLASER4",),
}
_OLD = ("FLASER", "RLASER")                 # count only: geometry from the beam count
_ROBOT = ("ROBOTLASER1", "ROBOTLASER2")      # header + laser and robot poses
_RAW = ("RAWLASER1", "RAWLASER2", "RAWLASER3", "RAWLASER4")  # header, no pose
_LASERS = _OLD + _ROBOT + _RAW
_MESSAGE = re.compile(r"[A-Z][A-Z0-9_\-]*$")


def _sick_modes() -> dict[int, float]:
    """Beam count -> field of view (deg) of the SICK LMS modes."""
    out: dict[int, float] = {}
    for fov in (180.0, 100.0):
        for step in (1.0, 0.5, 0.25):
            steps = round(fov / step)
            out[steps] = fov        # even: n steps of fov / n, the last end left out
            out[steps + 1] = fov    # odd: n - 1 steps, both ends included
    return out


SICK_MODES = _sick_modes()  # 100, 101, 180, 181, 200, 201, 360, 361, 400, 401, 720, 721


class LogFormatError(DataError, ValueError):
    """A line of the log cannot be read (a DataError of the one hierarchy; also a ValueError)."""


@dataclass(frozen=True, slots=True)
class OdomRecord:
    stamp: float          # repaired, monotonic (s)
    stamp_written: float  # as written in the log
    x: float
    y: float
    theta: float
    tv: float | None = None
    rv: float | None = None
    line: int = 0         # line number in the log (a laser line where odometry comes from there)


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
    line: int = 0           # line number in the log
    kind: str = ""          # message type of the line (FLASER, ROBOTLASER1, ...)


@dataclass
class CarmenLog:
    path: Path
    records: list            # OdomRecord | ScanRecord in file order
    repaired_stamps: int     # how many stamps the leading-zero repair changed
    odom_from_laser: bool    # True when the log had no ODOM lines
    laser_type: str = ""     # message type the scans come from
    skipped_types: dict[str, int] = field(default_factory=dict)  # type -> lines not read (unknown, PARAM,
    #                                                               SYNC, another laser or a copy of it)
    bad_lines: int = 0       # lines skipped for a fault of their own (format, geometry, stamp glitch)
    bad_line_samples: list[tuple[int, str]] = field(default_factory=list)  # (line number, reason), first few
    stamp_glitches: int = 0  # of bad_lines: stamps far off their stream's clock (an ODOM stamped 0)
    stamp_offset: float = 0.0  # added to every stamp (a clock starting at <= 0); stamp_written is as written
    file_order: bool = False   # stamps unusable: records stamped in file order, scan_period apart
    scan_period: float | None = None  # s per scan, where file_order
    max_range_code: float | None = None  # the no-return code found in the values (count-only lines)
    params: dict[str, str] = field(default_factory=dict)  # PARAM name -> value
    warnings: list[str] = field(default_factory=list)  # what was logged as a warning, once each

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


def _stamp_glitches(values: list[float]) -> set[int]:
    """Indices of short runs of stamps that leave the stream's clock by > GLITCH_GAP_S and come back."""
    out: set[int] = set()
    idx = list(range(len(values)))
    for _ in range(4):  # a glitch next to another one shows once the first is gone
        runs, start = [], 0
        for k in range(1, len(idx)):
            if abs(values[idx[k]] - values[idx[k - 1]]) > GLITCH_GAP_S:
                runs.append((start, k))
                start = k
        runs.append((start, len(idx)))
        found = set()
        for j, (a, b) in enumerate(runs):
            if len(runs) == 1 or b - a > GLITCH_MAX_RUN:
                continue
            before = runs[j - 1] if j > 0 else None
            after = runs[j + 1] if j + 1 < len(runs) else None
            if before and after:  # the clock goes on across the run as if it were not there
                glitch = abs(values[idx[after[0]]] - values[idx[before[1] - 1]]) <= GLITCH_GAP_S
            else:  # first or last run: a jump forward there may be a pause; a glitch makes time
                # run backwards across it, or stamps it <= 0 beside a real clock
                other = after or before
                mine = [values[i] for i in idx[a:b]]
                backwards = (min(mine) > values[idx[after[0]]]) if after else (max(mine) < values[idx[before[1] - 1]])
                glitch = other[1] - other[0] > GLITCH_MAX_RUN and (backwards or max(mine) <= 0.0)
            if glitch:
                found.update(idx[a:b])
        if not found:
            break
        out |= found
        idx = [i for i in idx if i not in found]
    return out


def _unusable(values: list[float]) -> str | None:
    """Why a stream's stamps cannot time the log (None: they can)."""
    if len(values) < 2:
        return None
    if min(values) == max(values):
        return f"all {len(values)} stamps are {values[0]:g}"
    back = sum(b < a for a, b in zip(values, values[1:]))
    if back > BACKWARD_SHARE * (len(values) - 1):
        return f"{back} of {len(values) - 1} steps go backwards"
    return None


def _file_order_stamps(kinds: list[bool], period: float) -> list[float]:
    """Stamps in file order (kinds: True for a scan): scan j at 1 + (j + 1) * period, the
    odometry lines between two scans spread evenly between them (those before the first
    scan within the period before it)."""
    base = 1.0 + period  # > 0 for the odometry before the first scan
    scans = [i for i, is_scan in enumerate(kinds) if is_scan]
    out = [0.0] * len(kinds)
    if not scans:
        return [base + i * period for i in range(len(kinds))]
    prev = -1
    for j, si in enumerate(scans + [len(kinds)]):
        gap = range(prev + 1, si)
        t_prev = base + (j - 1) * period
        for k, i in enumerate(gap):
            out[i] = t_prev + (k + 1) * period / (len(gap) + 1)
        if si < len(kinds):
            out[si] = base + j * period
        prev = si
    return out


def _below(v: float) -> float:
    """The largest float32 below v: a range_max that leaves v itself out."""
    return float(np.nextafter(np.float32(v), np.float32(0.0)))


def _max_range_code(scans: list[np.ndarray]) -> float | None:
    """The fixed value a SICK writes for 'no return', if the scans show one (see the module doc)."""
    scans = [r for r in scans if r.size]
    if not scans:
        return None
    maxima = np.array([r.max() for r in scans], dtype=np.float32)
    values, counts = np.unique(maxima, return_counts=True)
    distinct = np.unique(np.concatenate(scans))
    need = max(2, math.ceil(CODE_MIN_SHARE * len(maxima)))
    for i in sorted(range(len(values)), key=lambda i: (-counts[i], -values[i]))[:5]:
        if counts[i] < need:
            break
        c = values[i]
        above = len(distinct) - int(np.searchsorted(distinct, c, side="right"))
        if c > 0 and above <= CODE_MAX_ABOVE:
            return float(c)
    return None


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _mount_from(laser, robot) -> tuple[float, float, float]:
    """Laser pose expressed in the robot frame (constant on a rigid mount)."""
    dx, dy = laser[0] - robot[0], laser[1] - robot[1]
    c, s = math.cos(robot[2]), math.sin(robot[2])
    return (c * dx + s * dy, -s * dx + c * dy, _wrap(laser[2] - robot[2]))


def _compose(robot, mount) -> tuple[float, float, float]:
    c, s = math.cos(robot[2]), math.sin(robot[2])
    return (robot[0] + c * mount[0] - s * mount[1], robot[1] + s * mount[0] + c * mount[1],
            _wrap(robot[2] + mount[2]))


# --------------------------------------------------------------------------- lines


class _Bad(Exception):
    """A line that cannot be read (the message is the reason)."""


@dataclass(slots=True)
class _Line:
    lineno: int
    kind: str
    text: str                     # stamp as written
    value: float                  # float(text)
    odom: tuple | None = None     # ODOM: x, y, theta, tv, rv
    ranges: np.ndarray | None = None
    header: tuple | None = None   # start angle, fov, resolution, max range (ROBOTLASERn, RAWLASERn)
    pose: tuple | None = None     # laser x, y, theta, robot x, y, theta
    tv: float | None = None
    rv: float | None = None
    stamp: float = 0.0            # the stamp used (repaired, shifted or file order)


def _num(tok: str, what: str) -> float:
    try:
        v = float(tok)
    except ValueError:
        raise _Bad(f"{what} {tok[:20]!r} is not a number") from None
    if not math.isfinite(v):
        raise _Bad(f"{what} {tok[:20]!r} is not finite")
    return v


def _int(tok: str, what: str, lo: int, hi: int) -> int:
    try:
        n = int(tok)
    except ValueError:
        raise _Bad(f"{what} {tok[:20]!r} is not an integer") from None
    if not lo <= n <= hi:
        raise _Bad(f"{what} {n} is outside {lo}..{hi}")
    return n


def _ranges(tokens: list[str]) -> np.ndarray:
    try:
        r = np.asarray(tokens, dtype=np.float32)
    except ValueError:
        bad = next((t for t in tokens if not _is_number(t)), "?")
        raise _Bad(f"range {bad[:20]!r} is not a number") from None
    odd = ~np.isfinite(r) | (r < 0)
    if odd.any():  # nan, inf, negative: no return, as LaserScan2D's 0
        r = np.where(odd, np.float32(0.0), r).astype(np.float32)
    return r


def _is_number(t: str) -> bool:
    try:
        float(t)
        return True
    except ValueError:
        return False


def _size(parts: list[str], lo: int, hi: int, kind: str, what: str) -> None:
    if len(parts) < lo:
        raise _Bad(f"{kind} line ends after {len(parts) - 1} fields, {what} need {lo - 1} (truncated or wrong count)")
    if len(parts) > hi:
        raise _Bad(f"{kind} line has {len(parts) - 1} fields, {what} allow at most {hi - 1} (wrong count)")


def _parse(parts: list[str], lineno: int) -> _Line:
    kind = parts[0]
    if kind == "ODOM":  # ODOM x y theta tv rv accel ipc_timestamp [host logger_timestamp]
        _size(parts, 8, 10, kind, "x y theta tv rv accel and a stamp")
        vals = [_num(v, "value") for v in parts[1:7]]
        return _Line(lineno, kind, parts[7], _num(parts[7], "stamp"), odom=tuple(vals[:5]))
    if kind in _OLD:  # FLASER n r1..rn x y theta odom_x odom_y odom_theta ipc_timestamp [host logger]
        if len(parts) < 2:
            raise _Bad(f"{kind} line has no beam count")
        n = _int(parts[1], "beam count", 1, MAX_BEAMS)
        _size(parts, 9 + n, 11 + n, kind, f"{n} beams, 6 pose values and a stamp")
        ranges = _ranges(parts[2 : 2 + n])
        pose = tuple(_num(v, "pose value") for v in parts[2 + n : 8 + n])
        text = parts[8 + n]
        return _Line(lineno, kind, text, _num(text, "stamp"), ranges=ranges, pose=pose)
    # ROBOTLASERn / RAWLASERn: laser_type start_angle fov resolution max_range accuracy remission_mode
    # n r1..rn m rem1..remm [laser pose, robot pose, tv rv forward_safety side_safety turn_axis] ipc [host logger]
    robot = kind in _ROBOT
    if len(parts) < 9:
        raise _Bad(f"{kind} line ends after {len(parts) - 1} fields, before its beam count (truncated)")
    start, fov, res, rmax = (_num(v, "header value") for v in parts[2:6])
    n = _int(parts[8], "beam count", 1, MAX_BEAMS)
    if len(parts) < 10 + n:
        raise _Bad(f"{kind} line ends after {len(parts) - 1} fields, before its {n} beams end (truncated)")
    m = _int(parts[9 + n], "remission count", 0, MAX_BEAMS)
    k = 10 + n + m
    tail = 12 if robot else 1
    _size(parts, k + tail, k + tail + 2, kind, f"{n} beams, {m} remissions" + (", poses" if robot else "")
          + " and a stamp")
    ranges = _ranges(parts[9 : 9 + n])
    line = _Line(lineno, kind, parts[k + tail - 1], _num(parts[k + tail - 1], "stamp"), ranges=ranges,
                 header=(start, fov, res, rmax))
    if robot:
        line.pose = tuple(_num(v, "pose value") for v in parts[k : k + 6])
        line.tv, line.rv = _num(parts[k + 6], "tv"), _num(parts[k + 7], "rv")
    return line


def _count_geometry(n: int, fov_deg: float | None) -> tuple[float, float] | None:
    """(angle_min, angle_increment) of a count-only line (FLASER, RLASER); None: unknown."""
    fov = fov_deg if fov_deg is not None else SICK_MODES.get(n)
    if fov is None:
        return None
    rad = math.pi if fov == 180.0 else math.radians(fov)
    if n % 2 == 0:  # CARMEN's old convention: n steps of fov / n from -fov / 2 (180 beams: -90..89 deg)
        return -rad / 2, rad / n
    if n == 1:
        return 0.0, min(rad, MAX_ANGLE_INCREMENT)
    return -rad / 2, rad / (n - 1)  # both ends included


def _header_geometry(header: tuple, n: int) -> tuple[float, float]:
    start, fov, res, _ = header
    if res == 0.0 and fov > 0.0 and n > 1:  # a header without resolution: its fov, both ends included
        res = fov / (n - 1)
    if not 0.0 < abs(res) <= MAX_ANGLE_INCREMENT:
        raise _Bad(f"angular resolution {res:g} rad is outside 0..{MAX_ANGLE_INCREMENT}")
    sweep = (n - 1) * res
    if abs(start) > TWO_PI or abs(sweep) > TWO_PI + 1e-6 or abs(start + sweep) > TWO_PI + 1e-6:
        raise _Bad(f"start angle {start:g} rad and {n} beams of {res:g} rad leave [-2 pi, 2 pi]")
    return start, res


def _interpolate(stamps: np.ndarray, poses: np.ndarray, t: float) -> tuple[float, float, float]:
    """Odometry pose at t (clamped to the stream's ends), theta interpolated on the circle."""
    i = int(np.searchsorted(stamps, t))
    if i <= 0:
        return tuple(float(v) for v in poses[0])
    if i >= len(stamps):
        return tuple(float(v) for v in poses[-1])
    t0, t1 = stamps[i - 1], stamps[i]
    a = 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)
    p0, p1 = poses[i - 1], poses[i]
    return (float(p0[0] + a * (p1[0] - p0[0])), float(p0[1] + a * (p1[1] - p0[1])),
            _wrap(float(p0[2] + a * _wrap(float(p1[2] - p0[2])))))


def _raw_mount(laser: int, params: dict[str, str]) -> tuple[float, float, float]:
    """Mount of a laser whose lines carry no pose, from CARMEN's robot parameters: the front
    laser sits robot_frontlaser_offset ahead facing forward (side and angular offsets where the
    log has them), the rear one robot_rearlaser_offset behind facing back (as CARMEN's
    localizer places them); other lasers at the origin."""
    def param(name: str) -> float:
        try:
            v = float(params.get(name, "0"))
        except ValueError:
            return 0.0
        return v if math.isfinite(v) else 0.0

    if laser == 1:
        return (param("robot_frontlaser_offset"), param("robot_frontlaser_side_offset"),
                param("robot_frontlaser_angular_offset"))
    if laser == 2:
        return (-param("robot_rearlaser_offset"), 0.0, math.pi)
    return (0.0, 0.0, 0.0)


# --------------------------------------------------------------------------- the reader


def read_carmen(path: str | Path, max_seconds: float | None = None, *, fov_deg: float | None = None,
                laser: int | None = None, scan_period: float | None = None,
                raw_mount: tuple[float, float, float] | None = None, strict: bool = False) -> CarmenLog:
    """Read a CARMEN log; ``max_seconds`` keeps only its first seconds of data.

    ``fov_deg``: field of view of count-only laser lines (FLASER, RLASER) whose beam count
    is not a SICK mode, or to override the count's reading (even counts: n steps of fov/n
    from -fov/2; odd counts: n - 1 steps, both ends included). ``laser``: which laser (1
    front, 2 rear, 3, 4; default: the first the log has). ``scan_period``: seconds per scan
    where the stamps are unusable (default 0.2). ``raw_mount``: the laser in base_link for
    RAWLASERn lines (default: from the log's PARAM lines). ``strict``: a bad line is an
    error instead of being skipped.
    """
    path = Path(path)
    if fov_deg is not None and not (math.isfinite(fov_deg) and 0.0 < fov_deg <= 360.0):
        raise ValueError(f"fov_deg must be in (0, 360], got {fov_deg}")
    if laser is not None and laser not in LASER_TYPES:
        raise ValueError(f"laser must be one of {sorted(LASER_TYPES)}, got {laser}")
    if scan_period is not None and not (math.isfinite(scan_period) and scan_period > 0):
        raise ValueError(f"scan_period must be > 0, got {scan_period}")
    period = DEFAULT_SCAN_PERIOD if scan_period is None else float(scan_period)

    items: list[_Line] = []
    bad: dict[str, list[tuple[int, str]]] = {}  # message type ("" for a line that is no message) -> faults
    seen = Counter()                            # laser lines per type, good or bad
    skipped: Counter = Counter()
    params: dict[str, str] = {}
    with _open_text(path) as f:
        for lineno, line in enumerate(f, 1):
            parts = line.split()
            if not parts or parts[0].startswith("#"):
                continue
            kind = parts[0]
            if kind != "ODOM" and kind not in _LASERS:
                if _MESSAGE.match(kind):
                    skipped[kind] += 1
                    if kind == "PARAM" and len(parts) >= 3:
                        params[parts[1]] = parts[2]
                    continue
                reason = f"not a CARMEN message: {line.strip()[:40]!r}"
                if strict:
                    raise LogFormatError(f"{path.name}:{lineno}: {reason}")
                bad.setdefault("", []).append((lineno, reason))
                continue
            if kind != "ODOM":
                seen[kind] += 1
            try:
                items.append(_parse(parts, lineno))
            except _Bad as exc:
                if strict:
                    raise LogFormatError(f"{path.name}:{lineno}: cannot read {kind} line: {exc}") from None
                bad.setdefault(kind, []).append((lineno, f"{kind}: {exc}"))

    # One laser: the one asked for, else the first the log has; of its line types the first present.
    have = {it.kind for it in items if it.kind != "ODOM"} or set(seen)  # no good laser line: the bad ones
    numbers = [laser] if laser is not None else [k for k in LASER_TYPES if any(t in have for t in LASER_TYPES[k])]
    number = numbers[0] if numbers else (laser or 1)
    chosen = next((t for t in LASER_TYPES[number] if t in have), "")
    for t, count in seen.items():
        if t != chosen:
            skipped[t] += count
    faults = sorted(bad.get("", []) + bad.get("ODOM", []) + bad.get(chosen, []))
    items = [it for it in items if it.kind in ("ODOM", chosen)]
    if not items and faults:
        shown = "; ".join(f"line {n}: {r}" for n, r in faults[:3])
        raise LogFormatError(f"{path.name}: no readable line ({len(faults)} bad: {shown})")

    # Geometry and maximum range of the chosen laser.
    max_code = None
    if chosen in _OLD:
        geometry: dict[int, tuple[float, float] | None] = {}
        for it in items:
            if it.kind == chosen and len(it.ranges) not in geometry:
                geometry[len(it.ranges)] = _count_geometry(len(it.ranges), fov_deg)
        if geometry and not any(geometry.values()):
            first = next(it for it in items if it.kind == chosen)
            raise LogFormatError(
                f"{path.name}:{first.lineno}: {chosen} with {len(first.ranges)} beams: the field of view is "
                "not known from the count (SICK modes: 180 or 100 deg at 1, 0.5 or 0.25 deg); "
                "state it: read_carmen(..., fov_deg=...)")
        kept = []
        for it in items:
            if it.kind == chosen and geometry[len(it.ranges)] is None:
                known = sorted(n for n, g in geometry.items() if g)
                reason = f"{chosen}: {len(it.ranges)} beams, a count of unknown field of view (the others have {known})"
                fault = (it.lineno, reason)
                if strict:
                    raise LogFormatError(f"{path.name}:{fault[0]}: {fault[1]}")
                faults.append(fault)
                continue
            kept.append(it)
        items = kept
        max_code = _max_range_code([it.ranges for it in items if it.kind == chosen])
    elif chosen:
        kept = []
        for it in items:
            if it.kind == chosen:
                try:
                    _header_geometry(it.header, len(it.ranges))
                except _Bad as exc:
                    if strict:
                        raise LogFormatError(f"{path.name}:{it.lineno}: {chosen}: {exc}") from None
                    faults.append((it.lineno, f"{chosen}: {exc}"))
                    continue
            kept.append(it)
        items = kept
        if any(not 0.0 < it.header[3] <= MAX_RANGE for it in items if it.kind == chosen):
            max_code = _max_range_code([it.ranges for it in items if it.kind == chosen])
    warnings: list[str] = []

    # Stamps, per stream: across streams a log is only roughly ordered (FR079's laser stamps
    # lag its odometry), within one it is exact.
    streams = [[it for it in items if it.kind == "ODOM"], [it for it in items if it.kind != "ODOM"]]
    why = None
    for name, stream in zip(("ODOM", chosen), streams):
        reason = _unusable([it.value for it in stream])
        if reason and why is None:
            why = f"{name}: {reason}"
    repaired = glitches = 0
    offset = 0.0
    if why:
        for it, t in zip(items, _file_order_stamps([it.kind != "ODOM" for it in items], period)):
            it.stamp = t
        warnings.append(f"{path.name}: stamps unusable ({why}): the log runs in file order, "
                        f"one scan every {period:g} s")
    else:
        drop: set[int] = set()
        for stream in streams:
            for i in _stamp_glitches([it.value for it in stream]):
                it = stream[i]
                drop.add(it.lineno)
                faults.append((it.lineno, f"{it.kind}: stamp {it.text} is off the log's clock (a glitch)"))
        glitches = len(drop)
        if drop and strict:
            first = min(drop)
            raise LogFormatError(f"{path.name}:{first}: stamp off the log's clock (a glitch)")
        if drop:
            items = [it for it in items if it.lineno not in drop]
            streams = [[it for it in s if it.lineno not in drop] for s in streams]
        for stream in streams:
            values, count = _repair_stamps([it.text for it in stream])
            repaired += count
            for it, v in zip(stream, values):
                it.stamp = v
        lo = min((it.stamp for it in items), default=1.0)
        if lo <= 0.0:  # a relative clock: the wire wants stamps > 0
            offset = 1.0 - lo
            for it in items:
                it.stamp += offset
            log.info("%s: the log's clock starts at %g: every stamp shifted by %+g s", path.name, lo, offset)

    faults.sort()
    if faults:
        shown = "; ".join(f"line {n}: {r}" for n, r in faults[:3])
        warnings.insert(0, f"{path.name}: skipped {len(faults)} bad lines ({shown}"
                        f"{'; ...' if len(faults) > 3 else ''})")
    for w in warnings:
        log.warning("%s", w)

    have_odom = bool(streams[0])
    if chosen in _RAW and not have_odom:
        raise LogFormatError(f"{path.name}: {chosen} lines carry no pose and the log has no ODOM lines")
    odom_t = np.array([it.stamp for it in streams[0]], dtype=float)
    odom_p = np.array([it.odom[:3] for it in streams[0]], dtype=float).reshape(-1, 3)
    mount_raw = tuple(float(v) for v in raw_mount) if raw_mount is not None else _raw_mount(number, params)

    records: list = []
    seq = 0
    t0 = min((it.stamp for it in items), default=0.0)
    for it in items:
        stamp = it.stamp
        if max_seconds is not None and stamp - t0 > max_seconds:
            break
        written = it.value
        if it.kind == "ODOM":
            x, y, th, tv, rv = it.odom
            records.append(OdomRecord(stamp, written, x, y, th, tv, rv, it.lineno))
            continue
        ranges, tv, rv = it.ranges, it.tv, it.rv
        if it.kind in _OLD:
            amin, inc = _count_geometry(len(ranges), fov_deg)
            rmax = _below(max_code) if max_code is not None else DEFAULT_RANGE_MAX
        else:
            amin, inc = _header_geometry(it.header, len(ranges))
            r = it.header[3]
            rmax = _below(r) if 0.0 < r <= MAX_RANGE else (
                _below(max_code) if max_code is not None else DEFAULT_RANGE_MAX)
        if it.pose is not None:
            laser_pose, robot = tuple(it.pose[:3]), tuple(it.pose[3:6])
            mount = _mount_from(laser_pose, robot)
        else:
            robot = _interpolate(odom_t, odom_p, stamp)
            mount = mount_raw
            laser_pose = _compose(robot, mount)
        # ROS carries a scan's angles as float32 (1e-7 rad); the log's text has 1e-6 rad. Kept at
        # float32, a log and the same log as a ROS bag are one input, bit for bit: loop decisions
        # are thresholds, and a 1e-7 rad difference tips some of them over a long log.
        amin, inc = float(np.float32(amin)), float(np.float32(inc))
        if not have_odom:
            records.append(OdomRecord(stamp, written, *robot, tv, rv, it.lineno))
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
                laser=laser_pose,
                mount=mount,
                line=it.lineno,
                kind=it.kind,
            )
        )
        seq += 1
    return CarmenLog(path, records, repaired, not have_odom, laser_type=chosen, skipped_types=dict(skipped),
                     bad_lines=len(faults), bad_line_samples=faults[:SAMPLES], stamp_glitches=glitches,
                     stamp_offset=offset, file_order=bool(why), scan_period=period if why else None,
                     max_range_code=max_code, params=params, warnings=warnings)


def iter_scans(log: CarmenLog) -> Iterator[ScanRecord]:
    return (r for r in log.records if isinstance(r, ScanRecord))
