"""Message models. Units are SI throughout: metres, radians, seconds.

Every model is frozen and forbids unknown fields, so a typo on the sender side
fails loudly instead of being silently dropped. Every float must be finite:
one NaN in a factor graph poisons the whole solution, so it is stopped here.

Array fields are numpy arrays validated with vectorised checks (no per-element
Python). Stored arrays are read-only; inputs that could still be mutated by
the caller are copied, immutable ones (e.g. views on a received bytes payload)
are kept zero-copy.
"""

from __future__ import annotations

import math
import time
from typing import Annotated, Any, Literal, Optional

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    PlainSerializer,
    PlainValidator,
    ValidationError,
    ValidationInfo,
    WithJsonSchema,
    model_validator,
)

from proto.errors import KNOWN_ERROR_CODES, ValidationFailed
from proto.names import validate_name

__all__ = [
    "MAX_BEAMS",
    "MAX_TRAJECTORY",
    "MAX_STAMP",
    "KNOWN_ERROR_CODES",
    "MAX_SWEEP_LINES",
    "MAX_SWEEP_POINTS",
    "MAX_SWEEP_SECONDS",
    "Pose2D",
    "Pose3D",
    "LaserScan2D",
    "SpinningSweep",
    "Odometry2D",
    "PoseEstimate2D",
    "Transform2D",
    "Trajectory2D",
    "ScanAck",
    "ErrorReply",
    "RobotStatus",
    "ServiceStatus",
    "PoseQuery",
    "parse_pose_query",
    "RelocalizeQuery",
    "RelocalizeResult2D",
    "parse_relocalize_query",
    "LineLaserScanner",
    "TurntableFrame",
    "TraversabilityMap",
    "GRID_CODES",
    "PlanQuery",
    "Path2D",
    "ExploreTarget",
    "MapQuery",
    "parse_plan_query",
    "parse_map_query",
]

MAX_BEAMS = 8192
MAX_TRAJECTORY = 2_000_000
MAX_SWEEP_LINES = 4096
MAX_SWEEP_POINTS = 2_000_000  # beams of one sweep (L * B); 8 MB of float32
MAX_SWEEP_SECONDS = 10.0  # first to last scanline; a real half revolution takes ~1.4 s
TWO_PI = 2.0 * math.pi
FOV_SLACK = 1e-6  # drivers often report n = 2pi/inc + 1 beams; allow the rounding
MAX_ANGLE_INCREMENT = 0.2
MAX_RANGE = 1000.0
MAX_INT = 2**63 - 1  # keep counters representable as int64 for non-Python peers
# Input stamps above this (year 2286 in UNIX seconds) are a unit mistake (ms, ns) or garbage:
# at 1e18 s a float64 cannot tell two scans a microsecond apart.
MAX_STAMP = 1e10


# --------------------------------------------------------------------------- scalars

Finite = Annotated[float, Field(allow_inf_nan=False)]
Count = Annotated[int, Field(ge=0, le=MAX_INT)]


def _named(what: str):
    return Annotated[str, AfterValidator(lambda v: validate_name(v, what))]


RobotName = _named("robot")
FrameName = _named("frame_id")
CodeName = _named("error code")

# --------------------------------------------------------------------------- arrays


def _is_immutable(a: np.ndarray) -> bool:
    """True if nobody can write through ``a`` or any array it views."""
    base: Any = a
    while isinstance(base, np.ndarray):
        if base.flags.writeable:
            return False
        base = base.base
    return base is None or isinstance(base, bytes)


# Validation context used by proto.wire.decode: on the wire, arrays must come
# from binary descriptors; a JSON list there is a non-canonical encoding.
WIRE_CONTEXT: dict[str, bool] = {"wire": True}


def _coerce(v: Any, dtype: np.dtype, what: str, info: ValidationInfo) -> np.ndarray:
    """Numeric input -> C-contiguous read-only array of ``dtype``."""
    ctx = info.context
    if isinstance(ctx, dict) and ctx.get("wire") and not isinstance(v, np.ndarray):
        raise ValueError(f"{what} must be a binary array on the wire, not JSON")
    try:
        a = v if isinstance(v, np.ndarray) else np.asarray(v)
    except Exception as exc:  # ragged lists etc.; pydantic only catches ValueError
        raise ValueError(f"{what} is not a numeric array: {exc}") from None
    if a.dtype.kind not in "iuf":
        raise ValueError(f"{what} must be numeric, got dtype {a.dtype}")
    if type(a) is np.ndarray and a.dtype == dtype and a.flags.c_contiguous and _is_immutable(a):
        return a
    with np.errstate(over="ignore", invalid="ignore"):  # overflow -> inf, caught by caller
        a = np.array(a, dtype=dtype, order="C", copy=True)
    a.flags.writeable = False
    return a


def _require_finite(a: np.ndarray, what: str) -> None:
    if not np.isfinite(a).all():
        raise ValueError(f"{what} contains NaN or inf")


