"""Where a ground robot may drive: a 2D grid of a 3D world cloud (Project 88, sec. 5.4).

The world cloud (metres, z up, floor at z = 0) is binned once into square cells; every
per-cell statistic is a ``np.bincount`` / ``np.minimum.at`` over flattened cell indices,
every neighbourhood rule a scipy.ndimage operation on the whole grid. No loop over points
or cells.

States (from a cell's own points):

* scanned: any point;
* occupied: enough points per cm^2 to decide anything;
* obstacle: in an occupied cell, a height difference across it steeper than
  ``obstacle_slope`` (cm per cm of cell); in any cell, a point higher than
  ``obstacle_height`` above the floor band;
* skewed: the points' centroid is off the cell's centre (partial data, e.g. a ledge);
* drop: a point lower than ``max_drop`` below the floor band (the floor beyond an edge).

Attributes (from the neighbourhood):

* cliff: a drop, undecided space next to a drop, and (``edge_cliffs``) unknown space
  where dense floor ends without the sparse fringe a scan's range limit leaves. The seed
  called unknown space next to a drop safe and drove to the edge of a bridge (6.2.1, 8.1);
* shadow: the robot's disc on the cell would touch an obstacle or cliff cell;
* safe: occupied, flat, not skewed, not shadow; the dead zone under the robot always;
* reachable: the 4-connected component of safe cells holding the robot (one
  ``ndimage.label``, not the seed's iterate-until-stable). 4-connected because A* does
  not cut corners: exactly these cells are reachable by its moves;
* explore: scanned but too sparse to decide, in a clump that touches a reachable cell.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy import ndimage

_RING8 = np.ones((3, 3), bool)                       # 8-neighbourhood (with the centre)
_RING4 = ndimage.generate_binary_structure(2, 1)     # 4-neighbourhood
_RING24 = np.ones((5, 5), bool)                      # within two cells
MAX_CELLS = 16_000_000                               # 200 x 200 m at 5 cm


class GridConfig(BaseModel):
    """Thresholds of the traversability grid.

    Per-area and per-length thresholds (points per cm^2, height change per cm of cell,
    fractions of a cell) keep the classification of an area the same at any cell size
    (the seed's figure 68). Two statistics are noise-limited in cells with few points,
    hence how they are measured: the extreme range of z grows with the point count, so
    the height difference is estimated from the spread (sqrt(12) sigma: the difference a
    plane tilted across the cell gives), and only in occupied cells; a centroid of n
    points wanders by 0.29/sqrt(n) of a cell per axis, so skew must also be significant
    (``skew_z``). Occupancy itself needs points in a cell: a sparse scan is "explore" at
    fine cells where it is "occupied" at coarse ones, so suit ``occupied_per_cm2`` to
    the cloud's density.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    resolution: float = Field(0.05, gt=0, description="cell size (m)")
    occupied_per_cm2: float = Field(0.2, gt=0, description="points per cm^2 for a cell to be decided")
    obstacle_slope: float = Field(0.5, gt=0, description="height difference per cm of cell size (cm/cm)")
    obstacle_height: float = Field(0.02, ge=0, description="a point this far above the floor band is an obstacle (m)")
    floor_band: tuple[float, float] = Field((-0.015, 0.015), description="z range counted as floor (m)")
    clearance: float = Field(0.4, gt=0, description="points above this z are overhangs the robot passes under (m)")
    max_drop: float = Field(0.02, gt=0, description="a point this far below the floor band is a drop (m)")
    skew_fraction: float = Field(0.2, gt=0, lt=0.5, description="centroid offset along an axis, fraction of a cell")
    skew_z: float = Field(4.0, ge=0, description="...and this many standard errors of a full cell's centroid")
    robot_radius: float = Field(0.15, ge=0, description="shadow around hazards (m)")
    safety_margin: float = Field(0.03, ge=0, description="m added to the robot radius in the shadow: the map's "
                                 "own error (registration, a cell's width) must not bring the robot into contact")
    dead_zone_radius: float = Field(0.2, ge=0, description="safe disc under the robot (m); cover the scanner's blind radius")
    edge_cliffs: bool = Field(True, description="unknown space within two cells of dense floor is a cliff edge")
    hole_area: float = Field(0.02, ge=0, description="unknown pockets smaller than this (m^2) are scan gaps, not edges")
    bounds_margin: float = Field(0.25, ge=0, description="margin around the points when no bounds are given (m)")
    min_frontier_area: float = Field(0.01, ge=0, description="smaller explore clumps are not worth a trip (m^2)")
    seen_radius: float = Field(0.6, ge=0, description="m: unknown this close to a scan position stays unknown "
                               "(a drop, an occluded corner): not a frontier")
    frontier_piece: float = Field(1.0, gt=0, description="m: longer clumps are cut into pieces about this long "
                                  "(a ring of unknown around the seen floor has its centroid at the robot)")


class Cell(IntEnum):
    """One code per cell for the wire (``as_codes``); a later rule in ``as_codes`` wins."""

    UNKNOWN = 0
    SCANNED = 1      # too sparse to decide, not part of a frontier
    EXPLORE = 2
    SKEWED = 3       # decided, partial data
    SHADOW = 4
    CLIFF = 5
    OBSTACLE = 6
    SAFE = 7         # safe but not reachable from the robot
    REACHABLE = 8


PALETTE = np.array([
    (40, 40, 40),      # unknown
    (125, 125, 125),   # scanned
    (235, 90, 205),    # explore (the seed's pink)
    (230, 205, 50),    # skewed
    (240, 145, 45),    # shadow
    (120, 45, 165),    # cliff
    (205, 35, 35),     # obstacle
    (60, 125, 70),     # safe, unreachable
    (110, 225, 110),   # reachable
], np.uint8)
ROUTE_RGB = (40, 205, 245)
TARGET_RGB = (30, 60, 255)
ROBOT_RGB = (255, 255, 255)


@dataclass(frozen=True)
class TraversabilityGrid:
    """Boolean layers of shape (H, W); row r spans y in origin_y + [r, r+1) * resolution,
    column c spans x likewise (row 0 is the lowest y)."""

    origin: tuple[float, float]
    resolution: float
    robot_cell: tuple[int, int] | None   # None: the robot is outside the grid
    config: GridConfig
    count: np.ndarray          # int, points per cell
    scanned: np.ndarray
    occupied: np.ndarray
    obstacle: np.ndarray
    skewed: np.ndarray
    floor: np.ndarray          # has points in the floor band
    drop: np.ndarray
    cliff: np.ndarray
    shadow: np.ndarray
    dead: np.ndarray           # dead zone: under the robot now or where it has stood
    safe: np.ndarray
    reachable: np.ndarray
    explore: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.count.shape

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the grid's area."""
        h, w = self.shape
        x0, y0 = self.origin
        return x0, y0, x0 + w * self.resolution, y0 + h * self.resolution

    def cell_of(self, xy) -> np.ndarray:
        """(..., 2) world xy -> (..., 2) int cells (row, col); may lie outside the grid."""
        xy = np.asarray(xy, float)
        col = np.floor((xy[..., 0] - self.origin[0]) / self.resolution)
        row = np.floor((xy[..., 1] - self.origin[1]) / self.resolution)
        return np.stack([row, col], axis=-1).astype(np.int64)

    def centre_of(self, cells) -> np.ndarray:
        """(..., 2) cells (row, col) -> (..., 2) world xy of their centres."""
        rc = np.asarray(cells, float)
        return np.stack([self.origin[0] + (rc[..., 1] + 0.5) * self.resolution,
                         self.origin[1] + (rc[..., 0] + 0.5) * self.resolution], axis=-1)

    def inside(self, cells) -> np.ndarray:
        rc = np.asarray(cells)
        h, w = self.shape
        return (rc[..., 0] >= 0) & (rc[..., 0] < h) & (rc[..., 1] >= 0) & (rc[..., 1] < w)

    def as_codes(self) -> np.ndarray:
        """(H, W) uint8 ``Cell`` code per cell."""
        code = np.full(self.shape, Cell.UNKNOWN, np.uint8)
        for layer, c in ((self.scanned, Cell.SCANNED), (self.explore, Cell.EXPLORE),
                         (self.occupied & self.skewed, Cell.SKEWED), (self.shadow, Cell.SHADOW),
                         (self.cliff, Cell.CLIFF), (self.obstacle, Cell.OBSTACLE),
                         (self.safe, Cell.SAFE), (self.reachable, Cell.REACHABLE)):
            code[layer] = c
        return code

    def to_rgb(self, route=None, target=None) -> np.ndarray:
        """(H, W, 3) uint8, indexed like the layers (row 0 = lowest y); optional route
        ((K, 2) world xy) and target (world xy, a cross) painted over."""
        rgb = PALETTE[self.as_codes()]
        if route is not None and len(route):
            rc = self.cell_of(np.asarray(route, float).reshape(-1, 2))
            rc = rc[self.inside(rc)]
            rgb[rc[:, 0], rc[:, 1]] = ROUTE_RGB
        if target is not None:
            arm = np.arange(-2, 3)
            t = self.cell_of(target)
            cross = np.concatenate([np.stack([t[0] + arm, np.full(5, t[1])], 1),
                                    np.stack([np.full(5, t[0]), t[1] + arm], 1)])
            cross = cross[self.inside(cross)]
            rgb[cross[:, 0], cross[:, 1]] = TARGET_RGB
        if self.robot_cell is not None:
            rgb[self.robot_cell] = ROBOT_RGB
        return rgb

    def to_png(self, file: str | Path | None = None, *, route=None, target=None, scale: int = 4) -> bytes:
        """PNG bytes of ``to_rgb`` north up (y grows upwards), each cell ``scale`` pixels;
        also written to ``file`` when given."""
        rgb = self.to_rgb(route, target)[::-1]
        rgb = np.repeat(np.repeat(rgb, scale, axis=0), scale, axis=1)
        data = png_bytes(rgb)
        if file is not None:
            Path(file).write_bytes(data)
        return data


def png_bytes(rgb: np.ndarray) -> bytes:
    """A minimal 8-bit RGB PNG (no matplotlib in graph/)."""
    rgb = np.ascontiguousarray(rgb, np.uint8)
    h, w, _ = rgb.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rgb.reshape(h, 3 * w)], axis=1).tobytes()

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


