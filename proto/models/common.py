"""Shared pieces of the message models: limits, validated array types, the frozen base model, poses."""

from __future__ import annotations

import math
from typing import Annotated, Any

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    PlainSerializer,
    PlainValidator,
    ValidationInfo,
    WithJsonSchema,
)

from proto.names import validate_name

__all__ = ['Cells', 'CodeName', 'Count', 'Covariance', 'FOV_SLACK', 'Finite', 'FrameName', 'Image', 'LineAngles', 'LineStamps', 'MAX_ANGLE_INCREMENT', 'MAX_BEAMS', 'MAX_GRID_SIDE', 'MAX_IMAGE_SIDE', 'MAX_INT', 'MAX_PATH', 'MAX_RANGE', 'MAX_STAMP', 'MAX_STRIPE_ROWS', 'MAX_SWEEP_LINES', 'MAX_SWEEP_POINTS', 'MAX_SWEEP_SECONDS', 'MAX_TRAJECTORY', 'Points2', 'Pose2D', 'Pose3D', 'Poses', 'Ranges', 'RobotName', 'Segments2', 'Stamps', 'StripeColumns', 'StripePeaks', 'StripeRows', 'SweepRanges', 'TWO_PI', 'WIRE_CONTEXT', '_Model', '_NUMS', '_PoseLike', '_STAMP', '_array_type', '_bytes_array', '_codes', '_coerce', '_covariance', '_float_vector', '_frozen_value', '_image', '_is_immutable', '_line_angles', '_line_stamps', '_line_vector', '_named', '_points2', '_poses', '_ranges', '_require_finite', '_rotation', '_stamps', '_sweep_ranges', '_values_equal']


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


def _rows(v: Any, info: ValidationInfo, what: str, width: int, limit: int, shape: str = "") -> np.ndarray:
    """A finite float64 array of shape (K, width), K <= limit."""
    a = _coerce(v, np.dtype(np.float64), what, info)
    if a.size == 0:
        a = a.reshape(0, width)
    if a.ndim != 2 or a.shape[1] != width or a.shape[0] > limit:
        raise ValueError(f"{what} must have shape (K, {width}){shape}, K <= {limit}, got {a.shape}")
    _require_finite(a, what)
    return a


def _points2(v: Any, info: ValidationInfo) -> np.ndarray:
    return _rows(v, info, "points", 2, MAX_PATH)


Image = _array_type(_image, _NUMS)
Cells = _array_type(_codes, {"type": "array", "items": _NUMS})
Points2 = _array_type(_points2, {"type": "array", "items": _NUMS})


def _segments2(v: Any, info: ValidationInfo) -> np.ndarray:
    return _rows(v, info, "segments", 4, MAX_TRAJECTORY, " [x0, y0, x1, y1]")


Segments2 = _array_type(_segments2, {"type": "array", "items": _NUMS})
StripeRows = _array_type(_float_vector("stripe_rows", MAX_STRIPE_ROWS, 0.0), _NUMS)
StripeColumns = _array_type(_float_vector("stripe_columns", MAX_STRIPE_ROWS), _NUMS)
StripePeaks = _array_type(_float_vector("stripe_peaks", MAX_STRIPE_ROWS, 0.0), _NUMS)