def _ranges(v: Any, info: ValidationInfo) -> np.ndarray:
    a = _coerce(v, np.dtype(np.float32), "ranges", info)
    if a.ndim != 1:
        raise ValueError(f"ranges must be 1-D, got shape {a.shape}")
    if not 1 <= a.size <= MAX_BEAMS:
        raise ValueError(f"ranges must have 1..{MAX_BEAMS} beams, got {a.size}")
    _require_finite(a, "ranges")  # also catches float64 values beyond float32 range
    if (a < 0).any():
        raise ValueError("ranges must be >= 0")
    return a


def _covariance(v: Any, info: ValidationInfo) -> np.ndarray:
    a = _coerce(v, np.dtype(np.float64), "covariance", info)
    if a.shape != (3, 3):
        raise ValueError(f"covariance must be 3x3, got shape {a.shape}")
    _require_finite(a, "covariance")
    scale = float(np.abs(a).max())
    if float(np.abs(a - a.T).max()) > 1e-9 * scale:
        raise ValueError("covariance is not symmetric")
    # Tolerance scales with magnitude (floor 1e-12): eigvalsh round-off on a
    # singular but PSD matrix grows with its entries.
    if float(np.linalg.eigvalsh(a).min()) < -1e-12 * max(1.0, scale):
        raise ValueError("covariance is not positive semi-definite")
    if not np.array_equal(a, a.T):
        # exact symmetry: solvers (gtsam) may assert on it
        a = (a + a.T) * 0.5
        a.flags.writeable = False
    return a


def _stamps(v: Any, info: ValidationInfo) -> np.ndarray:
    a = _coerce(v, np.dtype(np.float64), "stamps", info)
    if a.ndim != 1:
        raise ValueError(f"stamps must be 1-D, got shape {a.shape}")
    if a.size > MAX_TRAJECTORY:
        raise ValueError(f"trajectory longer than {MAX_TRAJECTORY}: {a.size}")
    _require_finite(a, "stamps")
    if a.size > 1 and (np.diff(a) < 0).any():
        raise ValueError("stamps must be non-decreasing")
    return a


def _poses(v: Any, info: ValidationInfo) -> np.ndarray:
    a = _coerce(v, np.dtype(np.float64), "poses", info)
    if a.size == 0 and a.shape != (0, 3):  # allow [] for an empty trajectory
        a = a.reshape(0, 3)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"poses must have shape (N, 3) [x, y, theta], got {a.shape}")
    if a.shape[0] > MAX_TRAJECTORY:
        raise ValueError(f"trajectory longer than {MAX_TRAJECTORY}: {a.shape[0]}")
    _require_finite(a, "poses")
    return a


def _line_vector(v: Any, info: ValidationInfo, what: str) -> np.ndarray:
    a = _coerce(v, np.dtype(np.float64), what, info)
    if a.ndim != 1:
        raise ValueError(f"{what} must be 1-D, got shape {a.shape}")
    if not 1 <= a.size <= MAX_SWEEP_LINES:
        raise ValueError(f"{what} must have 1..{MAX_SWEEP_LINES} scanlines, got {a.size}")
    _require_finite(a, what)
    return a


def _line_angles(v: Any, info: ValidationInfo) -> np.ndarray:
    return _line_vector(v, info, "line_angles")


def _line_stamps(v: Any, info: ValidationInfo) -> np.ndarray:
    a = _line_vector(v, info, "line_stamps")
    if a.size > 1 and (np.diff(a) < 0).any():
        raise ValueError("line_stamps must be non-decreasing")
    return a


def _sweep_ranges(v: Any, info: ValidationInfo) -> np.ndarray:
    a = _coerce(v, np.dtype(np.float32), "ranges", info)
    if a.ndim != 2:
        raise ValueError(f"ranges must be 2-D (scanlines, beams), got shape {a.shape}")
    lines, beams = a.shape
    if not 1 <= lines <= MAX_SWEEP_LINES:
        raise ValueError(f"ranges must have 1..{MAX_SWEEP_LINES} scanlines, got {lines}")
    if not 1 <= beams <= MAX_BEAMS:
        raise ValueError(f"ranges must have 1..{MAX_BEAMS} beams, got {beams}")
    if a.size > MAX_SWEEP_POINTS:
        raise ValueError(f"ranges has {a.size} beams in all, more than MAX_SWEEP_POINTS ({MAX_SWEEP_POINTS})")
    _require_finite(a, "ranges")
    if (a < 0).any():
        raise ValueError("ranges must be >= 0")
    return a


def _array_type(fn, schema: dict):
    # model_dump(mode="json") / model_json_schema() need a list view; the binary
    # wire format (proto.wire) never uses it.
    return Annotated[
        np.ndarray,
        PlainValidator(fn),
        PlainSerializer(lambda a: a.tolist(), when_used="json"),
        WithJsonSchema(schema),
    ]


_NUMS = {"type": "array", "items": {"type": "number"}}
Ranges = _array_type(_ranges, _NUMS)
Covariance = _array_type(_covariance, {"type": "array", "items": _NUMS})
Stamps = _array_type(_stamps, _NUMS)
Poses = _array_type(_poses, {"type": "array", "items": _NUMS})
LineAngles = _array_type(_line_angles, _NUMS)
LineStamps = _array_type(_line_stamps, _NUMS)
SweepRanges = _array_type(_sweep_ranges, {"type": "array", "items": _NUMS})

