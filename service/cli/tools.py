"""zenloc register, graph optimize, plot: point clouds, g2o pose graphs, trajectory plots."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.table import Table

from proto.errors import BadInput, DataError, NotReady
from service.cli.common import (TRAJECTORY_FORMAT_HELP, app, console, err_console, graph_app, _handled, _need_file,
                                _progress, _read_trajectory, _write_json)
from service.cli.maps import _occupancy, _read_map

app.add_typer(graph_app, name="graph")


def _matrix_table(title: str, m: np.ndarray, columns: tuple[str, ...] = (), fmt: str = "{:.6g}") -> Table:
    table = Table(title=title, show_header=bool(columns))
    for c in columns or ("",) * m.shape[1]:
        table.add_column(c, justify="right")
    for row in m:
        table.add_row(*(fmt.format(v) for v in row))
    return table


@app.command()
def register(
    source: str = typer.Argument(..., metavar="SOURCE", help="PLY or PCD file, or BAG[:TOPIC] (its first "
                                 "PointCloud2)"),
    target: str = typer.Argument(..., metavar="TARGET", help="the same kinds"),
    zlock: bool = typer.Option(False, "--zlock", help="robot scans on a flat floor, z up: x, y, yaw only"),
    max_distance: Optional[float] = typer.Option(None, "--max-distance", help="m: the final correspondence "
                                                 "distance (default: from the point spacing; with --guess: "
                                                 "GICP's, 0.1; z-lock: its finest stage)"),
    guess: Optional[str] = typer.Option(None, "--guess", help="x,y,theta (m, rad): refine from this pose of the "
                                        "source in the target's frame (default: a global search; z-lock: 0,0,0)"),
    json_out: Optional[Path] = typer.Option(None, "--json", help="write the result as JSON"),
) -> None:
    """Register SOURCE onto TARGET; print the transform (source -> target), its covariance and
    how good it is. A result that fails its checks is reported as FAILED with the reason
    (exit code 4, no answer; --json: success false, transform null)."""
    with _handled():
        from formats.clouds import load_cloud  # noqa: PLC0415
        from frontends.cloud_registration import register_clouds  # noqa: PLC0415

        start = None
        if guess is not None:
            try:
                start = [float(v) for v in guess.split(",")]
            except ValueError:
                start = []
            if len(start) != 3 or not np.isfinite(start).all():
                raise BadInput(f"--guess must be x,y,theta, got {guess!r}")
        reg = register_clouds(load_cloud(source), load_cloud(target), zlock=zlock, max_distance=max_distance,
                              guess=start)
        title = f"{reg.method}: {source} in {target}'s frame"
        if not reg.success:
            title = f"FAILED, not an answer ({'the guess' if zlock else 'best candidate'}): {title}"
        console.print(_matrix_table(title, reg.transform))
        if reg.success:
            console.print(_matrix_table(f"covariance (m, rad): {reg.covariance_model}", reg.covariance, reg.axes,
                                        "{:.3g}"))
        console.print(_quality_line(reg), highlight=False)
        if json_out is not None:
            _write_json(json_out, {"source": source, "target": target, "method": reg.method, "success": reg.success,
                                   "reason": reg.reason,
                                   "transform": reg.transform.tolist() if reg.success else None,
                                   "candidate": reg.transform.tolist(),
                                   "covariance": reg.covariance.tolist() if reg.success else None,
                                   "axes": list(reg.axes), "quality": {k: _finite(v) for k, v in reg.quality.items()},
                                   "fitness": _finite(reg.fitness), "rmse": _finite(reg.rmse),
                                   "covariance_model": reg.covariance_model,
                                   "seconds": reg.seconds, "rejected": reg.rejected})
        if not reg.success:
            err_console.print(f"zenloc: registration FAILED: {reg.reason}", markup=False, highlight=False,
                              soft_wrap=True)
            raise typer.Exit(NotReady.exit_code)


def _finite(v):
    """JSON has no NaN or infinity: null (a failed fit may have no RMSE, a singular one no sigma)."""
    return None if isinstance(v, float) and not np.isfinite(v) else v


def _quality_line(reg) -> str:
    q = reg.quality
    if not q:                                       # z-lock
        return f"fitness {reg.fitness:.3f}, RMSE {reg.rmse * 1000:.3f} mm, {reg.seconds:.2f} s"
    return (f"overlap {100 * q['overlap_source']:.0f} % of the source, {100 * q['overlap_target']:.0f} % of the "
            f"target within {q['inlier_distance'] * 1000:.3g} mm (spacing {q['spacing'] * 1000:.3g} mm), "
            f"sharpness {100 * q['sharpness']:.0f} %, RMSE {q['rmse'] * 1000:.3g} mm, "
            f"{q['agreement']} of {q['hypotheses']} hypotheses agree, runner-up {100 * q['runner_up']:.0f} %, "
            f"1-sigma {q['sigma'] * 1000:.3g} mm, {reg.seconds:.2f} s")


@graph_app.command("optimize")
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
        from formats.g2o import read_g2o, write_g2o  # noqa: PLC0415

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


@app.command("plot")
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
        from evaluation.plot import map_image_of_grid, map_image_of_png, plot_png  # noqa: PLC0415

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
