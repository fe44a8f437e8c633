"""The ``zenloc`` command line.

    zenloc serve   [--listen tcp/0.0.0.0:7447] [--connect EP] [--mode peer] [--config FILE.json]
    zenloc replay  LOG [--robot NAME] [--connect tcp/127.0.0.1:7447] [--realtime]
                   [--trajectory-out FILE.tum] [--relations FILE]
    zenloc run     LOG [--relations FILE] [--trajectory-out FILE] [--seconds N] [--realtime]
                   [--probe-latency] [--json FILE]
    zenloc eval    TRAJ.tum --relations FILE
    zenloc status  [--connect EP] [--robot NAME]
    zenloc map save ROBOT FILE [--connect EP]      zenloc map info FILE
    zenloc map export FILE.zlmap [--png OUT.png] [--g2o OUT.g2o] [--tum OUT.tum] [--kitti OUT.kitti]
    zenloc graph optimize IN.g2o OUT.g2o [--robust]
    zenloc plot TRAJ [--reference REF.tum] [--map MAP.png|FILE.zlmap] [--out plot.png]
    zenloc relocalize ROBOT [--x X --y Y --theta T] [--connect EP]
    zenloc convert LOG OUT                        a CARMEN log as a ROS 2 bag (OUT.bag: ROS 1)
    zenloc register SOURCE TARGET [--guess X,Y,T] [--zlock] [--max-distance M] [--json FILE]
    zenloc serve ... [--data-dir DIR | --map FILE]
    zenloc router  [--listen tls/0.0.0.0:7447] [--users FILE] [--tls-cert F --tls-key F]
    zenloc certs   DIR --host NAME [--host ADDR ...]

Every command that connects takes --user/--password-file/--tls-ca (or ZENLOC_USER,
ZENLOC_PASSWORD_FILE, ZENLOC_TLS_CA) to log in to a secured router or service.

Errors end the command with one line on stderr (``zenloc: error: ...``) and an
exit code from one table (see ``exit_code``):

    0 ok · 1 internal error · 2 bad input or usage · 3 backpressure · 4 not ready or no
    answer (``zenloc register``: the registration failed its checks) · 5 service unavailable
    (zenoh) · 6 data error (missing/unreadable file) · 130 interrupted
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import resource
import signal
import sys
import threading
from pathlib import Path
from typing import Callable, Iterator, Optional

import numpy as np
import typer
from pydantic import ValidationError
from rich.console import Console
from rich.table import Table

from proto.errors import ProtoError

from .errors import BadInput, DataError, NotReady, ZenlocError, first_problem

__all__ = ["app", "exit_code", "CARTOGRAPHER_PUBLISHED", "relations_within"]

app = typer.Typer(
    name="zenloc",
    help="Factor-graph localization over zenoh: 2D laser + odometry in, fused poses out.",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
console = Console()
err_console = Console(stderr=True)
log = logging.getLogger("zenloc.cli")

#: Cartographer's published relation errors (Hess et al. 2016, Table I): m and deg, mean ± std
CARTOGRAPHER_PUBLISHED = {
    "intel": {"trans_mean": 0.0229, "trans_std": 0.0239, "rot_mean_deg": 0.453, "rot_std_deg": 1.335},
    "fr079": {"trans_mean": 0.0452, "trans_std": 0.0354, "rot_mean_deg": 0.538, "rot_std_deg": 0.718},
}

EXIT_INTERNAL = 1
EXIT_BAD_INPUT = BadInput.exit_code
EXIT_UNAVAILABLE = 5
EXIT_DATA = DataError.exit_code
EXIT_INTERRUPTED = 130


# --------------------------------------------------------------------------- errors


def exit_code(exc: BaseException) -> tuple[int, str]:
    """(exit code, one-line message) for any exception: the one place errors map to codes."""
    import zenoh  # noqa: PLC0415 (keep `zenloc eval` light)

    if isinstance(exc, ZenlocError):
        return exc.exit_code, str(exc) or type(exc).__name__
    if isinstance(exc, ProtoError):
        return EXIT_BAD_INPUT, f"[{exc.code}] {exc}"
    if isinstance(exc, ValidationError):
        first = exc.errors(include_url=False)[0]
        where = ".".join(str(p) for p in first.get("loc", ())) or exc.title
        return EXIT_BAD_INPUT, f"invalid {exc.title}: {where}: {first.get('msg')}"
    if isinstance(exc, zenoh.ZError):
        return EXIT_UNAVAILABLE, f"zenoh: {exc}"
    if isinstance(exc, FileNotFoundError):
        return EXIT_DATA, f"file not found: {exc.filename or exc}"
    if isinstance(exc, KeyboardInterrupt):
        return EXIT_INTERRUPTED, "interrupted"
    return EXIT_INTERNAL, f"internal error: {type(exc).__name__}: {exc}"


@contextlib.contextmanager
def _handled() -> Iterator[None]:
    try:
        yield
    except typer.Exit:
        raise
    except (Exception, KeyboardInterrupt) as exc:
        code, message = exit_code(exc)
        if code == EXIT_INTERNAL:
            log.debug("internal error", exc_info=exc)
        err_console.print(f"zenloc: error: {message}", markup=False, highlight=False, soft_wrap=True)
        raise typer.Exit(code) from None


def _setup_logging(level: str, rich_output: bool = True) -> None:
    import zenoh  # noqa: PLC0415

    zenoh.try_init_log_from_env()  # RUST_LOG=... for zenoh's own logs
    numeric = logging.getLevelName(level.upper())
    if not isinstance(numeric, int):
        raise BadInput(f"unknown log level {level!r} (use DEBUG, INFO, WARNING or ERROR)")
    if rich_output:
        from rich.logging import RichHandler  # noqa: PLC0415

        handler: logging.Handler = RichHandler(console=err_console, show_path=False, show_time=False)
        handler.setFormatter(logging.Formatter("%(message)s"))
    else:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(numeric)


# --------------------------------------------------------------------------- data loading


def _need_file(path: Path, what: str) -> Path:
    if not path.exists():
        raise DataError(f"{what} not found: {path}")
    if not path.is_file():
        raise DataError(f"{what} is not a file: {path}")
    return path


def _read_log(path: Path, seconds: Optional[float]):
    from .carmen import read_carmen  # noqa: PLC0415

    _need_file(path, "log")
    if seconds is not None and seconds <= 0:
        raise BadInput("--seconds must be > 0")
    try:
        data = read_carmen(path, max_seconds=seconds)
    except (OSError, EOFError, ValueError) as exc:
        raise DataError(f"cannot read log {path}: {exc}") from None
    if not data.scans:
        raise DataError(f"log {path} has no laser scans")
    return data


def _read_relations(path: Path) -> np.ndarray:
    from .metrics import load_relations  # noqa: PLC0415

    _need_file(path, "relations file")
    try:
        return load_relations(path)
    except (OSError, ValueError) as exc:
        raise DataError(f"cannot read relations {path}: {exc}") from None


def _read_trajectory(path: Path, fmt: Optional[str] = None, what: str = "trajectory") -> tuple[np.ndarray, np.ndarray]:
    """(stamps, poses) of a TUM or KITTI file (service/trajectory_io.py; KITTI rows are numbered)."""
    from .trajectory_io import format_of, read_trajectory  # noqa: PLC0415

    _need_file(path, what)
    try:
        fmt = format_of(path, fmt)
    except ValueError as exc:
        raise BadInput(f"--format: {exc}") from None
    try:
        stamps, poses = read_trajectory(path, fmt)
    except (OSError, ValueError) as exc:
        raise DataError(f"cannot read {fmt.upper()} {what} {path}: {exc}") from None
    if not len(stamps):
        raise DataError(f"{what} {path} is empty")
    return stamps, poses


def _write_trajectory(path: Path, stamps: np.ndarray, poses: np.ndarray, fmt: Optional[str] = None) -> None:
    from .trajectory_io import write_trajectory  # noqa: PLC0415

    try:
        write_trajectory(path, stamps, poses, fmt)
    except OSError as exc:
        raise DataError(f"cannot write {path}: {exc}") from None


def _trajectory_format(path: Optional[Path], fmt: Optional[str]) -> Optional[str]:
    """The format --trajectory-out gets, checked before any work; None without the file."""
    from .trajectory_io import format_of  # noqa: PLC0415

    if path is None:
        if fmt is not None:
            raise BadInput("--format needs --trajectory-out")
        return None
    try:
        return format_of(path, fmt)
    except ValueError as exc:
        raise BadInput(f"--format: {exc}") from None


TRAJECTORY_FORMAT_HELP = "trajectory file format: tum or kitti (default: from the extension, .kitti: KITTI, else TUM)"


def relations_within(relations: np.ndarray, stamps: np.ndarray) -> np.ndarray:
    """Relations whose two stamps both lie within the span of ``stamps``."""
    lo, hi = float(np.min(stamps)), float(np.max(stamps))
    t1, t2 = relations[:, 0], relations[:, 1]
    return relations[(t1 >= lo) & (t1 <= hi) & (t2 >= lo) & (t2 <= hi)]


def _evaluate(stamps: np.ndarray, poses: np.ndarray, relations: np.ndarray):
    from .metrics import MissingPoseError, relation_error  # noqa: PLC0415

    if not len(relations):
        raise DataError("no ground-truth relation falls within the trajectory's time span")
    try:
        return relation_error(stamps, poses, relations)
    except MissingPoseError as exc:
        raise DataError(f"trajectory does not cover the relations: {exc.args[0] if exc.args else exc}") from None


def _dataset(path: Path) -> str:
    return path.name.split(".")[0].lower()


def _default_robot(path: Path) -> str:
    name = re.sub(r"[^A-Za-z0-9_-]", "_", path.name.split(".")[0])[:64]
    return name or "robot"


def _metric_dict(e) -> dict:
    return {"trans_mean": e.trans_mean, "trans_std": e.trans_std, "rot_mean_deg": e.rot_mean_deg,
            "rot_std_deg": e.rot_std_deg, "count": e.count}


# --------------------------------------------------------------------------- progress


@contextlib.contextmanager
def _progress(total: int, label: str, enabled: bool = True,
              unit: str = "scans acked") -> Iterator[Callable[[int, int], None]]:
    if not enabled:
        yield lambda done, total: None
        return
    from rich.progress import (  # noqa: PLC0415
        BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn)

    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn(unit), TimeElapsedColumn(), TimeRemainingColumn(),
                  console=err_console, transient=False) as bar:
        task = bar.add_task(label, total=total)

        def update(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        yield update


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
        ours = _evaluate(result.stamps, result.poses, rel)
        odom = _evaluate(result.stamps, result.odom_poses, rel)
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
    out["pose_latency_ms"] = _latency_summary(result)
    return out


def _peak_rss(figures: dict) -> None:
    """Peak RSS of this process and of the largest finished child (the robot's pipeline
    process); ``peak_rss_mb`` is their sum, an upper bound of the run's footprint."""
    kib = 1024.0  # ru_maxrss is in KiB on Linux
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / kib
    child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / kib
    figures.update(peak_rss_mb=own + child, peak_rss_main_mb=own, peak_rss_pipeline_mb=child)