# --------------------------------------------------------------------------- base


def _frozen_value(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        # not the bytes: -0.0 == 0.0 but their bytes differ, and hash must follow __eq__
        return (v.dtype.str, v.shape)
    if isinstance(v, dict):
        return tuple(sorted((k, _frozen_value(x)) for k, x in v.items()))
    if isinstance(v, (list, tuple)):
        return tuple(_frozen_value(x) for x in v)
    return v


def _values_equal(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.shape == b.shape
            and a.dtype == b.dtype
            and bool(np.array_equal(a, b))
        )
    return a == b


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, arbitrary_types_allowed=True)

    # pydantic's default __eq__/__hash__ choke on ndarray fields (ambiguous
    # truth value / unhashable); compare arrays by dtype, shape and content.
    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(
            _values_equal(getattr(self, f), getattr(other, f)) for f in type(self).model_fields
        )

    def __hash__(self) -> int:
        fields = tuple(_frozen_value(getattr(self, f)) for f in type(self).model_fields)
        return hash((type(self).__name__,) + fields)


class _PoseLike:
    # no annotations here: pydantic would try to turn them into fields
    def as_array(self) -> np.ndarray:
        """[x, y, theta] as float64."""
        return np.array([self.x, self.y, self.theta], dtype=np.float64)


_STAMP = "Time in seconds (sender's clock, e.g. UNIX epoch or log time); > 0"

# --------------------------------------------------------------------------- models


class Pose2D(_PoseLike, _Model):
    x: Finite = Field(0.0, description="metres")
    y: Finite = Field(0.0, description="metres")
    theta: Finite = Field(0.0, description="heading in radians; not normalised")


def _rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rz(yaw) @ Ry(pitch) @ Rx(roll) (ROS fixed-axis roll, pitch, yaw)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


