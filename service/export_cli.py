"""The output commands of the ``zenloc`` CLI (registered by service/cli.py):

    zenloc map export FILE.zlmap [--png OUT.png] [--g2o OUT.g2o] [--tum OUT.tum] [--kitti OUT.kitti]
    zenloc graph optimize IN.g2o OUT.g2o [--robust]
    zenloc plot TRAJ [--reference REF.tum] [--map MAP.png|FILE.zlmap] [--out plot.png]
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import typer

from .cli import TRAJECTORY_FORMAT_HELP, _handled, _need_file, _progress, _read_trajectory, _write_trajectory, console
from .errors import BadInput, DataError

def _read_map(path: Path):
    from .store import read_map  # noqa: PLC0415

    return read_map(_need_file(path, "map file"))


def _occupancy(m, resolution: float, update):
    from graph.occupancy import OccupancyConfig  # noqa: PLC0415

    from .export import map_occupancy  # noqa: PLC0415

    try:
        return map_occupancy(m, OccupancyConfig(resolution=resolution), progress=update)
    except ValueError as exc:
        raise BadInput(str(exc)) from None


def _write(path: Path, data: bytes | str) -> None:
    try:
        path.write_bytes(data) if isinstance(data, bytes) else path.write_text(data)
    except OSError as exc:
        raise DataError(f"cannot write {path}: {exc}") from None


def register(app: typer.Typer, map_app: typer.Typer) -> None:
    graph_app = typer.Typer(help="Pose graphs in g2o files: optimize one with zenloc's batch solver.",
                            no_args_is_help=True)
    app.add_typer(graph_app, name="graph")
    map_app.command("export")(map_export)
    graph_app.command("optimize")(graph_optimize)
    app.command("plot")(plot)


def map_export(
    path: Path = typer.Argument(..., metavar="FILE.zlmap", help="a saved map (zenloc map save, --map-out, --data-dir)"),
    png: Optional[Path] = typer.Option(None, "--png", help="occupancy grid PNG (and map_server's YAML beside it)"),
    g2o: Optional[Path] = typer.Option(None, "--g2o", help="the pose graph: keyframes and factors (information "
                                       "= inverse covariance)"),
    tum: Optional[Path] = typer.Option(None, "--tum", help="every scan's pose, TUM"),
    kitti: Optional[Path] = typer.Option(None, "--kitti", help="every scan's pose, KITTI"),
    resolution: float = typer.Option(0.05, "--resolution", help="m per occupancy cell"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar on stderr"),
) -> None:
    """Write a saved map's occupancy grid, pose graph and trajectory for other tools."""
    with _handled():
        if not any((png, g2o, tum, kitti)):
            raise BadInput("nothing to export: give --png, --g2o, --tum and/or --kitti")
        from graph.g2o import write_g2o  # noqa: PLC0415

        from .export import map_posegraph, map_trajectory  # noqa: PLC0415

        m = _read_map(path)
        if not m.keyframes:
            raise DataError(f"{path} has no keyframes")
        done = []
        if g2o is not None:
            g = map_posegraph(m)
            try:
                write_g2o(g2o, g)
            except OSError as exc:
                raise DataError(f"cannot write {g2o}: {exc}") from None
            done.append(f"{g.num_poses} poses, {g.num_edges} edges -> {g2o}")
        if tum is not None or kitti is not None:
            stamps, poses = map_trajectory(m)
            for out, fmt in ((tum, "tum"), (kitti, "kitti")):
                if out is not None:
                    _write_trajectory(out, stamps, poses, fmt)
                    done.append(f"{len(stamps)} poses -> {out}")
        if png is not None:
            beams = sum(len(k.points) for k in m.keyframes)
            with _progress(beams, "occupancy grid", progress and beams > 200_000, unit="beam samples") as update:
                grid = _occupancy(m, resolution, update)
            _write(png, grid.to_png())
            _write(png.with_suffix(".yaml"), grid.map_server_yaml(png.name))
            h, w = grid.shape
            done.append(f"{w} x {h} cells at {resolution:g} m -> {png} (+ {png.with_suffix('.yaml').name})")
        console.print(f"{path}: robot {m.robot}\n  " + "\n  ".join(done), highlight=False)