def _write_json(path: Path, figures: dict) -> None:
    try:
        path.write_text(json.dumps(figures, indent=2) + "\n")
    except OSError as exc:
        raise DataError(f"cannot write {path}: {exc}") from None


# --------------------------------------------------------------------------- connecting

USER_OPT = typer.Option(None, "--user", envvar="ZENLOC_USER",
                        help="account to log in with (a router or service started with --users)")
PASSWORD_OPT = typer.Option(None, "--password-file", envvar="ZENLOC_PASSWORD_FILE",
                            help="file whose first line is the account's password")
TLS_CA_OPT = typer.Option(None, "--tls-ca", envvar="ZENLOC_TLS_CA",
                          help="CA certificate (PEM) that signed the router's, for tls/ endpoints")


def _client_settings(connect: Optional[list[str]], user: Optional[str], password_file: Optional[Path],
                     tls_ca: Optional[Path], mode: str = "peer"):
    """Settings of a session that connects to the service (or its router), logged in if asked."""
    from .session import DEFAULT_CONNECT, TlsSettings, ZenohSettings  # noqa: PLC0415

    try:
        return ZenohSettings(mode=mode, connect=connect or DEFAULT_CONNECT, user=user, password_file=password_file,
                             tls=TlsSettings(root_ca=tls_ca) if tls_ca is not None else None)
    except ValidationError as exc:
        raise BadInput(f"invalid option: {first_problem(exc)}") from None


