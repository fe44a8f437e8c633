"""What every ``zenloc`` command shares: the app, one exception-to-exit-code table, logging,
file loading, progress bars, and the connection options (``Conn``).

Errors end a command with one line on stderr (``zenloc: error: ...``) and an exit code from
one table (``exit_code``; every zenloc error class carries its own, proto/errors.py):

    0 ok · 1 internal error · 2 bad input or usage · 3 backpressure · 4 not ready or no
    answer (``zenloc register``: the registration failed its checks) · 5 service unavailable
    (zenoh) · 6 data error (missing/unreadable file) · 130 interrupted
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import sys
from pathlib import Path
from typing import Callable, Iterator, Optional

import numpy as np
import typer
from pydantic import ValidationError
from rich.console import Console

from proto.errors import BadInput, DataError, ProtoError, ZenlocError, first_problem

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
map_app = typer.Typer(help="Saved maps: save a robot's map from a running service, show a map file, "
                           "export it.", no_args_is_help=True)
graph_app = typer.Typer(help="Pose graphs in g2o files: optimize one with zenloc's batch solver.",
                        no_args_is_help=True)
app.add_typer(map_app, name="map")
console = Console()
err_console = Console(stderr=True)
log = logging.getLogger("zenloc.cli")

EXIT_INTERNAL = 1
EXIT_BAD_INPUT = BadInput.exit_code
EXIT_UNAVAILABLE = 5
EXIT_DATA = DataError.exit_code
EXIT_INTERRUPTED = 130


# --------------------------------------------------------------------------- errors


def exit_code(exc: BaseException) -> tuple[int, str]:
    """(exit code, one-line message) for any exception: the one place errors map to codes."""
    import zenoh  # noqa: PLC0415 (keep `zenloc eval` light)

    if isinstance(exc, ProtoError):
        return exc.exit_code, f"[{exc.code}] {exc}"
    if isinstance(exc, ZenlocError):
        return exc.exit_code, str(exc) or type(exc).__name__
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
    from formats.carmen import read_carmen  # noqa: PLC0415

    _need_file(path, "log")
    if seconds is not None and seconds <= 0:
        raise BadInput("--seconds must be > 0")
    try:
        data = read_carmen(path, max_seconds=seconds)
    except (OSError, EOFError, ValueError) as exc:
        raise DataError(f"cannot read log {path}: {exc}") from None
    if not data.scans:
        raise DataError(f"log {path} has no laser scans")
    notes = []
    if data.skipped_types:
        notes.append("skipped " + ", ".join(f"{n} {k}" for k, n in sorted(data.skipped_types.items())))
    if data.bad_lines:
        first = "; ".join(f"line {n}: {why}" for n, why in data.bad_line_samples[:2])
        notes.append(f"{data.bad_lines} bad lines skipped ({first})")
    if data.file_order:
        notes.append(f"stamps unusable: records in file order, {data.scan_period:g} s per scan")
    if notes:
        err_console.print(f"zenloc: {path.name}: {len(data.scans)} {data.laser_type or 'laser'} scans; "
                          + "; ".join(notes), markup=False, highlight=False, soft_wrap=True)
    return data


def _read_relations(path: Path) -> np.ndarray:
    from evaluation.relations import load_relations  # noqa: PLC0415

    _need_file(path, "relations file")
    try:
        return load_relations(path)
    except (OSError, ValueError) as exc:
        raise DataError(f"cannot read relations {path}: {exc}") from None


def _read_trajectory(path: Path, fmt: Optional[str] = None, what: str = "trajectory") -> tuple[np.ndarray, np.ndarray]:
    """(stamps, poses) of a TUM or KITTI file (formats/trajectories.py; KITTI rows are numbered)."""
    from formats.trajectories import format_of, read_trajectory  # noqa: PLC0415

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
    from formats.trajectories import write_trajectory  # noqa: PLC0415

    try:
        write_trajectory(path, stamps, poses, fmt)
    except OSError as exc:
        raise DataError(f"cannot write {path}: {exc}") from None


def _trajectory_format(path: Optional[Path], fmt: Optional[str]) -> Optional[str]:
    """The format --trajectory-out gets, checked before any work; None without the file."""
    from formats.trajectories import format_of  # noqa: PLC0415

    if path is None:
        if fmt is not None:
            raise BadInput("--format needs --trajectory-out")
        return None
    try:
        return format_of(path, fmt)
    except ValueError as exc:
        raise BadInput(f"--format: {exc}") from None


TRAJECTORY_FORMAT_HELP = "trajectory file format: tum or kitti (default: from the extension, .kitti: KITTI, else TUM)"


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
    from client.session import DEFAULT_CONNECT, TlsSettings, ZenohSettings  # noqa: PLC0415

    try:
        return ZenohSettings(mode=mode, connect=connect or DEFAULT_CONNECT, user=user, password_file=password_file,
                             tls=TlsSettings(root_ca=tls_ca) if tls_ca is not None else None)
    except ValidationError as exc:
        raise BadInput(f"invalid option: {first_problem(exc)}") from None


class Conn:
    """The options every connecting command takes, defined once (``connect: ... = Conn.CONNECT``)."""

    CONNECT = typer.Option(None, "--connect", help="service endpoint (repeatable) (default: tcp/127.0.0.1:7447)")
    USER = USER_OPT
    PASSWORD = PASSWORD_OPT
    TLS_CA = TLS_CA_OPT


MAX_RATE_HELP = ("flood guard (zenoh downsampling): a robot session's odom or scan message that comes sooner "
                 "than 1/HZ after its previous one is dropped before the service sees it, silently; set it above "
                 "any sensor's rate and burst (off by default)")
MATCHER_HELP = "2D scan matcher: icp, cox, ccf, idc or combined (overrides the config's pipeline.laser.matcher)"


LOG_HELP = "CARMEN log (.clf, .gz or .bz2) or ROS bag (.bag, .db3, .mcap, or a rosbag2 directory)"
SCAN_TOPIC_OPT = typer.Option(None, "--scan-topic", help="bag: the LaserScan topic (default: the only one)")
ODOM_TOPIC_OPT = typer.Option(None, "--odom-topic", help="bag: the Odometry topic (default: the only one; "
                              "none: tf odom -> base_link)")


def _need_input(path: Path) -> None:
    from formats.rosbag import is_bag  # noqa: PLC0415

    if not (is_bag(path) and path.exists()):
        _need_file(path, "log")


def _read_input(path: Path, seconds: Optional[float], scan_topic: Optional[str], odom_topic: Optional[str]):
    """A CARMEN log (CarmenLog) or a ROS bag (BagStream), by what the path is."""
    from formats.rosbag import is_bag, read_bag  # noqa: PLC0415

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
    from service.replay import replay_log  # noqa: PLC0415

    return replay_log(session, name, data, **kw)


def _fetch_map(session, robot: str, timeout: float) -> bytes:
    from proto import keys, wire  # noqa: PLC0415
    from proto.models import ErrorReply  # noqa: PLC0415

    from proto.errors import ServiceUnavailable  # noqa: PLC0415
    from client.robot import error_from_reply  # noqa: PLC0415

    for reply in session.get(keys.map(robot) + "?format=file", timeout=timeout):
        if reply.ok is None:
            raise error_from_reply(wire.decode(reply.err.payload.to_bytes(), expected=ErrorReply))
        return reply.ok.payload.to_bytes()
    raise ServiceUnavailable(f"no zenloc service answered for robot {robot!r} within {timeout:g} s")


def _write_map(path: Path, robot: str, data: bytes) -> None:
    """Write a map file received from the service, checked whole before it replaces anything."""
    import os  # noqa: PLC0415

    from service.store import read_map  # noqa: PLC0415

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