# --------------------------------------------------------------------------- analysis

def grid_frame(points_xy: np.ndarray, robot_xy, config: GridConfig, bounds=None):
    """(origin, (H, W)). The origin is snapped to a multiple of the resolution, so grids at
    2.5, 5 and 10 cm of the same scene nest cell in cell."""
    res = config.resolution
    if bounds is None:
        pts = np.vstack([points_xy[np.isfinite(points_xy).all(1)], np.asarray(robot_xy, float).reshape(1, 2)])
        lo, hi = pts.min(0) - config.bounds_margin, pts.max(0) + config.bounds_margin
    else:
        lo, hi = np.asarray(bounds[:2], float), np.asarray(bounds[2:], float)
        if np.any(hi <= lo):
            raise ValueError(f"empty bounds {bounds}")
    origin = np.floor(lo / res + 1e-9) * res
    w, h = np.maximum(1, np.ceil((hi - origin) / res - 1e-9).astype(int))
    if h * w > MAX_CELLS:     # a stray far point would otherwise allocate a huge grid
        raise ValueError(f"a {h} x {w} grid is too large: pass bounds, or clean the cloud")
    return (float(origin[0]), float(origin[1])), (int(h), int(w))


def cell_stats(points: np.ndarray, origin, shape, config: GridConfig) -> dict[str, np.ndarray]:
    """Per-cell statistics in one pass of bincounts over flattened cell indices."""
    res = config.resolution
    h, w = shape
    p = points[np.isfinite(points).all(1) & (points[:, 2] <= config.clearance)]
    u = (p[:, 0] - origin[0]) / res
    v = (p[:, 1] - origin[1]) / res
    col, row = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    keep = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    row, col, u, v, z = row[keep], col[keep], u[keep], v[keep], p[keep, 2]
    flat = row * w + col
    n = h * w
    count = np.bincount(flat, minlength=n)
    safe_n = np.maximum(count, 1)
    # Centroid offset in cell units, from offsets within the cell (no large coordinates).
    dx = np.bincount(flat, u - col - 0.5, n) / safe_n
    dy = np.bincount(flat, v - row - 0.5, n) / safe_n
    mz = np.bincount(flat, z, n) / safe_n
    var = np.maximum(np.bincount(flat, z * z, n) / safe_n - mz * mz, 0.0)
    zmin = np.full(n, np.inf)
    zmax = np.full(n, -np.inf)
    np.minimum.at(zmin, flat, z)
    np.maximum.at(zmax, flat, z)
    lo, hi = config.floor_band
    floor = np.bincount(flat, (z >= lo) & (z <= hi), n) > 0
    return {k: a.reshape(shape) for k, a in dict(count=count, dx=dx, dy=dy, var=var, zmin=zmin,
                                                 zmax=zmax, floor=floor).items()}


