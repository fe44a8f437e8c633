"""Sweep-to-points geometry of a 2D laser spinning about a tilted axis (issue 5).

A point of scanline i, beam j is, in base_link at the scanline's time::

    p = mount @ Rx(line_angles[i]) @ laser @ [r cos a_j, r sin a_j, 0, 1]

(see proto.SpinningSweep). Only the sensor geometry is applied here: the robot
moves during the ~1.4 s of a sweep and undoing that (deskewing with a
trajectory) needs each point's time, which SweepPoints carries.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from proto import SpinningSweep

__all__ = ["SweepPoints", "sweep_points", "from_message", "rotation_matrix", "rx_matrices"]


@dataclass(frozen=True, eq=False)
class SweepPoints:
    """The returns of one sweep, in scanline-major, beam-minor order."""

    points: np.ndarray       # (N, 3) float64, base_link at each point's own time (robot motion NOT removed)
    times: np.ndarray        # (N,) float64, the point's scanline stamp
    line: np.ndarray         # (N,) int32, scanline index
    ranges: np.ndarray       # (N,) float64, measured range of each kept point
    line_stamps: np.ndarray  # (L,) float64
    beams_total: int         # L * B
    beams_valid: int         # returns kept (== N); beams_valid / beams_total flags "mostly no return"
    stamp: float             # the sweep's stamp (time of its last scanline)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def valid_fraction(self) -> float:
        return self.beams_valid / self.beams_total if self.beams_total else 0.0


def rotation_matrix(roll, pitch, yaw) -> np.ndarray:
    """Rz(yaw) @ Ry(pitch) @ Rx(roll) (ROS convention, as proto.Pose3D.matrix()).

    Scalars give (3, 3); arrays broadcast to (..., 3, 3).
    """
    r, p, y = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (roll, pitch, yaw)))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rows = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def rx_matrices(angles: np.ndarray) -> np.ndarray:
    """(L, 4, 4) homogeneous rotations about x by each encoder angle."""
    a = np.asarray(angles, dtype=np.float64)
    m = np.zeros(a.shape + (4, 4))
    c, s = np.cos(a), np.sin(a)
    m[..., 0, 0] = m[..., 3, 3] = 1.0
    m[..., 1, 1], m[..., 1, 2] = c, -s
    m[..., 2, 1], m[..., 2, 2] = s, c
    return m


def line_transforms(line_angles: np.ndarray, mount: np.ndarray, laser: Optional[np.ndarray] = None) -> np.ndarray:
    """(L, 4, 4) laser frame -> base_link for each scanline: mount @ Rx(angle) @ laser."""
    t = np.asarray(mount, dtype=np.float64) @ rx_matrices(line_angles)
    return t if laser is None else t @ np.asarray(laser, dtype=np.float64)


def sweep_points(ranges, line_angles, line_stamps, angle_min: float, angle_increment: float,
                 range_min: float, range_max: float, mount: np.ndarray, laser: Optional[np.ndarray] = None,
                 stamp: Optional[float] = None, max_range: Optional[float] = None) -> SweepPoints:
    """Returns of a sweep as base_link points (see the module docstring for the geometry).

    A beam is kept when range_min <= r <= range_max and r > 0 (as
    SpinningSweep.valid_mask()) and, if given, r <= max_range (far points are
    the ones odometry errors distort most). laser defaults to identity, stamp
    to the last line stamp.
    """
    r = np.asarray(ranges, dtype=np.float64)
    angles = np.asarray(line_angles, dtype=np.float64)
    stamps = np.asarray(line_stamps, dtype=np.float64)
    if r.ndim != 2 or angles.shape != (r.shape[0],) or stamps.shape != (r.shape[0],):
        raise ValueError(f"ranges {r.shape}, line_angles {angles.shape} and line_stamps {stamps.shape} "
                         "must be (L, B), (L,) and (L,)")
    keep = (r >= range_min) & (r <= range_max) & (r > 0)
    if max_range is not None:
        keep &= r <= max_range
    line, beam = np.nonzero(keep)  # row-major: scanline by scanline, beams in order
    rr = r[line, beam]
    a = angle_min + beam * float(angle_increment)
    t = line_transforms(angles, mount, laser)
    # beam in the laser frame is (r cos a, r sin a, 0): only two rotation columns matter
    points = (t[line, :3, 0] * (rr * np.cos(a))[:, None] + t[line, :3, 1] * (rr * np.sin(a))[:, None]
              + t[line, :3, 3])
    return SweepPoints(
        points=points,
        times=stamps[line],
        line=line.astype(np.int32),
        ranges=rr,
        line_stamps=stamps,
        beams_total=int(r.size),
        beams_valid=int(rr.size),
        stamp=float(stamps[-1] if stamp is None else stamp),
    )


def from_message(msg: SpinningSweep, max_range: Optional[float] = None) -> SweepPoints:
    """sweep_points() of a validated proto.SpinningSweep."""
    return sweep_points(msg.ranges, msg.line_angles, msg.line_stamps, msg.angle_min, msg.angle_increment,
                        msg.range_min, msg.range_max, msg.mount.matrix(), msg.laser.matrix(),
                        stamp=msg.stamp, max_range=max_range)