class Pose3D(_Model):
    """A rigid transform: position in metres, orientation as ROS roll, pitch, yaw (radians)."""

    x: Finite = Field(0.0, description="metres")
    y: Finite = Field(0.0, description="metres")
    z: Finite = Field(0.0, description="metres")
    roll: Finite = Field(0.0, description="radians, about x (applied first)")
    pitch: Finite = Field(0.0, description="radians, about y")
    yaw: Finite = Field(0.0, description="radians, about z (applied last): R = Rz(yaw) Ry(pitch) Rx(roll)")

    def rotation(self) -> np.ndarray:
        """3x3 float64 rotation R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
        return _rotation(self.roll, self.pitch, self.yaw)

    def matrix(self) -> np.ndarray:
        """4x4 float64 homogeneous transform (child frame -> parent frame)."""
        m = np.eye(4)
        m[:3, :3] = self.rotation()
        m[:3, 3] = (self.x, self.y, self.z)
        return m


class _Beams:
    """Beam rules shared by every fan of a 2D laser (LaserScan2D, SpinningSweep).

    The beams are the last axis of ``ranges``. No annotations here: pydantic
    would turn them into fields; each model declares the fields and calls
    ``_check_beams`` from its own model validator.
    """

    def _check_beams(self) -> None:
        if self.range_max <= self.range_min:
            raise ValueError("range_max must be > range_min")
        sweep = (self.ranges.shape[-1] - 1) * self.angle_increment
        if abs(sweep) > TWO_PI + FOV_SLACK:
            raise ValueError(f"field of view {abs(sweep):.6f} rad exceeds 2*pi")
        if abs(self.angle_min + sweep) > TWO_PI + FOV_SLACK:
            raise ValueError("last beam angle is outside [-2*pi, 2*pi]")

    def beam_angles(self) -> np.ndarray:
        """Beam angles in the sensor frame, radians (float64)."""
        n = self.ranges.shape[-1]
        return self.angle_min + np.arange(n, dtype=np.float64) * self.angle_increment

    def valid_mask(self) -> np.ndarray:
        """Beams with a real return: range_min <= r <= range_max and r > 0.

        r == 0 is excluded even when range_min == 0: many drivers use 0 for
        "no echo", and a zero-length beam carries no geometry anyway.
        """
        r = self.ranges
        return (r >= self.range_min) & (r <= self.range_max) & (r > 0)


def _angle_increment(v: float) -> float:
    if not 0.0 < abs(v) <= MAX_ANGLE_INCREMENT:
        raise ValueError(f"angle_increment must satisfy 0 < |inc| <= {MAX_ANGLE_INCREMENT}")
    return v


# Field declarations of a beam fan, shared so both models keep the same rules.
AngleIncrement = Annotated[float, Field(allow_inf_nan=False), AfterValidator(_angle_increment)]
_INCREMENT_DOC = f"radians between beams; 0 < |inc| <= {MAX_ANGLE_INCREMENT}, sign = sweep direction"


def _angle_min_field():
    return Field(ge=-TWO_PI, le=TWO_PI, description="angle of beam 0, radians")


def _range_min_field():
    return Field(ge=0, description="metres")


def _range_max_field():
    return Field(gt=0, le=MAX_RANGE, description="metres; > range_min")


class LaserScan2D(_Beams, _Model):
    stamp: Finite = Field(gt=0, le=MAX_STAMP, description=_STAMP)
    seq: Count = Field(description="sender's scan counter, echoed in ScanAck.seq")
    frame_id: FrameName = Field("laser", description="sensor frame name")
    mount: Pose2D = Field(default_factory=Pose2D, description="sensor pose in base_link (m, rad)")
    angle_min: Finite = _angle_min_field()
    angle_increment: AngleIncrement = Field(description=_INCREMENT_DOC)
    range_min: Finite = _range_min_field()
    range_max: Finite = _range_max_field()
    ranges: Ranges = Field(
        description="metres, float32, 1..MAX_BEAMS beams, finite and >= 0; values "
        "outside [range_min, range_max] mean 'no return'"
    )
    odom: Optional[Pose2D] = Field(
        None,
        description="robot odometry pose at this scan's stamp, when the driver knows it "
        "(CARMEN FLASER/ROBOTLASER1 lines, a tf lookup); otherwise the service interpolates "
        "the odometry stream",
    )

    @model_validator(mode="after")
    def _check_geometry(self) -> "LaserScan2D":
        self._check_beams()
        return self

    def angles(self) -> np.ndarray:
        """Beam angles in the sensor frame, radians (float64)."""
        return self.beam_angles()


class SpinningSweep(_Beams, _Model):
    """One half revolution of a 2D laser spinning about its mount's x axis: a full 3D sweep.

    Point of scanline i, beam j, in base_link at the scanline's time::

        mount.matrix() @ Rx(line_angles[i]) @ laser.matrix() @ [r cos a_j, r sin a_j, 0, 1]

    with r = ranges[i, j] and a_j = angle_min + j * angle_increment. The robot
    moves during a sweep: undoing that motion (with line_stamps) is the receiver's job.
    """

    stamp: Finite = Field(gt=0, le=MAX_STAMP, description=_STAMP + "; of the last scanline")
    seq: Count = Field(description="sender's sweep counter")
    frame_id: FrameName = Field("spin_laser", description="sensor frame name")
    mount: Pose3D = Field(description="spin frame in base_link; the spin axis is its x axis")
    laser: Pose3D = Field(
        default_factory=Pose3D, description="laser frame in the rotating frame at encoder angle 0"
    )
    angle_min: Finite = _angle_min_field()
    angle_increment: AngleIncrement = Field(description=_INCREMENT_DOC)
    range_min: Finite = _range_min_field()
    range_max: Finite = _range_max_field()
    line_angles: LineAngles = Field(
        description="(L,) float64 encoder angle of each scanline, radians (may wrap)"
    )
    line_stamps: LineStamps = Field(
        description=f"(L,) float64 time of each scanline, seconds; non-decreasing, <= stamp, "
        f"within {MAX_SWEEP_SECONDS:g} s of stamp"
    )
    ranges: SweepRanges = Field(
        description=f"(L, B) float32 metres, finite and >= 0; 1 <= L <= {MAX_SWEEP_LINES}, "
        f"1 <= B <= MAX_BEAMS, L*B <= {MAX_SWEEP_POINTS}; values outside [range_min, range_max] "
        "mean 'no return'"
    )

    @model_validator(mode="after")
    def _check_sweep(self) -> "SpinningSweep":
        lines = self.ranges.shape[0]
        if self.line_angles.size != lines or self.line_stamps.size != lines:
            raise ValueError(
                f"{lines} scanlines of ranges but {self.line_angles.size} line_angles "
                f"and {self.line_stamps.size} line_stamps"
            )
        if self.line_stamps[-1] > self.stamp:
            raise ValueError("line_stamps must be <= stamp (the time of the last scanline)")
        if self.stamp - self.line_stamps[0] > MAX_SWEEP_SECONDS:
            raise ValueError(f"sweep spans more than {MAX_SWEEP_SECONDS:g} s (stamp - line_stamps[0])")
        self._check_beams()
        return self

    @property
    def lines(self) -> int:
        return int(self.ranges.shape[0])

    @property
    def beams(self) -> int:
        return int(self.ranges.shape[1])


class Odometry2D(_PoseLike, _Model):
    stamp: Finite = Field(gt=0, le=MAX_STAMP, description=_STAMP)
    x: Finite = Field(description="metres, odometry frame")
    y: Finite = Field(description="metres, odometry frame")
    theta: Finite = Field(description="radians, odometry frame")
    covariance: Optional[Covariance] = Field(
        None, description="3x3 [x, y, theta] covariance (m^2, rad^2); symmetric PSD"
    )
    vx: Optional[Finite] = Field(None, description="m/s, base_link")
    vy: Optional[Finite] = Field(None, description="m/s, base_link")
    omega: Optional[Finite] = Field(None, description="rad/s")


class PoseEstimate2D(_PoseLike, _Model):
    stamp: Finite = Field(gt=0, description=_STAMP)
    x: Finite = Field(description="metres, in frame_id")
    y: Finite = Field(description="metres, in frame_id")
    theta: Finite = Field(description="radians, in frame_id")
    covariance: Covariance = Field(description="3x3 [x, y, theta] covariance (m^2, rad^2); symmetric PSD")
    frame_id: FrameName = "map"
    child_frame_id: FrameName = "base_link"
    source: Literal["fused", "graph", "odometry", "relocalize"] = Field(
        description="graph: optimised keyframe; fused: graph + odometry since; odometry: no graph yet; "
                    "relocalize: found by a search of the saved map"
    )


class Transform2D(_PoseLike, _Model):
    """A planar transform between two REP-105 frames: a point p in ``child_frame_id``
    coordinates is R(theta) p + (x, y) in ``frame_id`` coordinates.

    The service publishes map -> odom (the correction the graph makes to the robot's own
    odometry), as a ROS localization node does, so odometry-frame consumers can be lifted
    into the map: T_map_base = T_map_odom * T_odom_base."""

    stamp: Finite = Field(gt=0, description=_STAMP)
    x: Finite = Field(description="metres, in frame_id")
    y: Finite = Field(description="metres, in frame_id")
    theta: Finite = Field(description="radians")
    frame_id: FrameName = "map"
    child_frame_id: FrameName = "odom"


class Trajectory2D(_Model):
    robot: RobotName
    frame_id: FrameName = "map"
    stamps: Stamps = Field(description="seconds, float64, finite, non-decreasing")
    poses: Poses = Field(description="(N, 3) float64 rows of [x m, y m, theta rad]")

    @model_validator(mode="after")
    def _check_lengths(self) -> "Trajectory2D":
        if self.stamps.shape[0] != self.poses.shape[0]:
            raise ValueError(f"{self.stamps.shape[0]} stamps but {self.poses.shape[0]} poses")
        return self

    def __len__(self) -> int:
        return int(self.stamps.shape[0])


class ScanAck(_Model):
    seq: Count = Field(description="LaserScan2D.seq being acknowledged")
    stamp: Finite = Field(gt=0, description="LaserScan2D.stamp being acknowledged, seconds")
    accepted: bool = Field(description="False if the scan was dropped or rejected")
    pose: Optional[PoseEstimate2D] = Field(None, description="estimate at the scan stamp, if any")
    processing_ms: Finite = Field(ge=0, description="service-side processing time, milliseconds")


_MAX_MESSAGE = 2000
_MAX_KEY = 1024


class ErrorReply(_Model):
    code: CodeName = Field(description="machine-readable cause; see KNOWN_ERROR_CODES")
    message: str = Field(max_length=_MAX_MESSAGE, description="human-readable detail")
    key: str = Field("", max_length=_MAX_KEY, description="key expression the bad input arrived on")
    stamp: Finite = Field(ge=0, description="wall-clock time the reply was generated, UNIX seconds")
    seq: Optional[Count] = Field(None, description="seq of the offending scan, if known")

    @classmethod
    def make(cls, code: str, message: str, key: str = "", seq: Optional[int] = None) -> "ErrorReply":
        """Build a reply now, truncating text that a peer may have made arbitrarily long."""
        if len(message) > _MAX_MESSAGE:
            message = message[: _MAX_MESSAGE - 3] + "..."
        if len(key) > _MAX_KEY:
            key = key[: _MAX_KEY - 3] + "..."
        return cls(code=code, message=message, key=key, stamp=time.time(), seq=seq)

    @classmethod
    def from_exception(cls, exc: BaseException, key: str = "", seq: Optional[int] = None) -> "ErrorReply":
        """ProtoErrors carry their own code; anything else is "internal"."""
        return cls.make(getattr(exc, "code", "internal"), str(exc) or type(exc).__name__, key, seq)


class RobotStatus(_Model):
    name: RobotName
    odom_received: Count = 0
    odom_rejected: Count = 0
    scans_received: Count = 0
    scans_processed: Count = 0
    scans_rejected: Count = 0
    keyframes: Count = 0
    loop_closures_accepted: Count = 0
    loop_closures_rejected: Count = 0
    queue_depth: Count = 0
    last_stamp: Optional[Finite] = Field(None, description="stamp of the newest input, seconds")
    last_scan_stamp: Optional[Finite] = Field(
        None, description="stamp of the newest processed scan (stored, with --data-dir): a resuming robot "
                          "sends what comes after it")
    restoring: bool = Field(False, description="still loading its stored map: counters not final yet")
    mode: Literal["mapping", "localization"] = Field("mapping", description="localization: on a saved map")
    loop_closures_pending: Count = Field(0, description="verified, waiting for a consistent second one")
    loop_precision: Optional[Finite] = Field(
        None, ge=0, le=1, description="share of accepted loop closures the current solution violates by no more "
                                      "than 20 cm and 1 deg (None: no loops yet)")
    loop_closures_violated: Count = 0
    localized: bool = Field(False, description="localization mode: the robot has a fix on the map")
    relocalizations: Count = Field(0, description="localization mode: fixes found by searching the map")
    degenerate_scans: Count = Field(0, description="scans (sweeps) whose match left a direction to odometry "
                                                   "(a corridor): their factor's covariance is wide along it")
    sparse_scans: Count = Field(0, description="scans (sweeps) with returns on fewer than half of their beams")
    errors_by_code: dict[CodeName, Count] = Field(default_factory=dict)


class ServiceStatus(_Model):
    version: str = Field(min_length=1, max_length=64)
    uptime_s: Finite = Field(ge=0, description="seconds since service start")
    robots: list[RobotStatus] = Field(default_factory=list)
    unattributed_errors: dict[CodeName, Count] = Field(
        default_factory=dict, description="refused input no robot's status counts, by code: keys naming no "
                                          "valid robot (no errors key to answer on), robots not created yet")


class PoseQuery(_Model):
    stamp: Optional[Finite] = Field(None, gt=0, description="seconds; None = latest pose")

    def to_parameters(self) -> str:
        """Selector parameter string for a get(); repr() round-trips the float exactly."""
        return "" if self.stamp is None else f"stamp={self.stamp!r}"


def parse_pose_query(parameters: str) -> PoseQuery:
    """Parse selector parameters ("stamp=976052883.08", "" = latest).

    Accepts ';' (zenoh >= 0.10) and '&' as separators. Unknown or repeated
    parameters raise ValidationFailed rather than being ignored: a typo like
    "stmap=..." must not silently return the latest pose.
    """
    return _parse_parameters(PoseQuery, parameters)


class RelocalizeQuery(_Model):
    """Where to search: nothing = the whole map; x, y, theta (+ sigmas) = a start prior."""

    x: Optional[Finite] = None
    y: Optional[Finite] = None
    theta: Optional[Finite] = None
    sigma_xy: Finite = Field(1.0, gt=0, le=1e3, description="m, of the prior")
    sigma_theta: Finite = Field(0.35, gt=0, le=10.0, description="rad, of the prior")

    @model_validator(mode="after")
    def _all_or_none(self) -> "RelocalizeQuery":
        given = [v is not None for v in (self.x, self.y, self.theta)]
        if any(given) and not all(given):
            raise ValueError("give x, y and theta together (or none of them: the whole map)")
        return self

    @property
    def hint(self):
        return None if self.x is None else (self.x, self.y, self.theta)

    def to_parameters(self) -> str:
        if self.x is None:
            return ""
        return (f"x={self.x!r};y={self.y!r};theta={self.theta!r};sigma_xy={self.sigma_xy!r};"
                f"sigma_theta={self.sigma_theta!r}")


class RelocalizeResult2D(_Model):
    success: bool
    pose: Optional[PoseEstimate2D] = Field(None, description="the pose found (map frame), when success")
    score: Finite = Field(ge=0, description="how well the scan fits the map there, 0..1")
    confidence: Finite = Field(ge=0, le=1, description="how clearly it beats the next distinct place")
    reason: str = Field(max_length=_MAX_MESSAGE, description='"ok" or why it failed')
    seconds: Finite = Field(ge=0, description="search time")
    candidates: Count = 0


def _parse_parameters(model: type, parameters: str):
    """A query's "a=..;b=.." (or "&"-separated) parameters as ``model``; strict: unknown,
    empty or repeated names are refused (names starting with "_" are zenoh's own)."""
    what = model.__name__
    if not isinstance(parameters, str):
        raise ValidationFailed(f"invalid {what}: parameters must be str")
    fields: dict[str, str] = {}
    for item in parameters.removeprefix("?").replace("&", ";").split(";"):
        if not item:
            continue
        name, eq, value = item.partition("=")
        if name.startswith("_"):
            continue
        if name not in model.model_fields:
            raise ValidationFailed(f"invalid {what}: unknown parameter {name[:64]!r}",
                                   [(name[:64], "unknown parameter")])
        if not eq or not value.strip():
            raise ValidationFailed(f"invalid {what}: {name} needs a value", [(name, "missing value")])
        if name in fields:
            raise ValidationFailed(f"invalid {what}: {name} given twice", [(name, "repeated")])
        fields[name] = value.strip()
    try:
        return model.model_validate(fields)
    except ValidationError as exc:
        raise ValidationFailed.from_pydantic(exc, what) from None


def parse_relocalize_query(parameters: str) -> RelocalizeQuery:
    """Parse "x=..;y=..;theta=..[;sigma_xy=..;sigma_theta=..]" ("" = the whole map); strict."""
    return _parse_parameters(RelocalizeQuery, parameters)

# --------------------------------------------------------------------------- line-laser turntable scanner

MAX_IMAGE_SIDE = 4096
MAX_STRIPE_ROWS = 8192
MAX_GRID_SIDE = 4096
MAX_PATH = 100_000


def _bytes_array(v: Any, info: ValidationInfo, what: str) -> np.ndarray:
    """uint8 array; a JSON list of integers 0..255 is accepted off the wire (logs, schema)."""
    ctx = info.context
    if isinstance(ctx, dict) and ctx.get("wire") and not isinstance(v, np.ndarray):
        raise ValueError(f"{what} must be a binary array on the wire, not JSON")
    if isinstance(v, np.ndarray):
        a = v
    else:
        try:
            a = np.asarray(v)
        except Exception as exc:
            raise ValueError(f"{what} is not an array: {exc}") from None
        if a.dtype.kind in "iu" and a.size and (a.min() < 0 or a.max() > 255):
            raise ValueError(f"{what} values must be 0..255")
        if a.dtype.kind in "iu":
            a = a.astype(np.uint8)
    if a.dtype != np.uint8:
        raise ValueError(f"{what} must be uint8, got dtype {a.dtype}")
    return a


def _image(v: Any, info: ValidationInfo) -> np.ndarray:
    a = _bytes_array(v, info, "image")
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3)):
        raise ValueError(f"image must be (H, W) or (H, W, 3), got shape {a.shape}")
    if not (1 <= a.shape[0] <= MAX_IMAGE_SIDE and 1 <= a.shape[1] <= MAX_IMAGE_SIDE):
        raise ValueError(f"image sides must be 1..{MAX_IMAGE_SIDE}, got {a.shape[:2]}")
    if not (a.flags.c_contiguous and _is_immutable(a)):
        a = np.array(a, dtype=np.uint8, order="C", copy=True)
        a.flags.writeable = False
    return a