def cell_states(s: dict[str, np.ndarray], config: GridConfig) -> dict[str, np.ndarray]:
    """scanned / occupied / obstacle / skewed / drop from a cell's own points."""
    res_cm = config.resolution * 100.0
    count = s["count"]
    scanned = count > 0
    occupied = count >= config.occupied_per_cm2 * res_cm ** 2
    step = np.sqrt(12.0 * s["var"])                          # m, across the cell
    lo, hi = config.floor_band
    # A slope needs enough points to be measured (a few noisy points spread by chance);
    # one point high above the floor is evidence enough.
    obstacle = (occupied & (step * 100.0 > config.obstacle_slope * res_cm)) | (s["zmax"] > hi + config.obstacle_height)
    offset = np.maximum(np.abs(s["dx"]), np.abs(s["dy"]))   # fraction of the cell
    noise = 1.0 / np.sqrt(12.0 * np.maximum(count, 1))       # std of a full cell's centroid
    skewed = scanned & (offset > config.skew_fraction) & (offset > config.skew_z * noise)
    drop = scanned & (s["zmin"] < lo - config.max_drop)
    return dict(count=count, scanned=scanned, occupied=occupied, obstacle=obstacle, skewed=skewed,
                floor=s["floor"], drop=drop)


def discs(origin, shape, res: float, centres: np.ndarray, radius: float) -> np.ndarray:
    """Cells whose centre lies within radius of any of the (M, 2) centres (and their cells)."""
    h, w = shape
    out = np.zeros(shape, bool)
    if len(centres) == 0:
        return out
    ys = origin[1] + (np.arange(h) + 0.5) * res
    xs = origin[0] + (np.arange(w) + 0.5) * res
    for cx, cy in centres:       # a few robot positions, each a vectorized disc
        out |= ((xs[None, :] - cx) ** 2 + (ys[:, None] - cy) ** 2) <= radius ** 2
    cells = np.floor((centres[:, ::-1] - np.array(origin)[::-1]) / res).astype(int)
    cells = cells[(cells[:, 0] >= 0) & (cells[:, 0] < h) & (cells[:, 1] >= 0) & (cells[:, 1] < w)]
    out[cells[:, 0], cells[:, 1]] = True
    return out


