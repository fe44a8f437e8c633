"""zenloc replay, run, convert, eval: logs and bags through a service, and their figures."""

from __future__ import annotations

import resource
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.table import Table

from evaluation.relations import CARTOGRAPHER_PUBLISHED, evaluate, relations_within
from proto.errors import BadInput, DataError
from service.cli.common import (Conn, LOG_HELP, MATCHER_HELP, ODOM_TOPIC_OPT, SCAN_TOPIC_OPT, TRAJECTORY_FORMAT_HELP, app, _client_settings, console, _dataset,
                                _default_robot, _fetch_map, _handled, _metric_dict, _need_file, _need_input, _replay_any, _progress,
                                _read_input, _read_log, _read_relations, _read_trajectory, _setup_logging,
                                _trajectory_format, _write_json, _write_map, _write_trajectory)
from service.cli.serve import _load_config


def _latency_summary(result) -> Optional[dict]:
    lat = result.pose_latency_ms
    if lat is None:
        return None
    out = {"count": int(len(lat)), "errors": result.pose_probe_errors, "timeouts": result.pose_probe_timeouts}
    if len(lat):
        out.update(p50=float(np.percentile(lat, 50)), p99=float(np.percentile(lat, 99)), max=float(lat.max()))
    return out


def _fmt_metric(m: dict) -> tuple[str, str]:
    return (f"{m['trans_mean']:.4f} ± {m['trans_std']:.4f}", f"{m['rot_mean_deg']:.3f} ± {m['rot_std_deg']:.3f}")


def _print_accuracy(rows: list[tuple[str, dict, str]]) -> None:
    table = Table(title="relation error (Kümmerle et al. 2009)")
    table.add_column("", no_wrap=True)
    table.add_column("translation (m)", justify="right", no_wrap=True)
    table.add_column("rotation (deg)", justify="right", no_wrap=True)
    table.add_column("relations", justify="right")
    for label, m, count in rows:
        table.add_row(label, *_fmt_metric(m), count)
    console.print(table)


def _print_replay_summary(result, figures: dict) -> None:
    table = Table(title=f"replay of robot {result.robot!r}", show_header=False)
    table.add_column("")
    table.add_column("", justify="right")
    table.add_row("scans acked / total", f"{result.scans_acked} / {result.scans_total}")
    table.add_row("scans refused", str(result.scans_refused))
    table.add_row("odometry sent", str(result.odom_sent))
    errs = result.errors_by_code()
    table.add_row("error replies", ", ".join(f"{k}: {v}" for k, v in sorted(errs.items())) or "0")
    table.add_row("wall clock", f"{result.wall_s:.1f} s")
    table.add_row("data duration", f"{result.data_s:.1f} s")
    table.add_row("speed-up", f"{result.speedup:.1f}x real time")
    if len(result.processing_ms):
        table.add_row("service time per scan", f"{result.processing_ms.mean():.1f} ms mean, "
                      f"{np.percentile(result.processing_ms, 99):.1f} ms p99")
    if "peak_rss_mb" in figures:
        table.add_row("peak RSS", f"{figures['peak_rss_mb']:.0f} MB (service + replay "
                      f"{figures['peak_rss_main_mb']:.0f}, pipeline process {figures['peak_rss_pipeline_mb']:.0f})")
    lat = figures.get("pose_latency_ms")
    if lat is not None:
        extra = f"; {lat['errors']} not answered yet" if lat["errors"] else ""
        extra += f"; {lat['timeouts']} timed out" if lat["timeouts"] else ""
        if lat["count"]:
            table.add_row("pose query p50 / p99", f"{lat['p50']:.2f} / {lat['p99']:.2f} ms "
                          f"({lat['count']} queries{extra})")
        else:
            table.add_row("pose query", f"no successful query{extra}")
    console.print(table)