# --------------------------------------------------------------------------- commands


MAX_RATE_HELP = ("flood guard (zenoh downsampling): a robot session's odom or scan message that comes sooner "
                 "than 1/HZ after its previous one is dropped before the service sees it, silently; set it above "
                 "any sensor's rate and burst (off by default)")
MATCHER_HELP = "2D scan matcher: icp, cox, ccf, idc or combined (overrides the config's pipeline.laser.matcher)"


@app.command()
def serve(
    listen: Optional[list[str]] = typer.Option(None, "--listen", help="endpoint to listen on (repeatable); "
                                               "default tcp/0.0.0.0:7447"),
    connect: Optional[list[str]] = typer.Option(None, "--connect", help="endpoint to connect to (repeatable)"),
    mode: Optional[str] = typer.Option(None, "--mode", help="zenoh mode: peer, client or router (default: peer)"),
    config: Optional[Path] = typer.Option(None, "--config", help="service config JSON (zenoh, pipeline, "
                                          "max_queue, ...); flags override it"),
    scouting: Optional[bool] = typer.Option(None, "--scouting/--no-scouting",
                                            help="UDP multicast discovery (default: off)"),
    max_queue: Optional[int] = typer.Option(None, "--max-queue", help="messages queued per robot (default: 256)"),
    status_every: Optional[float] = typer.Option(None, "--status-every", help="seconds between status lines"),
    matcher: Optional[str] = typer.Option(None, "--matcher", help=MATCHER_HELP),
    data_dir: Optional[Path] = typer.Option(None, "--data-dir", help="keep every robot's map in DIR "
                                            "(written before each scan is acked; resumed on restart)"),
    map_file: Optional[Path] = typer.Option(None, "--map", help="localize every robot on this saved map "
                                            "(zenloc map save), frozen, instead of mapping"),
    user: Optional[str] = USER_OPT,
    password_file: Optional[Path] = PASSWORD_OPT,
    tls_ca: Optional[Path] = TLS_CA_OPT,
    users: Optional[Path] = typer.Option(None, "--users", envvar="ZENLOC_USERS",
                                         help="robots connect to this service directly: their user:password "
                                         "file; each account may only publish under zenloc/<account>/"),
    service_user: str = typer.Option("zenloc", "--service-user", help="the service's account in --users"),
    tls_cert: Optional[Path] = typer.Option(None, "--tls-cert", help="certificate (PEM) for tls/ listeners"),
    tls_key: Optional[Path] = typer.Option(None, "--tls-key", help="its private key"),
    max_rate: Optional[float] = typer.Option(None, "--max-rate", help=MAX_RATE_HELP),
    log_level: str = typer.Option("INFO", "--log-level"),
) -> None:
    """Run the localization service until Ctrl-C or SIGTERM."""
    with _handled():
        _setup_logging(log_level, rich_output=False)
        from .server import ServiceConfig, ZenlocService  # noqa: PLC0415

        cfg = _load_config(config, matcher)
        z = cfg.zenoh.model_dump()
        if listen:
            z["listen"] = listen
        if connect:
            z["connect"] = connect
        if mode is not None:
            z["mode"] = mode
        if z["mode"] == "client" and not listen:
            z["listen"] = []  # a client reaches its router; it does not listen
        if scouting is not None:
            z["multicast_scouting"] = scouting
        z.update(_security(user, password_file, tls_ca, tls_cert, tls_key, z.get("tls")))
        if max_rate is not None:
            z["max_input_rate"] = max_rate
        if users is not None:
            from .access import AccessControl  # noqa: PLC0415

            z["users_file"] = str(users)
            z["access"] = AccessControl.from_users(users, service_user).model_dump()
        updates = {"zenoh": z}
        if max_queue is not None:
            updates["max_queue"] = max_queue
        if status_every is not None:
            updates["status_every"] = status_every
        if data_dir is not None:
            updates["data_dir"] = str(data_dir)
        if map_file is not None:
            _need_file(map_file, "map file")
            updates["map"] = str(map_file)
        try:
            cfg = ServiceConfig.model_validate({**cfg.model_dump(), **updates})
        except ValidationError as exc:
            raise BadInput(f"invalid option: {first_problem(exc)}") from None

        stop = threading.Event()

        def on_signal(signum, _frame) -> None:
            log.info("%s received: stopping", signal.Signals(signum).name)
            stop.set()

        previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            with ZenlocService(cfg.zenoh, cfg.pipeline, max_queue=cfg.max_queue, max_robots=cfg.max_robots,
                               max_input_bytes=cfg.max_input_bytes, max_stamp_jump=cfg.max_stamp_jump,
                               data_dir=cfg.data_dir, map_file=cfg.map,
                               localization_config=cfg.localization) as service:
                service.run_forever(stop, cfg.status_every)
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)