def cliffs(st: dict[str, np.ndarray], dead: np.ndarray, config: GridConfig) -> tuple[np.ndarray, np.ndarray]:
    """(cliff, edge): drops, undecided space next to a drop and, with ``edge_cliffs``,
    unknown space where dense floor ends; ``edge`` is that last part alone (nothing is
    known to drop there: where to look next, not where to drive).

    A scan's range limit leaves a fringe of sparse cells (density falls with range); a
    ledge does not: dense floor, at most one partial (sparse) cell, then nothing. So an
    unknown cell within two cells of floor that is dense in whole 3 x 3 blocks (an
    opening: a cell of a sparse fringe that is occupied by chance does not count) is a
    cliff edge, unless it lies in an unknown pocket smaller than ``hole_area`` (a gap in
    the scan). Occluded space beside a box is also called an edge: conservative.
    """
    drop = st["drop"] & ~dead
    undecided = ~st["occupied"] & ~dead
    cliff = drop | (undecided & ndimage.binary_dilation(drop, _RING8))
    edge = np.zeros_like(cliff)
    if config.edge_cliffs:
        unknown = ~st["scanned"] & ~dead
        labels, k = ndimage.label(unknown, _RING8)
        if k:
            sizes = np.bincount(labels.ravel(), minlength=k + 1) * config.resolution ** 2
            big = (sizes >= config.hole_area) & (np.arange(k + 1) > 0)
            floor = ndimage.binary_opening(st["occupied"] & ~st["obstacle"] & ~st["drop"], _RING8)
            edge = big[labels] & ndimage.binary_dilation(floor, _RING24) & ~cliff
            cliff |= edge
    return cliff, edge


def shadows(hazard: np.ndarray, config: GridConfig) -> np.ndarray:
    """Cells where the robot's disc, centred on the cell, touches a hazard cell (the
    whole square, wherever in it the hazard is): a dilation by the offsets whose square
    comes within robot_radius of the centre. Hazard cells are shadow themselves."""
    res, radius = config.resolution, config.robot_radius + config.safety_margin
    k = int(np.ceil(radius / res + 0.5))
    d = np.maximum(np.abs(np.arange(-k, k + 1)) - 0.5, 0.0) * res
    footprint = np.hypot(d[:, None], d[None, :]) <= radius + 1e-9
    return ndimage.binary_dilation(hazard, footprint) if hazard.any() else hazard.copy()