def _report(result, log_path: Path, relations: Optional[np.ndarray], figures: dict,
            trajectory_out: Optional[Path], partial: bool, trajectory_format: Optional[str] = None) -> None:
    if trajectory_out is not None:
        _write_trajectory(trajectory_out, result.stamps, result.poses, trajectory_format)
        figures["trajectory_out"] = str(trajectory_out)
    if relations is not None:
        if not len(result.stamps):
            raise DataError("the service accepted no scan: nothing to evaluate")
        rel = relations_within(relations, result.stamps)
        ours = evaluate(result.stamps, result.poses, rel)
        odom = evaluate(result.stamps, result.odom_poses, rel)
        figures["zenloc"], figures["odometry"] = _metric_dict(ours), _metric_dict(odom)
        rows = [("zenloc", figures["zenloc"], str(ours.count)),
                ("odometry alone", figures["odometry"], str(odom.count))]
        published = CARTOGRAPHER_PUBLISHED.get(_dataset(log_path))
        if published is not None:
            figures["cartographer_published"] = dict(published)
            rows.append(("Cartographer (paper)", published, "-"))
        _print_accuracy(rows)
        if published is not None and partial:
            console.print("Cartographer: figures published for the whole log (Hess et al. 2016), "
                          "not this segment", style="dim", highlight=False)
    _print_replay_summary(result, figures)


def _figures(result, log_path: Path, seconds: Optional[float]) -> dict:
    out = {
        "log": str(log_path),
        "robot": result.robot,
        "seconds": seconds,
        "scans_total": result.scans_total,
        "scans_sent": result.scans_sent,
        "scans_acked": result.scans_acked,
        "scans_refused": result.scans_refused,
        "odom_sent": result.odom_sent,
        "errors": result.errors_by_code(),
        "wall_s": result.wall_s,
        "duration_s": result.data_s,
        "speedup": result.speedup,
    }
    if len(result.processing_ms):
        out["processing_ms"] = {"mean": float(result.processing_ms.mean()),
                                "p99": float(np.percentile(result.processing_ms, 99))}
        # Where the wall time went: the pipeline's own time per scan (frontend, graph, loop
        # searches on the scan path), the rest is transport, validation, the store and waiting.
        out["pipeline_s"] = float(result.processing_ms.sum() / 1e3)
    out["pose_latency_ms"] = _latency_summary(result)
    return out


def _peak_rss(figures: dict) -> None:
    """Peak RSS of this process and of the largest finished child (the service's pipeline
    worker process: one, ``--pool 1``); ``peak_rss_mb`` is their sum, an upper bound of the
    run's footprint."""
    kib = 1024.0  # ru_maxrss is in KiB on Linux
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / kib
    child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / kib
    figures.update(peak_rss_mb=own + child, peak_rss_main_mb=own, peak_rss_pipeline_mb=child)


