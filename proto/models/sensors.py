"""What robots send: 2D laser scans, spinning-laser sweeps, odometry, turntable frames."""

from __future__ import annotations

import math
from typing import Annotated, Literal, Optional

import numpy as np
from pydantic import (
    AfterValidator,
    Field,
    model_validator,
)

from proto.models.common import (
    _STAMP,
    FOV_SLACK,
    MAX_ANGLE_INCREMENT,
    MAX_IMAGE_SIDE,
    MAX_RANGE,
    MAX_STAMP,
    MAX_SWEEP_LINES,
    MAX_SWEEP_POINTS,
    MAX_SWEEP_SECONDS,
    TWO_PI,
    Count,
    Covariance,
    Finite,
    FrameName,
    Image,
    LineAngles,
    LineStamps,
    Pose2D,
    Pose3D,
    Ranges,
    StripeColumns,
    StripePeaks,
    StripeRows,
    SweepRanges,
    _Model,
    _PoseLike,
)

__all__ = ['AngleIncrement', 'LaserScan2D', 'LineLaserScanner', 'Odometry2D', 'SpinningSweep', 'TurntableFrame']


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