def _security(user, password_file, tls_ca, tls_cert, tls_key, tls: Optional[dict]) -> dict:
    """The ZenohSettings fields that the login and TLS flags set (only those given)."""
    out: dict = {}
    if user is not None or password_file is not None:
        out["user"] = user
        out["password_file"] = None if password_file is None else str(password_file)
    tls = dict(tls or {})
    for field, value in (("root_ca", tls_ca), ("certificate", tls_cert), ("private_key", tls_key)):
        if value is not None:
            tls[field] = str(value)
    if tls:
        out["tls"] = tls
    return out


@app.command()
def router(
    listen: Optional[list[str]] = typer.Option(None, "--listen", help="endpoint to listen on (repeatable); "
                                               "default tcp/0.0.0.0:7447; tls/... with --tls-cert"),
    users: Optional[Path] = typer.Option(None, "--users", envvar="ZENLOC_USERS",
                                         help="user:password file: every session must log in with one of its "
                                         "accounts; each account but the service's is a robot that may only "
                                         "publish under zenloc/<account>/"),
    service_user: str = typer.Option("zenloc", "--service-user", help="the service's account in --users"),
    tls_cert: Optional[Path] = typer.Option(None, "--tls-cert", help="router certificate (PEM), see zenloc certs"),
    tls_key: Optional[Path] = typer.Option(None, "--tls-key", help="its private key"),
    zenoh_config: Optional[Path] = typer.Option(None, "--zenoh-config", help="native zenoh JSON5 applied first"),
    max_rate: Optional[float] = typer.Option(None, "--max-rate", help=MAX_RATE_HELP),
    print_config: bool = typer.Option(False, "--print-config", help="print the equivalent configuration for "
                                      "zenoh's own zenohd (JSON) and exit"),
    log_level: str = typer.Option("INFO", "--log-level"),
) -> None:
    """Run the LAN's zenoh router (robots and the service connect to it as clients)."""
    with _handled():
        _setup_logging(log_level, rich_output=False)
        from .router import router_settings, run_router  # noqa: PLC0415
        from .session import TlsSettings  # noqa: PLC0415

        try:
            tls = TlsSettings(certificate=tls_cert, private_key=tls_key) if tls_cert or tls_key else None
            settings = router_settings(listen, users, service_user, tls, zenoh_config, max_rate)
        except ValidationError as exc:
            raise BadInput(f"invalid option: {first_problem(exc)}") from None
        if print_config:
            from .session import config_document  # noqa: PLC0415

            if zenoh_config is not None:
                raise BadInput("--print-config prints zenloc's settings only; merge --zenoh-config yourself")
            print(json.dumps(config_document(settings), indent=2))
            return
        stop = threading.Event()
        previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            run_router(settings, stop)
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)