def _float_vector(name: str, max_len: int, lo: float | None = None):
    def check(v: Any, info: ValidationInfo) -> np.ndarray:
        a = _coerce(v, np.dtype(np.float32), name, info)
        if a.ndim != 1 or a.size > max_len:
            raise ValueError(f"{name} must be 1-D with at most {max_len} values, got shape {a.shape}")
        _require_finite(a, name)
        if lo is not None and (a < lo).any():
            raise ValueError(f"{name} must be >= {lo}")
        return a
    return check


def _codes(v: Any, info: ValidationInfo) -> np.ndarray:
    a = _bytes_array(v, info, "cells")
    if a.ndim != 2:
        raise ValueError(f"cells must be a 2-D uint8 array, got {a.dtype} {a.shape}")
    if not (a.shape[0] <= MAX_GRID_SIDE and a.shape[1] <= MAX_GRID_SIDE):
        raise ValueError(f"grid sides must be <= {MAX_GRID_SIDE}")
    if not (a.flags.c_contiguous and _is_immutable(a)):
        a = np.array(a, dtype=np.uint8, order="C", copy=True)
        a.flags.writeable = False
    return a


def _points2(v: Any, info: ValidationInfo) -> np.ndarray:
    a = _coerce(v, np.dtype(np.float64), "points", info)
    if a.size == 0:
        a = a.reshape(0, 2)
    if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] > MAX_PATH:
        raise ValueError(f"points must have shape (K, 2), K <= {MAX_PATH}, got {a.shape}")
    _require_finite(a, "points")
    return a


