"""An occupancy grid from 2D laser scans placed at their poses (log-odds, no gtsam).

Each beam runs from the sensor to its return: the cell of the return gathers ``l_occ``,
every cell the beam crosses before it ``l_free``. The line through the cells is sampled
once per cell along its major axis (a DDA line), all beams of a chunk of keyframes at
once, and the evidence is summed with ``np.bincount`` over flattened cell indices: no
loop over beams or cells, and the sum does not depend on the scans' order. A cell is

* occupied: log-odds above ``occupied_above`` (one return more than outweighs a pass),
* free: log-odds below ``free_below`` (one pass suffices),
* unknown: never observed, or the evidence is undecided.

Beams without a return (beyond the laser's range) are not in the scans a map keeps, so the
free space they would have swept stays unknown. The PNG follows ROS map_server's
convention (free 254, occupied 0, unknown 205; north up) and carries its origin and
resolution in a ``tEXt`` chunk; ``map_server_yaml`` writes the YAML beside it.
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from maps.traversability import MAX_CELLS, TraversabilityGrid, png_bytes

UNKNOWN, FREE, OCCUPIED = -1, 0, 100              # ROS nav_msgs/OccupancyGrid values
PNG_KEY = "zenloc:occupancy"                       # tEXt keyword of the grid's georeference
_GREY = {UNKNOWN: 205, FREE: 254, OCCUPIED: 0}     # map_server's trinary image values


class OccupancyConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    resolution: float = Field(0.05, gt=0, description="m per cell")
    l_occ: float = Field(0.85, gt=0, description="log-odds a return adds to its cell")
    l_free: float = Field(-0.4, lt=0, description="log-odds a beam adds to each cell it crosses")
    clamp: tuple[float, float] = (-5.0, 5.0)
    occupied_above: float = 0.5
    free_below: float = -0.2
    # A beam marks no free space this close to its return: range noise and 5 cm cells put
    # the neighbouring beams' returns on either side of a wall, and passes through the wall's
    # cells would otherwise outvote its hits.
    end_gap: float = Field(0.1, ge=0, description="m before the return where a beam stops marking free")
    margin: float = Field(0.25, ge=0, description="m of unknown around the observed area")
    chunk_samples: int = Field(4_000_000, ge=1000, description="beam samples per vectorized step (memory)")


@dataclass
class OccupancyGrid:
    origin: tuple[float, float]   # world (x, y) of cell (0, 0)'s lower-left corner
    resolution: float
    log_odds: np.ndarray          # (H, W) float32; row 0 = lowest y
    hits: np.ndarray              # (H, W) int32 returns per cell
    passes: np.ndarray            # (H, W) int32 beams crossing each cell
    config: OccupancyConfig

    @property
    def shape(self) -> tuple[int, int]:
        return self.log_odds.shape

    # the traversability grid's cell geometry (the same origin, resolution and row/col layout)
    extent = TraversabilityGrid.extent
    cell_of = TraversabilityGrid.cell_of
    centre_of = TraversabilityGrid.centre_of
    inside = TraversabilityGrid.inside

    def states(self) -> np.ndarray:
        """(H, W) int8: OCCUPIED, FREE or UNKNOWN per cell."""
        out = np.full(self.shape, UNKNOWN, np.int8)
        out[self.log_odds < self.config.free_below] = FREE
        out[self.log_odds > self.config.occupied_above] = OCCUPIED
        return out

    def probability(self) -> np.ndarray:
        """(H, W) occupancy probability (0.5 where nothing was observed)."""
        return 1.0 / (1.0 + np.exp(-self.log_odds.astype(float)))

    def to_grey(self) -> np.ndarray:
        """(H, W) uint8 map_server image values, north up (image row 0 = highest y)."""
        s = self.states()
        grey = np.full(self.shape, _GREY[UNKNOWN], np.uint8)
        grey[s == FREE] = _GREY[FREE]
        grey[s == OCCUPIED] = _GREY[OCCUPIED]
        return grey[::-1]

    def georeference(self) -> dict:
        h, w = self.shape
        return {"origin": [float(self.origin[0]), float(self.origin[1])], "resolution": float(self.resolution),
                "width": int(w), "height": int(h)}

    def to_png(self, file: str | Path | None = None) -> bytes:
        """PNG bytes (one pixel per cell, grey as RGB) with the georeference in a tEXt chunk;
        also written to ``file`` when given."""
        data = with_text(png_bytes(np.repeat(self.to_grey()[:, :, None], 3, axis=2)),
                         PNG_KEY, json.dumps(self.georeference()))
        if file is not None:
            Path(file).write_bytes(data)
        return data

    def map_server_yaml(self, image: str) -> str:
        """ROS map_server's YAML for the PNG ``image`` (origin: the lower-left pixel's corner)."""
        return (f"image: {image}\nresolution: {self.resolution:.6g}\n"
                f"origin: [{self.origin[0]:.6f}, {self.origin[1]:.6f}, 0.0]\n"
                "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n")


def with_text(png: bytes, key: str, text: str) -> bytes:
    """``png`` with a tEXt chunk (key, text) right after its IHDR chunk."""
    body = key.encode("latin-1") + b"\0" + text.encode("latin-1")
    chunk = struct.pack(">I", len(body)) + b"tEXt" + body + struct.pack(">I", zlib.crc32(b"tEXt" + body))
    head = 8 + 25                                  # signature, IHDR (length, type, 13 bytes, CRC)
    return png[:head] + chunk + png[head:]


def place_scans(poses: np.ndarray, scans: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(points (M, d), points per scan (K,)): every scan's (N_k, d >= 2) points placed at its
    planar pose (K, 3): x, y rotated by the yaw and moved, further columns (z) kept."""
    poses = np.asarray(poses, float).reshape(-1, 3)
    if len(scans) != len(poses):
        raise ValueError(f"{len(poses)} poses for {len(scans)} scans")
    counts = np.array([len(s) for s in scans], np.int64)
    if not len(scans):
        return np.zeros((0, 2)), counts
    pts = np.concatenate([np.asarray(s, float) for s in scans])
    p = np.repeat(poses, counts, axis=0)
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    out = pts.copy()
    out[:, 0] = p[:, 0] + c * pts[:, 0] - s * pts[:, 1]
    out[:, 1] = p[:, 1] + s * pts[:, 0] + c * pts[:, 1]
    return out, counts