@app.command()
def certs(
    directory: Path = typer.Argument(..., metavar="DIR", help="where ca.pem, router.pem and router.key go"),
    host: list[str] = typer.Option(..., "--host", help="a name or address the router is reached by "
                                   "(repeatable)"),
    days: int = typer.Option(825, "--days", help="validity"),
) -> None:
    """Make a private CA and a router certificate for zenoh TLS (needs openssl)."""
    with _handled():
        from .certs import make_certificates  # noqa: PLC0415

        c = make_certificates(directory, host, days)
        console.print(f"CA {c.ca} (give it to the service and every robot: --tls-ca)\n"
                      f"router certificate {c.certificate}, key {c.private_key} (zenloc router --tls-cert "
                      f"--tls-key)", highlight=False)


def _load_config(config: Optional[Path], matcher: Optional[str]):
    """The service config from --config FILE.json (or the defaults), with --matcher applied."""
    from .server import ServiceConfig  # noqa: PLC0415

    cfg = ServiceConfig()
    if config is not None:
        _need_file(config, "config file")
        try:
            cfg = ServiceConfig.model_validate_json(config.read_text())
        except OSError as exc:
            raise DataError(f"cannot read {config}: {exc}") from None
        except ValidationError as exc:
            raise BadInput(f"invalid config {config}: {first_problem(exc)}") from None
    if matcher is not None:
        d = cfg.model_dump()
        d["pipeline"]["laser"]["matcher"] = matcher
        try:
            cfg = ServiceConfig.model_validate(d)
        except ValidationError as exc:  # the config names the matchers it knows
            raise BadInput(f"--matcher: {first_problem(exc)}") from None
    return cfg


