"""One PNG of a trajectory, its reference and the map under them (``zenloc plot``).

matplotlib is imported here only (lazily by the CLI): the service never loads it. The map
is an occupancy image in metric coordinates: a zenloc PNG carries its origin and
resolution in a tEXt chunk (graph/occupancy.py), a ROS map_server PNG has them in the
YAML beside it.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from maps.occupancy import PNG_KEY

TRAJECTORY_RGB = (31, 119, 180)     # matplotlib's tab:blue
REFERENCE_RGB = (255, 127, 14)      # tab:orange


@dataclass
class MapImage:
    grey: np.ndarray                              # (H, W) uint8, north up
    extent: tuple[float, float, float, float]     # (xmin, xmax, ymin, ymax) in metres


def map_image_of_png(path: str | Path) -> MapImage:
    """A PNG map with its georeference: its own tEXt chunk, else map_server's YAML beside it."""
    from PIL import Image

    path = Path(path)
    with Image.open(path) as im:
        grey = np.asarray(im.convert("L"))
        raw = (getattr(im, "text", None) or im.info).get(PNG_KEY)
    if raw:
        ref = json.loads(raw)
        res, (x0, y0) = float(ref["resolution"]), ref["origin"]
    else:
        res, x0, y0 = _map_server_yaml(path)
    h, w = grey.shape
    return MapImage(grey, (x0, x0 + w * res, y0, y0 + h * res))


def _map_server_yaml(png: Path) -> tuple[float, float, float]:
    """(resolution, origin x, origin y) from PNG.yaml (ROS map_server), read without a YAML library."""
    yaml = png.with_suffix(".yaml")
    if not yaml.is_file():
        raise ValueError(f"{png} has no georeference: neither a zenloc tEXt chunk nor {yaml.name} beside it")
    text = yaml.read_text()
    res = re.search(r"^resolution:\s*([-+0-9.eE]+)", text, re.M)
    org = re.search(r"^origin:\s*\[\s*([-+0-9.eE]+)\s*,\s*([-+0-9.eE]+)", text, re.M)
    if not (res and org):
        raise ValueError(f"{yaml}: no resolution or origin")
    return float(res.group(1)), float(org.group(1)), float(org.group(2))


def map_image_of_grid(grid) -> MapImage:
    """From a graph.occupancy.OccupancyGrid."""
    x0, y0, x1, y1 = grid.extent
    return MapImage(grid.to_grey(), (x0, x1, y0, y1))


def plot_png(out: str | Path, trajectory: np.ndarray, *, reference: Optional[np.ndarray] = None,
             map_image: Optional[MapImage] = None, labels: tuple[str, str] = ("trajectory", "reference"),
             title: str = "", size: tuple[float, float] = (8.0, 8.0), dpi: int = 100) -> np.ndarray:
    """Draw the (N, >=2) trajectory (and reference) over the map into a PNG of exactly
    size * dpi pixels; returns the trajectory's (x, y) pixel positions in the image (row 0 at
    the top), so a caller can check where it landed."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    traj = np.asarray(trajectory, float).reshape(len(trajectory), -1)
    fig = Figure(figsize=size, dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.09, 0.07, 0.88, 0.86))
    if map_image is not None:
        ax.imshow(map_image.grey, cmap="gray", vmin=0, vmax=255, extent=map_image.extent, origin="upper",
                  interpolation="nearest")
    if reference is not None and len(reference):
        ref = np.asarray(reference, float)
        ax.plot(ref[:, 0], ref[:, 1], color=np.array(REFERENCE_RGB) / 255, lw=1.2, ls="--", label=labels[1])
    ax.plot(traj[:, 0], traj[:, 1], color=np.array(TRAJECTORY_RGB) / 255, lw=1.5, label=labels[0])
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if title:
        ax.set_title(title)
    ax.legend(loc="upper right", fontsize="small")
    fig.savefig(out, dpi=dpi)
    px = ax.transData.transform(traj[:, :2])      # after savefig: the drawn limits
    return np.column_stack([px[:, 0], fig.bbox.height - px[:, 1]])