def graph_optimize(
    source: Path = typer.Argument(..., metavar="IN.g2o", help="g2o (or TORO .graph) pose graph, 2D or 3D"),
    out: Path = typer.Argument(..., metavar="OUT.g2o", help="the optimized graph"),
    robust: bool = typer.Option(False, "--robust", help="reject false loop closures (pairwise consistency, "
                                "then GNC with truncated least squares); OUT keeps the edges kept"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar on stderr"),
) -> None:
    """Optimize a g2o pose graph with zenloc's batch solver (chordal initialization, then LM;
    LM from the file's own guess too when that is cheap or the first result is in doubt: the
    lower error wins, and `init` says which)."""
    with _handled():
        from graph.batch import BatchConfig, SolveError, solve  # noqa: PLC0415
        from graph.g2o import read_g2o, write_g2o  # noqa: PLC0415

        _need_file(source, "pose graph")
        big = source.stat().st_size > 2_000_000
        with _progress(3, f"optimize {source.name}", progress and big, unit="steps") as update:
            try:
                g = read_g2o(source)
            except (OSError, ValueError) as exc:
                raise DataError(f"cannot read {source}: {exc}") from None
            update(1, 3)
            try:
                r = solve(g, BatchConfig(robust=robust))
            except SolveError as exc:
                raise DataError(f"cannot optimize {source}: {exc}") from None
            update(2, 3)
            result = g.with_poses(r.rotations, r.translations)
            if robust:
                result = result.subset(r.kept)
            try:
                write_g2o(out, result)
            except OSError as exc:
                raise DataError(f"cannot write {out}: {exc}") from None
            update(3, 3)
        dropped = f", {g.num_edges - result.num_edges} edges rejected" if robust else ""
        parts = f", {r.components} connected components" if r.components > 1 else ""
        for note in g.notes:
            console.print(f"{source.name}: note: {note}", highlight=False)
        console.print(f"{source.name}: {g.num_poses} poses, {g.num_edges} edges ({g.dim}D){parts}, "
                      f"init {r.init_summary()}, {r.iterations} LM iterations, error {r.error:.6g}{dropped}, "
                      f"{r.seconds['total']:.2f} s -> {out}", highlight=False)


def plot(
    trajectory: Path = typer.Argument(..., metavar="TRAJ", help="trajectory (TUM or KITTI)"),
    reference: Optional[Path] = typer.Option(None, "--reference", help="ground truth / reference trajectory"),
    map_file: Optional[Path] = typer.Option(None, "--map", help="MAP.png (zenloc's, or map_server's with its "
                                            "YAML) or a saved map FILE.zlmap, drawn underneath"),
    out: Path = typer.Option(Path("plot.png"), "--out", help="PNG to write"),
    fmt: Optional[str] = typer.Option(None, "--format", help="TRAJ and REF: " + TRAJECTORY_FORMAT_HELP),
    size: float = typer.Option(8.0, "--size", min=1.0, max=40.0, help="inches (square)"),
    dpi: int = typer.Option(100, "--dpi", min=20, max=600),
    resolution: float = typer.Option(0.05, "--resolution", help="m per cell when drawing a .zlmap's grid"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar on stderr"),
) -> None:
    """Draw a trajectory, its reference and the map into one PNG."""
    with _handled():
        from .plot import map_image_of_grid, map_image_of_png, plot_png  # noqa: PLC0415

        _, poses = _read_trajectory(trajectory, fmt)
        ref = _read_trajectory(reference, fmt, "reference")[1] if reference is not None else None
        image = None
        if map_file is not None:
            _need_file(map_file, "map")
            if map_file.suffix.lower() == ".png":
                try:
                    image = map_image_of_png(map_file)
                except (OSError, ValueError) as exc:
                    raise DataError(f"cannot use {map_file} as a map: {exc}") from None
            else:
                m = _read_map(map_file)
                beams = sum(len(k.points) for k in m.keyframes)
                with _progress(beams, "occupancy grid", progress and beams > 200_000, unit="beam samples") as update:
                    image = map_image_of_grid(_occupancy(m, resolution, update))
        try:
            plot_png(out, poses, reference=ref, map_image=image, size=(size, size), dpi=dpi,
                     labels=(trajectory.name, reference.name if reference is not None else "reference"),
                     title=trajectory.stem)
        except OSError as exc:
            raise DataError(f"cannot write {out}: {exc}") from None
        console.print(f"{len(poses)} poses{' + reference' if ref is not None else ''}"
                      f"{' over ' + map_file.name if map_file is not None else ''} -> {out}", highlight=False)