LOG_HELP = "CARMEN log (.clf, .gz or .bz2) or ROS bag (.bag, .db3, .mcap, or a rosbag2 directory)"
SCAN_TOPIC_OPT = typer.Option(None, "--scan-topic", help="bag: the LaserScan topic (default: the only one)")
ODOM_TOPIC_OPT = typer.Option(None, "--odom-topic", help="bag: the Odometry topic (default: the only one; "
                              "none: tf odom -> base_link)")


def _need_input(path: Path) -> None:
    from .rosbag import is_bag  # noqa: PLC0415

    if not (is_bag(path) and path.exists()):
        _need_file(path, "log")


def _read_input(path: Path, seconds: Optional[float], scan_topic: Optional[str], odom_topic: Optional[str]):
    """A CARMEN log (CarmenLog) or a ROS bag (BagStream), by what the path is."""
    from .rosbag import is_bag, read_bag  # noqa: PLC0415

    if not is_bag(path):
        if scan_topic is not None or odom_topic is not None:
            raise BadInput("--scan-topic and --odom-topic are for ROS bags")
        return _read_log(path, seconds)
    if seconds is not None and seconds <= 0:
        raise BadInput("--seconds must be > 0")
    data = read_bag(path, scan_topic=scan_topic, odom_topic=odom_topic)
    if seconds is not None:
        t0 = data.messages[0].stamp
        data.messages = [m for m in data.messages if m.stamp - t0 <= seconds]
    if not data.scans:
        raise DataError(f"bag {path} has no laser scans in its first {seconds:g} s")
    return data


def _replay_any(session, name: str, data, **kw):
    """replay_carmen for a log; replay_messages for a bag, with the scans' odometry poses (where
    the bag's tf gives them) as the "odometry alone" baseline."""
    from .replay import replay_carmen, replay_messages  # noqa: PLC0415
    from .rosbag import BagStream  # noqa: PLC0415

    if not isinstance(data, BagStream):
        return replay_carmen(session, name, data, **kw)
    result = replay_messages(session, name, data.messages, **kw)
    odom = {s.seq: s.odom for s in data.scans}
    if all(odom[q] is not None for q in result.seqs):
        result.odom_poses = np.array([(odom[q].x, odom[q].y, odom[q].theta) for q in result.seqs]).reshape(-1, 3)
    return result