Image = _array_type(_image, _NUMS)
Cells = _array_type(_codes, {"type": "array", "items": _NUMS})
Points2 = _array_type(_points2, {"type": "array", "items": _NUMS})
StripeRows = _array_type(_float_vector("stripe_rows", MAX_STRIPE_ROWS, 0.0), _NUMS)
StripeColumns = _array_type(_float_vector("stripe_columns", MAX_STRIPE_ROWS), _NUMS)
StripePeaks = _array_type(_float_vector("stripe_peaks", MAX_STRIPE_ROWS, 0.0), _NUMS)


class LineLaserScanner(_Model):
    """A camera and a line laser on a boom (Project 88), the seed's angle-linear camera model:
    image rows run along the stripe, columns across it (see frontends/triangulation.py)."""

    pu: int = Field(972, ge=2, le=MAX_IMAGE_SIDE, description="image columns (across the stripe)")
    pv: int = Field(1296, ge=2, le=MAX_IMAGE_SIDE, description="image rows (along the stripe)")
    qu: Finite = Field(math.radians(47.0), gt=0, lt=math.pi, description="field of view across, rad")
    qv: Finite = Field(math.radians(62.2), gt=0, lt=math.pi, description="field of view along, rad")
    boom: Finite = Field(0.175, gt=0, le=10.0, description="camera to laser, m")
    laser_angle: Finite = Field(math.radians(65.0), gt=0, lt=math.pi, description="laser to baseline, rad")
    mount_height: Finite = Field(0.13, ge=0, le=10.0, description="camera centre above the floor, m")
    laser_colour: Literal["red", "green", "blue"] = "red"