def component_of(mask: np.ndarray, cell, structure) -> np.ndarray:
    """The connected component of mask holding cell (empty if cell is not in mask)."""
    if cell is None or not mask[cell]:
        return np.zeros_like(mask)
    labels, _ = ndimage.label(mask, structure)
    return labels == labels[cell]


def touching(mask: np.ndarray, seed: np.ndarray, structure) -> np.ndarray:
    """The connected components of mask that are (8-)adjacent to a seed cell."""
    labels, k = ndimage.label(mask, structure)
    if not k:
        return mask.copy()
    hit = np.zeros(k + 1, bool)
    hit[np.unique(labels[ndimage.binary_dilation(seed, _RING8)])] = True
    hit[0] = False
    return hit[labels]


def analyse(points, robot_xy, config: GridConfig | None = None, bounds=None,
            known_safe=None) -> TraversabilityGrid:
    """Classify the world cloud into a TraversabilityGrid.

    points: (N, 3) world metres (floor at z = 0); robot_xy: where the robot stands now;
    bounds: (xmin, ymin, xmax, ymax) of the grid, else the points' extent plus
    ``bounds_margin``; known_safe: (M, 2) world xy where the robot has stood before
    (earlier scan positions): each clears a dead-zone disc like the current one, unless
    an obstacle or a drop has been seen there since.
    """
    config = config or GridConfig()
    res = config.resolution
    points = np.asarray(points, float).reshape(-1, 3)
    robot_xy = np.asarray(robot_xy, float).reshape(2)
    origin, shape = grid_frame(points[:, :2], robot_xy, config, bounds)
    st = cell_states(cell_stats(points, origin, shape, config), config)

    here = discs(origin, shape, res, robot_xy[None], config.dead_zone_radius)
    before = np.asarray(known_safe if known_safe is not None else np.zeros((0, 2)), float).reshape(-1, 2)
    before = discs(origin, shape, res, before, config.dead_zone_radius) & ~st["obstacle"] & ~st["drop"]
    dead = here | before

    cliff, edge = cliffs(st, dead, config)
    # The robot stands in its dead zone: what is seen there (its own body, noise) is no hazard.
    shadow = shadows((st["obstacle"] | cliff) & ~here, config)
    # Where it stood before, the blind disc is floor for sure, but a centre there may still
    # overhang a drop or touch a wall found since: those keep their shadow.
    safe = (st["occupied"] & ~st["obstacle"] & ~st["skewed"] & ~st["drop"] & ~shadow) | here | (before & ~shadow)

    rc = np.floor((robot_xy[::-1] - np.array(origin)[::-1]) / res).astype(int)
    robot_cell = (int(rc[0]), int(rc[1])) if (0 <= rc[0] < shape[0] and 0 <= rc[1] < shape[1]) else None
    # A scan from where it stands can put it in a shadow (an obstacle seen only now): it may
    # still back out the way a robot would, over floor cells within a radius of its dead
    # zone that are shadow but no hazard themselves, to the safe floor beyond.
    # Only away from the hazards: no cell of the way out is nearer to one than the robot is.
    way_out = discs(origin, shape, res, robot_xy[None], config.dead_zone_radius + config.robot_radius)
    way_out &= st["occupied"] & ~st["obstacle"] & ~st["skewed"] & ~st["drop"] & ~cliff
    hazard = st["obstacle"] | cliff
    if robot_cell is not None and hazard.any() and way_out.any():
        clear = ndimage.distance_transform_edt(~hazard)
        way_out &= clear >= clear[robot_cell]
    reachable = component_of(safe | way_out, robot_cell, _RING4)
    # Where to look next: sparse cells (the seed's explore voxels) and the unknown edge of
    # the seen floor (a weak laser's floor ends abruptly at its range: no sparse fringe),
    # but not unknown space just behind an obstacle (occlusion), nor anything by a drop.
    # Clumps count if the robot can get within a radius of them (the shadow ring between).
    behind = ndimage.binary_dilation(st["obstacle"], _RING8)
    candidates = ((st["scanned"] & ~st["occupied"] & ~st["obstacle"] & ~cliff) | (edge & ~behind)) & ~dead
    explore = touching(candidates, shadows(reachable, config), _RING8)

    return TraversabilityGrid(origin=origin, resolution=res, robot_cell=robot_cell, config=config,
                              **_layers(st), cliff=cliff,
                              shadow=shadow, dead=dead, safe=safe, reachable=reachable, explore=explore)


def _layers(st: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: st[k] for k in ("count", "scanned", "occupied", "obstacle", "skewed", "floor", "drop")}