def occupancy_grid(poses: np.ndarray, scans: Sequence[np.ndarray], config: OccupancyConfig | None = None,
                   sensor=(0.0, 0.0), progress: Optional[Callable[[int, int], None]] = None) -> OccupancyGrid:
    """The grid of ``scans`` ((N_k, 2) points each, in the robot frame) at ``poses`` (K, 3)."""
    cfg = config or OccupancyConfig()
    res = cfg.resolution
    ends, counts = place_scans(poses, [np.asarray(s, float).reshape(-1, 2) for s in scans])
    origins = place_scans(poses, [np.array([sensor], float)] * len(scans))[0]   # the laser at each pose
    if not len(ends):
        raise ValueError("no scan points: nothing to map")
    start = np.repeat(origins, counts, axis=0)
    allxy = np.concatenate([ends, origins])
    lo = np.floor((allxy.min(0) - cfg.margin) / res) * res
    hi = allxy.max(0) + cfg.margin
    w, h = (np.ceil((hi - lo) / res).astype(np.int64) + 1).tolist()
    if w * h > MAX_CELLS:
        raise ValueError(f"a {w} x {h} grid at {res} m is over {MAX_CELLS} cells: use a coarser resolution")
    a = (start - lo) / res                         # beams in cell units
    b = (ends - lo) / res
    end_cell = np.floor(b[:, 1]).astype(np.int64) * w + np.floor(b[:, 0]).astype(np.int64)
    steps = np.ceil(np.abs(b - a).max(1)).astype(np.int64)   # samples per beam: one per major-axis cell
    hits = np.bincount(end_cell, minlength=w * h)
    passes = np.zeros(w * h, np.int64)
    cum = np.cumsum(steps)
    total = int(cum[-1]) if len(cum) else 0
    first = 0
    while first < len(steps):
        done = int(cum[first - 1]) if first else 0
        last = int(np.searchsorted(cum, done + cfg.chunk_samples, side="right"))
        last = max(last, first + 1)
        passes += _crossed(a[first:last], b[first:last], steps[first:last], end_cell[first:last], w, h,
                           cfg.end_gap / res)
        first = last
        if progress is not None:
            progress(int(cum[last - 1]), total)
    L = np.clip(cfg.l_occ * hits + cfg.l_free * passes, *cfg.clamp).astype(np.float32)
    return OccupancyGrid((float(lo[0]), float(lo[1])), res, L.reshape(h, w), hits.reshape(h, w).astype(np.int32),
                         passes.reshape(h, w).astype(np.int32), cfg)


def _crossed(a: np.ndarray, b: np.ndarray, steps: np.ndarray, end_cell: np.ndarray, w: int, h: int,
             gap: float) -> np.ndarray:
    """Beams crossing each cell (flattened): samples k = 0..n-1 at t = k / n from a to b (cell
    units), those within ``gap`` of the return and the return's own cell left out."""
    n = steps.sum()
    beam = np.repeat(np.arange(len(steps)), steps)
    k = np.arange(n) - np.repeat(np.cumsum(steps) - steps, steps)
    t = (k / np.maximum(steps, 1)[beam])[:, None]
    p = a[beam] + t * (b - a)[beam]
    cell = np.floor(p[:, 1]).astype(np.int64) * w + np.floor(p[:, 0]).astype(np.int64)
    length = np.hypot(*(b - a).T)[beam]
    keep = (cell != end_cell[beam]) & ((1.0 - t[:, 0]) * length >= gap)
    return np.bincount(cell[keep], minlength=w * h)