class TurntableFrame(_Model):
    """One turntable step: the stripe the robot extracted itself, or the camera image.

    A 360-deg scan is the frames sharing ``scan_id``; it is complete with the frame whose
    ``step`` is ``steps - 1`` (or when a frame of the next scan arrives).
    """

    stamp: Finite = Field(gt=0, le=MAX_STAMP, description=_STAMP)
    seq: Count = Field(description="sender's frame counter, echoed in ScanAck.seq")
    frame_id: FrameName = Field("turntable_camera", description="sensor frame name")
    scan_id: Count = Field(description="which 360-deg scan this frame belongs to (increasing)")
    step: Count = Field(description="this frame's index within its scan")
    steps: int = Field(ge=1, le=100_000, description="frames in the scan")
    turntable_angle: Finite = Field(ge=-4 * math.pi, le=4 * math.pi, description="rad; 0 = looking forward")
    scanner: LineLaserScanner = Field(default_factory=LineLaserScanner)
    stripe_rows: Optional[StripeRows] = Field(None, description="image rows of the stripe samples (float32)")
    stripe_columns: Optional[StripeColumns] = Field(
        None, description="sub-pixel stripe column per row; negative: no stripe in that row")
    stripe_peaks: Optional[StripePeaks] = Field(None, description="laser response per row (0..255 scale)")
    image: Optional[Image] = Field(None, description="uint8 (pv, pu[, 3]) camera image instead of stripes")

    @model_validator(mode="after")
    def _one_payload(self) -> "TurntableFrame":
        stripes = (self.stripe_rows, self.stripe_columns, self.stripe_peaks)
        given = [x is not None for x in stripes]
        if self.image is not None:
            if any(given):
                raise ValueError("send either the image or the stripe, not both")
            if self.image.shape[:2] != (self.scanner.pv, self.scanner.pu):
                raise ValueError(f"image is {self.image.shape[:2]}, the scanner says ({self.scanner.pv}, "
                                 f"{self.scanner.pu})")
        elif not all(given):
            raise ValueError("a frame needs the image, or stripe_rows, stripe_columns and stripe_peaks")
        elif not (self.stripe_rows.size == self.stripe_columns.size == self.stripe_peaks.size):
            raise ValueError("stripe_rows, stripe_columns and stripe_peaks must have the same length")
        elif self.stripe_rows.size and (self.stripe_rows.max() >= self.scanner.pv
                                        or self.stripe_columns.max() >= self.scanner.pu):
            raise ValueError("stripe rows / columns outside the image")
        if self.step >= self.steps:
            raise ValueError(f"step {self.step} >= steps {self.steps}")
        return self