@app.command()
def replay(
    log_path: Path = typer.Argument(..., metavar="LOG", help=LOG_HELP),
    robot: Optional[str] = typer.Option(None, "--robot", help="robot name (default: from the log's file name)"),
    connect: Optional[list[str]] = Conn.CONNECT,
    mode: str = typer.Option("peer", "--mode", help="zenoh mode of this session: peer or client"),
    realtime: bool = typer.Option(False, "--realtime", help="pace by the log's stamps"),
    seconds: Optional[float] = typer.Option(None, "--seconds", help="replay only the first N s of the log"),
    trajectory_out: Optional[Path] = typer.Option(None, "--trajectory-out", help="write the trajectory (TUM "
                                                  "or KITTI, see --format)"),
    trajectory_format: Optional[str] = typer.Option(None, "--format", help=TRAJECTORY_FORMAT_HELP),
    relations: Optional[Path] = typer.Option(None, "--relations", help="ground-truth relations to evaluate on"),
    window: int = typer.Option(8, "--window", min=1, help="scans in flight before waiting for acks"),
    timeout: float = typer.Option(30.0, "--timeout", help="seconds to wait for an ack or the service"),
    json_out: Optional[Path] = typer.Option(None, "--json", help="write the figures as JSON"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar on stderr"),
    scan_topic: Optional[str] = SCAN_TOPIC_OPT,
    odom_topic: Optional[str] = ODOM_TOPIC_OPT,
    user: Optional[str] = Conn.USER,
    password_file: Optional[Path] = Conn.PASSWORD,
    tls_ca: Optional[Path] = Conn.TLS_CA,
    log_level: str = typer.Option("WARNING", "--log-level"),
) -> None:
    """Replay a CARMEN log or a ROS bag to a running service; print and save the result."""
    with _handled():
        _setup_logging(log_level)
        trajectory_format = _trajectory_format(trajectory_out, trajectory_format)
        from client.session import open_session  # noqa: PLC0415

        data = _read_input(log_path, seconds, scan_topic, odom_topic)
        rel = _read_relations(relations) if relations is not None else None
        name = robot or _default_robot(log_path)
        if user is not None and user != name:
            raise BadInput(f"logged in as {user!r} but replaying as robot {name!r}: the router only lets "
                           f"{user!r} publish under zenloc/{user}/ (use --robot {user})")
        settings = _client_settings(connect, user, password_file, tls_ca, mode)
        with open_session(settings) as session, _progress(len(data.scans), f"replay {name}", progress) as update:
            result = _replay_any(session, name, data, realtime=realtime, window=window, timeout=timeout,
                                 connect_timeout=min(timeout, 10.0), progress=update)
        figures = _figures(result, log_path, seconds)
        _report(result, log_path, rel, figures, trajectory_out, partial=seconds is not None,
                trajectory_format=trajectory_format)
        if json_out is not None:
            _write_json(json_out, figures)


@app.command()
def run(
    log_path: Path = typer.Argument(..., metavar="LOG", help=LOG_HELP),
    relations: Optional[Path] = typer.Option(None, "--relations", help="ground-truth relations to evaluate on"),
    trajectory_out: Optional[Path] = typer.Option(None, "--trajectory-out", help="write the trajectory (TUM "
                                                  "or KITTI, see --format)"),
    trajectory_format: Optional[str] = typer.Option(None, "--format", help=TRAJECTORY_FORMAT_HELP),
    seconds: Optional[float] = typer.Option(None, "--seconds", help="only the first N s of the log"),
    realtime: bool = typer.Option(False, "--realtime", help="pace by the log's stamps"),
    probe_latency: bool = typer.Option(False, "--probe-latency", help="query the pose every 20 ms meanwhile"),
    json_out: Optional[Path] = typer.Option(None, "--json", help="write the figures as JSON"),
    robot: Optional[str] = typer.Option(None, "--robot", help="robot name (default: from the log's file name)"),
    window: int = typer.Option(8, "--window", min=1, help="scans in flight before waiting for acks"),
    timeout: float = typer.Option(60.0, "--timeout", help="seconds to wait for an ack"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar on stderr"),
    config: Optional[Path] = typer.Option(None, "--config", help="service config JSON (its pipeline part is used)"),
    matcher: Optional[str] = typer.Option(None, "--matcher", help=MATCHER_HELP),
    map_out: Optional[Path] = typer.Option(None, "--map-out", help="save the map made from the log "
                                           "(for zenloc serve --map)"),
    pool: int = typer.Option(1, "--pool", min=1, help="the service's worker processes (one robot: one)"),
    scan_topic: Optional[str] = SCAN_TOPIC_OPT,
    odom_topic: Optional[str] = ODOM_TOPIC_OPT,
    log_level: str = typer.Option("WARNING", "--log-level"),
) -> None:
    """Service and replay (a CARMEN log or a ROS bag) in one process, over two zenoh sessions on loopback."""
    with _handled():
        _setup_logging(log_level)
        trajectory_format = _trajectory_format(trajectory_out, trajectory_format)
        from service.server import ZenlocService  # noqa: PLC0415
        from client.session import loopback_pair, open_session  # noqa: PLC0415

        _need_input(log_path)
        if relations is not None:
            _need_file(relations, "relations file")
        name = robot or _default_robot(log_path)
        cfg = _load_config(config, matcher)
        service_settings, robot_settings = loopback_pair()
        # the service first: its worker process imports the pipeline while the log is read
        with ZenlocService(service_settings, cfg.pipeline, pool=pool) as service, \
                open_session(robot_settings) as session:
            data = _read_input(log_path, seconds, scan_topic, odom_topic)
            rel = _read_relations(relations) if relations is not None else None
            with _progress(len(data.scans), f"zenloc {name}", progress) as update:
                result = _replay_any(session, name, data, realtime=realtime, window=window, timeout=timeout,
                                     progress=update, probe_latency=probe_latency)
            status = service.robot_status(name)
            map_data = _fetch_map(session, name, timeout) if map_out is not None else None
        figures = _figures(result, log_path, seconds)
        figures["matcher"] = service.pipeline_json()["mapping"]["laser"]["matcher"]
        figures["keyframes"] = status.keyframes
        figures["loop_closures"] = {"accepted": status.loop_closures_accepted,
                                    "rejected": status.loop_closures_rejected,
                                    "pending": status.loop_closures_pending,
                                    "precision": status.loop_precision}
        _peak_rss(figures)
        _report(result, log_path, rel, figures, trajectory_out, partial=seconds is not None,
                trajectory_format=trajectory_format)
        precision = "-" if status.loop_precision is None else f"{100 * status.loop_precision:.1f} %"
        console.print(f"{status.keyframes} keyframes, loop closures {status.loop_closures_accepted} accepted / "
                      f"{status.loop_closures_rejected} rejected, precision {precision} (held by the final "
                      "solution within 20 cm and 1 deg)", highlight=False)
        if json_out is not None:
            _write_json(json_out, figures)
        if map_data is not None:
            _write_map(map_out, name, map_data)


@app.command()
def convert(
    log_path: Path = typer.Argument(..., metavar="LOG", help="CARMEN log (.clf, .gz or .bz2)"),
    out: Path = typer.Argument(..., metavar="OUT", help="the bag: OUT.bag is ROS 1, anything else a ROS 2 "
                               "bag directory"),
    storage: str = typer.Option("sqlite3", "--storage", help="ROS 2 storage: sqlite3 (.db3) or mcap"),
    seconds: Optional[float] = typer.Option(None, "--seconds", help="only the first N s of the log"),
) -> None:
    """Write a CARMEN log as a ROS bag: /scan, /odom, /tf (odom -> base_link), /tf_static (the laser)."""
    with _handled():
        from formats.rosbag import read_bag, write_ros1_bag, write_ros2_bag  # noqa: PLC0415

        data = _read_log(log_path, seconds)
        if out.suffix == ".bag":
            write_ros1_bag(out, data)
        else:
            write_ros2_bag(out, data, storage=storage)
        bag = read_bag(out)
        console.print(f"{out}: {len(bag.scans)} scans on {bag.scan_topic}, {len(bag.odometry)} odometry "
                      f"on {bag.odom_source}, {bag.duration:.1f} s", highlight=False)


@app.command("eval")
def eval_cmd(
    trajectory: Path = typer.Argument(..., metavar="TRAJ.tum", help="TUM trajectory (t x y z qx qy qz qw)"),
    relations: Path = typer.Option(..., "--relations", help="ground-truth relations file"),
    within_span: bool = typer.Option(False, "--within-span",
                                     help="only relations inside the trajectory's time span"),
) -> None:
    """Relation error of any TUM trajectory."""
    with _handled():
        stamps, poses = _read_trajectory(trajectory, "tum")
        rel = _read_relations(relations)
        if within_span:
            rel = relations_within(rel, stamps)
        e = evaluate(stamps, poses, rel)
        console.print(f"{trajectory.name}: {e.row()}", highlight=False)