@app.command()
def replay(
    log_path: Path = typer.Argument(..., metavar="LOG", help=LOG_HELP),
    robot: Optional[str] = typer.Option(None, "--robot", help="robot name (default: from the log's file name)"),
    connect: Optional[list[str]] = typer.Option(None, "--connect", help="service endpoint (repeatable) "
                                                "(default: tcp/127.0.0.1:7447)"),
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
    user: Optional[str] = USER_OPT,
    password_file: Optional[Path] = PASSWORD_OPT,
    tls_ca: Optional[Path] = TLS_CA_OPT,
    log_level: str = typer.Option("WARNING", "--log-level"),
) -> None:
    """Replay a CARMEN log or a ROS bag to a running service; print and save the result."""
    with _handled():
        _setup_logging(log_level)
        trajectory_format = _trajectory_format(trajectory_out, trajectory_format)
        from .session import open_session  # noqa: PLC0415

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
    scan_topic: Optional[str] = SCAN_TOPIC_OPT,
    odom_topic: Optional[str] = ODOM_TOPIC_OPT,
    log_level: str = typer.Option("WARNING", "--log-level"),
) -> None:
    """Service and replay (a CARMEN log or a ROS bag) in one process, over two zenoh sessions on loopback."""
    with _handled():
        _setup_logging(log_level)
        trajectory_format = _trajectory_format(trajectory_out, trajectory_format)
        from .server import ZenlocService  # noqa: PLC0415
        from .session import loopback_pair, open_session  # noqa: PLC0415

        _need_input(log_path)
        if relations is not None:
            _need_file(relations, "relations file")
        name = robot or _default_robot(log_path)
        cfg = _load_config(config, matcher)
        service_settings, robot_settings = loopback_pair()
        # the service first: its spare pipeline process imports while the log is read
        with ZenlocService(service_settings, cfg.pipeline) as service, open_session(robot_settings) as session:
            data = _read_input(log_path, seconds, scan_topic, odom_topic)
            rel = _read_relations(relations) if relations is not None else None
            with _progress(len(data.scans), f"zenloc {name}", progress) as update:
                result = _replay_any(session, name, data, realtime=realtime, window=window, timeout=timeout,
                                     progress=update, probe_latency=probe_latency)
            status = service.robot_status(name)
            map_data = _fetch_map(session, name, timeout) if map_out is not None else None
        figures = _figures(result, log_path, seconds)
        figures["matcher"] = cfg.pipeline.laser.matcher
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
        from .rosbag import read_bag, write_ros1_bag, write_ros2_bag  # noqa: PLC0415

        data = _read_log(log_path, seconds)
        if out.suffix == ".bag":
            write_ros1_bag(out, data)
        else:
            write_ros2_bag(out, data, storage=storage)
        bag = read_bag(out)
        console.print(f"{out}: {len(bag.scans)} scans on {bag.scan_topic}, {len(bag.odometry)} odometry "
                      f"on {bag.odom_source}, {bag.duration:.1f} s", highlight=False)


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
        from .clouds import load_cloud, register_clouds  # noqa: PLC0415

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
        e = _evaluate(stamps, poses, rel)
        console.print(f"{trajectory.name}: {e.row()}", highlight=False)


@app.command()
def status(
    connect: Optional[list[str]] = typer.Option(None, "--connect", help="service endpoint (repeatable) "
                                                "(default: tcp/127.0.0.1:7447)"),
    robot: Optional[str] = typer.Option(None, "--robot", help="only this robot"),
    timeout: float = typer.Option(5.0, "--timeout"),
    user: Optional[str] = USER_OPT,
    password_file: Optional[Path] = PASSWORD_OPT,
    tls_ca: Optional[Path] = TLS_CA_OPT,
) -> None:
    """Query a running service's status."""
    with _handled():
        from proto import keys  # noqa: PLC0415
        from proto.models import RobotStatus, ServiceStatus  # noqa: PLC0415

        from .replay import query_one  # noqa: PLC0415
        from .session import open_session  # noqa: PLC0415

        with open_session(_client_settings(connect, user, password_file, tls_ca)) as session:
            if robot is not None:
                robots = [query_one(session, keys.robot_status(robot), RobotStatus, timeout)]
                head = ""
            else:
                st = query_one(session, keys.status(), ServiceStatus, timeout)
                robots = st.robots
                head = f"zenloc {st.version}, up {st.uptime_s:.0f} s, {len(robots)} robots"
        if head:
            console.print(head, highlight=False)
        for r in robots:
            console.print_json(r.model_dump_json())