# Cell codes of TraversabilityMap.cells (graph/traversability.py's Cell; the later in this
# order wins where several hold: a reachable cell is also safe and scanned).
GRID_CODES: dict[str, int] = {
    "unknown": 0, "scanned": 1, "explore": 2, "skewed": 3, "shadow": 4, "cliff": 5, "obstacle": 6,
    "safe": 7, "reachable": 8,
}


class TraversabilityMap(_Model):
    robot: RobotName
    stamp: Finite = Field(ge=0, description="stamp of the newest scan in it")
    frame_id: FrameName = "map"
    origin_x: Finite = Field(description="m, world x of cell (0, 0)'s corner")
    origin_y: Finite = Field(description="m, world y of cell (0, 0)'s corner")
    resolution: Finite = Field(gt=0, le=10.0, description="m per cell")
    cells: Cells = Field(description="uint8 (rows = y, columns = x) codes, see GRID_CODES")
    scans: Count = Field(0, description="scans in the world cloud")
    points: Count = Field(0, description="points in the world cloud")


class PlanQuery(_Model):
    x: Finite = Field(description="goal, m (map frame)")
    y: Finite = Field(description="goal, m (map frame)")


class Path2D(_Model):
    robot: RobotName
    stamp: Finite = Field(ge=0)
    frame_id: FrameName = "map"
    success: bool
    reason: str = Field(max_length=_MAX_MESSAGE, description='"ok" or why there is no path')
    start: Optional[Pose2D] = None
    goal: Optional[Pose2D] = None
    points: Points2 = Field(default_factory=lambda: np.zeros((0, 2)), description="(K, 2) waypoints, m")
    length: Finite = Field(0.0, ge=0, description="m")


class ExploreTarget(_Model):
    """The next place to scan from: the reachable cell nearest the largest frontier's centroid."""

    robot: RobotName
    stamp: Finite = Field(ge=0)
    done: bool = Field(description="no reachable frontier is left: exploration is complete")
    target: Optional[Pose2D] = None
    frontier_cells: Count = 0
    frontier_centroid: Optional[Pose2D] = None
    path: Optional[Path2D] = Field(None, description="from the robot's pose to the target")


class MapQuery(_Model):
    format: Optional[Literal["file", "grid", "png", "ply"]] = Field(
        None, description="file: the 2D laser map file; grid: TraversabilityMap; png: PNG bytes (a 2D laser's "
                          "occupancy grid, the turntable scanner's traversability grid); ply: a 3D robot's "
                          "cloud (binary PLY); none: the robot's own kind (file for 2D lasers, grid for the "
                          "turntable scanner)")


def parse_plan_query(parameters: str) -> PlanQuery:
    """Parse "x=..;y=.." (the goal)."""
    return _parse_parameters(PlanQuery, parameters)


def parse_map_query(parameters: str) -> MapQuery:
    """Parse "[format=file|grid|png|ply]"."""
    return _parse_parameters(MapQuery, parameters)
