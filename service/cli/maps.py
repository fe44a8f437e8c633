"""zenloc status, map save / info / export, relocalize: a running service's robots and their maps."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import typer
from pydantic import ValidationError

from proto.errors import BadInput, DataError, first_problem
from service.cli.common import (Conn, app, _client_settings,
                                console, _fetch_map, _handled, map_app, _need_file, _progress, _write_map, _write_trajectory)


@app.command()
def status(
    connect: Optional[list[str]] = Conn.CONNECT,
    robot: Optional[str] = typer.Option(None, "--robot", help="only this robot"),
    timeout: float = typer.Option(5.0, "--timeout"),
    user: Optional[str] = Conn.USER,
    password_file: Optional[Path] = Conn.PASSWORD,
    tls_ca: Optional[Path] = Conn.TLS_CA,
) -> None:
    """Query a running service's status."""
    with _handled():
        from proto import keys  # noqa: PLC0415
        from proto.models import RobotStatus  # noqa: PLC0415

        from client.robot import fleet_status, query_one  # noqa: PLC0415
        from client.session import open_session  # noqa: PLC0415

        with open_session(_client_settings(connect, user, password_file, tls_ca)) as session:
            if robot is not None:
                robots = [query_one(session, keys.robot_status(robot), RobotStatus, timeout)]
                head = ""
            else:  # every host of a fleet answers for its own robots
                st, hosts = fleet_status(session, timeout)
                robots = st.robots
                head = f"zenloc {st.version}, up {st.uptime_s:.0f} s, {len(robots)} robots" + \
                    (f" on {hosts} hosts" if hosts > 1 else "")
        if head:
            console.print(head, highlight=False)
        for r in robots:
            console.print_json(r.model_dump_json())


@map_app.command("save")
def map_save(
    robot: str = typer.Argument(..., help="robot whose map to save"),
    path: Path = typer.Argument(..., metavar="FILE", help="map file to write (.zlmap)"),
    connect: Optional[list[str]] = Conn.CONNECT,
    timeout: float = typer.Option(60.0, "--timeout"),
    user: Optional[str] = Conn.USER,
    password_file: Optional[Path] = Conn.PASSWORD,
    tls_ca: Optional[Path] = Conn.TLS_CA,
) -> None:
    """Write a robot's graph and keyframe scans to FILE, for `zenloc serve --map FILE`."""
    with _handled():
        from client.session import open_session  # noqa: PLC0415

        with open_session(_client_settings(connect, user, password_file, tls_ca)) as session:
            data = _fetch_map(session, robot, timeout)
        _write_map(path, robot, data)


@map_app.command("info")
def map_info(path: Path = typer.Argument(..., metavar="FILE")) -> None:
    """Summarize a map file."""
    with _handled():
        from service.store import read_map  # noqa: PLC0415

        m = read_map(_need_file(path, "map file"))
        kinds: dict[str, int] = {}
        for f in m.factors:
            kinds[f.kind] = kinds.get(f.kind, 0) + 1
        poses = m.poses()
        lo, hi = (poses[:, :2].min(0), poses[:, :2].max(0)) if len(poses) else (np.zeros(2), np.zeros(2))
        console.print(f"{path}: robot {m.robot}, {len(m.keyframes)} keyframes, {len(m.scans)} scans, factors "
                      f"{kinds}, extent x [{lo[0]:.1f}, {hi[0]:.1f}] m, y [{lo[1]:.1f}, {hi[1]:.1f}] m",
                      highlight=False)


@app.command()
def relocalize(
    robot: str = typer.Argument(..., help="robot to relocalize (on the service's saved map)"),
    x: Optional[float] = typer.Option(None, "--x", help="start prior, m (with --y and --theta)"),
    y: Optional[float] = typer.Option(None, "--y"),
    theta: Optional[float] = typer.Option(None, "--theta", help="rad"),
    sigma_xy: float = typer.Option(1.0, "--sigma-xy"),
    sigma_theta: float = typer.Option(0.35, "--sigma-theta"),
    connect: Optional[list[str]] = Conn.CONNECT,
    timeout: float = typer.Option(30.0, "--timeout"),
    user: Optional[str] = Conn.USER,
    password_file: Optional[Path] = Conn.PASSWORD,
    tls_ca: Optional[Path] = Conn.TLS_CA,
) -> None:
    """Search the saved map for the robot's latest scan (the kidnapped robot)."""
    with _handled():
        from proto import keys  # noqa: PLC0415
        from proto.models import RelocalizeQuery, RelocalizeResult2D  # noqa: PLC0415

        from client.robot import query_one  # noqa: PLC0415
        from client.session import open_session  # noqa: PLC0415

        try:
            q = RelocalizeQuery(x=x, y=y, theta=theta, sigma_xy=sigma_xy, sigma_theta=sigma_theta)
        except ValidationError as exc:
            raise BadInput(f"invalid option: {first_problem(exc)}") from None
        sel = keys.relocalize(robot) + (f"?{q.to_parameters()}" if q.hint else "")
        with open_session(_client_settings(connect, user, password_file, tls_ca)) as session:
            r = query_one(session, sel, RelocalizeResult2D, timeout)
        console.print_json(r.model_dump_json())
        if not r.success:
            raise typer.Exit(4)


def _read_map(path: Path):
    from service.store import read_map  # noqa: PLC0415

    return read_map(_need_file(path, "map file"))


def _occupancy(m, resolution: float, update):
    from maps.occupancy import OccupancyConfig  # noqa: PLC0415

    from pipelines.records import map_occupancy  # noqa: PLC0415

    try:
        return map_occupancy(m, OccupancyConfig(resolution=resolution), progress=update)
    except ValueError as exc:
        raise BadInput(str(exc)) from None


def _write(path: Path, data: bytes | str) -> None:
    try:
        path.write_bytes(data) if isinstance(data, bytes) else path.write_text(data)
    except OSError as exc:
        raise DataError(f"cannot write {path}: {exc}") from None


@map_app.command("export")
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
        from formats.g2o import write_g2o  # noqa: PLC0415

        from pipelines.records import map_posegraph, map_trajectory  # noqa: PLC0415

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