map_app = typer.Typer(help="Saved maps: save a robot's map from a running service, show a map file.",
                      no_args_is_help=True)
app.add_typer(map_app, name="map")


@map_app.command("save")
def map_save(
    robot: str = typer.Argument(..., help="robot whose map to save"),
    path: Path = typer.Argument(..., metavar="FILE", help="map file to write (.zlmap)"),
    connect: Optional[list[str]] = typer.Option(None, "--connect", help="service endpoint (repeatable) "
                                                "(default: tcp/127.0.0.1:7447)"),
    timeout: float = typer.Option(60.0, "--timeout"),
    user: Optional[str] = USER_OPT,
    password_file: Optional[Path] = PASSWORD_OPT,
    tls_ca: Optional[Path] = TLS_CA_OPT,
) -> None:
    """Write a robot's graph and keyframe scans to FILE, for `zenloc serve --map FILE`."""
    with _handled():
        from .session import open_session  # noqa: PLC0415

        with open_session(_client_settings(connect, user, password_file, tls_ca)) as session:
            data = _fetch_map(session, robot, timeout)
        _write_map(path, robot, data)


def _fetch_map(session, robot: str, timeout: float) -> bytes:
    from proto import keys, wire  # noqa: PLC0415
    from proto.models import ErrorReply  # noqa: PLC0415

    from .errors import ServiceUnavailable  # noqa: PLC0415
    from .replay import error_from_reply  # noqa: PLC0415

    for reply in session.get(keys.map(robot) + "?format=file", timeout=timeout):
        if reply.ok is None:
            raise error_from_reply(wire.decode(reply.err.payload.to_bytes(), expected=ErrorReply))
        return reply.ok.payload.to_bytes()
    raise ServiceUnavailable(f"no zenloc service answered for robot {robot!r} within {timeout:g} s")


def _write_map(path: Path, robot: str, data: bytes) -> None:
    """Write a map file received from the service, checked whole before it replaces anything."""
    import os  # noqa: PLC0415

    from .store import read_map  # noqa: PLC0415

    tmp = path.with_name(path.name + ".part")
    try:
        tmp.write_bytes(data)
        m = read_map(tmp)
        os.replace(tmp, path)
    except OSError as exc:
        raise DataError(f"cannot write {path}: {exc}") from None
    finally:
        tmp.unlink(missing_ok=True)
    console.print(f"saved {robot}: {len(m.keyframes)} keyframes, {len(m.factors)} factors, "
                  f"{len(m.scans)} scans -> {path}", highlight=False)


@map_app.command("info")
def map_info(path: Path = typer.Argument(..., metavar="FILE")) -> None:
    """Summarize a map file."""
    with _handled():
        from .store import read_map  # noqa: PLC0415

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
    connect: Optional[list[str]] = typer.Option(None, "--connect", help="service endpoint (repeatable)"),
    timeout: float = typer.Option(30.0, "--timeout"),
    user: Optional[str] = USER_OPT,
    password_file: Optional[Path] = PASSWORD_OPT,
    tls_ca: Optional[Path] = TLS_CA_OPT,
) -> None:
    """Search the saved map for the robot's latest scan (the kidnapped robot)."""
    with _handled():
        from proto import keys  # noqa: PLC0415
        from proto.models import RelocalizeQuery, RelocalizeResult2D  # noqa: PLC0415

        from .replay import query_one  # noqa: PLC0415
        from .session import open_session  # noqa: PLC0415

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


# map export, graph optimize, plot: service/export_cli.py
from .export_cli import register as _register_outputs  # noqa: E402

_register_outputs(app, map_app)


def main() -> None:  # pragma: no cover - console entry point alternative
    app(prog_name="zenloc")
