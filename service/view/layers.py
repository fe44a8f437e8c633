"""A robot's map reply as the view shows it (MapLayer): the occupancy PNG of a 2D laser robot,
the traversability grid of a turntable robot, the cloud (PLY) of a sweep robot seen from above.

Every function takes bytes from the network and raises DataError for anything it cannot read,
never another exception type."""

from __future__ import annotations

import io
import json

import numpy as np

from maps.occupancy import PNG_KEY
from maps.traversability import PALETTE, png_bytes
from proto.errors import DataError
from proto.models import TraversabilityMap
from service.view.state import MapLayer

__all__ = ["occupancy_layer", "traversability_layer", "cloud_layer", "read_ply_points", "MAX_CLOUD_POINTS"]

#: free, unknown, occupied in the service's occupancy PNG (maps/occupancy.py)
FREE_GREY, UNKNOWN_GREY, OCCUPIED_GREY = 254, 205, 0
#: points of a 3D robot's cloud kept for Foxglove (evenly subsampled beyond it)
MAX_CLOUD_POINTS = 200_000
_MAX_PIXELS = 4096 * 4096


def occupancy_layer(robot: str, revision: int, png: bytes) -> MapLayer:
    """The service's occupancy PNG (zenloc/<robot>/map?format=png): grey, north up, its
    georeference in a tEXt chunk."""
    from PIL import Image  # noqa: PLC0415 (pillow comes with matplotlib, a service dependency)

    try:
        im = Image.open(io.BytesIO(png))
        if im.width * im.height > _MAX_PIXELS:
            raise DataError(f"occupancy map of {im.width} x {im.height} pixels is too large to show")
        ref = json.loads((getattr(im, "text", None) or im.info)[PNG_KEY])
        grey = np.asarray(im.convert("L"))
        origin = (float(ref["origin"][0]), float(ref["origin"][1]))
        resolution = float(ref["resolution"])
    except DataError:
        raise
    except Exception as exc:  # PIL, JSON, keys: anything malformed
        raise DataError(f"unreadable occupancy map of {robot!r}: {type(exc).__name__}: {exc}") from None
    if not (np.isfinite(origin).all() and 0 < resolution <= 10):
        raise DataError(f"occupancy map of {robot!r} has a bad georeference {ref}")
    h, w = grey.shape
    cells = np.full((h, w), -1, np.int8)
    up = grey[::-1]
    cells[up >= 250] = 0
    cells[up <= 50] = 100
    return MapLayer(robot, revision, "occupancy", origin, resolution, w, h, png, cells)


def traversability_layer(robot: str, revision: int, grid: TraversabilityMap) -> MapLayer:
    codes = np.asarray(grid.cells, np.uint8)
    if codes.size == 0:
        raise DataError(f"traversability map of {robot!r} is empty")
    rgb = PALETTE[np.minimum(codes, len(PALETTE) - 1)][::-1]
    h, w = codes.shape
    return MapLayer(robot, revision, "traversability", (grid.origin_x, grid.origin_y), grid.resolution, w, h,
                    png_bytes(rgb), codes)


def read_ply_points(data: bytes) -> np.ndarray:
    """(N, 3) float32 of a binary little-endian PLY with float x y z first (what the service
    writes, formats/clouds.py: ply_bytes); other layouts are a DataError."""
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0 or end > 4096:
        raise DataError("not a PLY file")
    header = data[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise DataError("PLY is not binary little-endian")
    try:
        n = next(int(h.split()[2]) for h in header if h.startswith("element vertex"))
    except (StopIteration, ValueError, IndexError):
        raise DataError("PLY has no vertex count") from None
    props = [h.split()[1:] for h in header if h.startswith("property")]
    if props[:3] != [["float", "x"], ["float", "y"], ["float", "z"]] or len(props) != 3:
        raise DataError(f"PLY vertices are not float x y z: {props[:5]}")
    body = memoryview(data)[end + len(b"end_header\n"):]
    if n < 0 or len(body) != 12 * n:
        raise DataError(f"PLY body of {len(body)} bytes for {n} vertices")
    pts = np.frombuffer(body, "<f4").reshape(n, 3)
    return pts[np.isfinite(pts).all(axis=1)]


def cloud_layer(robot: str, revision: int, ply: bytes, resolution: float = 0.05) -> MapLayer:
    """A sweep robot's cloud from above: each cell coloured by its highest point (blue low, red
    high); ``cells`` the highest point in cm (int16 clipped) for the Grid, the cloud kept
    (subsampled to MAX_CLOUD_POINTS) for Foxglove's PointCloud."""
    pts = read_ply_points(ply)
    if not len(pts):
        raise DataError(f"cloud of {robot!r} is empty")
    lo, hi = pts[:, :2].min(0), pts[:, :2].max(0)
    span = np.ceil((hi - lo) / resolution).astype(int) + 1
    while span[0] * span[1] > _MAX_PIXELS:
        resolution *= 2
        span = np.ceil((hi - lo) / resolution).astype(int) + 1
    w, h = int(span[0]), int(span[1])
    ij = ((pts[:, :2] - lo) / resolution).astype(np.int64)
    flat = ij[:, 1] * w + ij[:, 0]
    top = np.full(w * h, -np.inf, np.float32)
    np.maximum.at(top, flat, pts[:, 2])
    top = top.reshape(h, w)
    seen = np.isfinite(top)
    z0, z1 = np.percentile(top[seen], [2, 98]) if seen.any() else (0.0, 1.0)
    t = np.clip((top - z0) / max(z1 - z0, 1e-6), 0, 1)
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0] = (255 * t).astype(np.uint8)
    rgb[..., 1] = (255 * (1 - np.abs(2 * t - 1))).astype(np.uint8)
    rgb[..., 2] = (255 * (1 - t)).astype(np.uint8)
    rgb[~seen] = 30
    cells = np.where(seen, np.clip(np.nan_to_num(top, neginf=0) * 100, -32768, 32767), -32768).astype(np.int16)
    keep = pts if len(pts) <= MAX_CLOUD_POINTS else pts[:: int(np.ceil(len(pts) / MAX_CLOUD_POINTS))]
    return MapLayer(robot, revision, "cloud", (float(lo[0]), float(lo[1])), resolution, w, h, png_bytes(rgb[::-1]),
                    cells, np.ascontiguousarray(keep, np.float32))
