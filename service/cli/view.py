"""zenloc view, zenloc record: watch a running service (a web page, Foxglove) or record it (MCAP)."""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Optional

import typer
from pydantic import ValidationError

from proto.errors import BadInput, first_problem
from service.cli.common import Conn, _client_settings, _handled, _setup_logging, app, err_console

RATE_HELP = "frames per second (each the newest pose of every robot that moved)"
MAP_INTERVAL_HELP = ("at least this many seconds between two map queries of one robot (maps are queried only "
                     "after the service announced a change)")


@contextmanager
def _until_signal(seconds: Optional[float] = None) -> Iterator[threading.Event]:
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    timer = threading.Timer(seconds, stop.set) if seconds else None
    if timer is not None:
        timer.daemon = True
        timer.start()
    try:
        yield stop
    finally:
        if timer is not None:
            timer.cancel()
        for s, handler in previous.items():
            signal.signal(s, handler)


def _source(connect, user, password_file, tls_ca, mode: str, status_every: float, map_interval: float):
    from service.view.config import SourceConfig  # noqa: PLC0415

    if mode not in ("peer", "client"):
        raise BadInput(f"--mode must be peer or client, not {mode!r}")
    z = _client_settings(connect, user, password_file, tls_ca, mode)
    try:
        return SourceConfig(zenoh=z, status_every=status_every, map_min_interval=map_interval)
    except ValidationError as exc:
        raise BadInput(f"invalid option: {first_problem(exc)}") from None


@app.command()
def view(
    connect: Optional[list[str]] = Conn.CONNECT,
    user: Optional[str] = Conn.USER,
    password_file: Optional[Path] = Conn.PASSWORD,
    tls_ca: Optional[Path] = Conn.TLS_CA,
    mode: str = typer.Option("peer", "--mode", help="zenoh mode: peer, or client (through a router)"),
    host: str = typer.Option("127.0.0.1", "--host", help="address of the page and the Foxglove server "
                             "(loopback unless told otherwise)"),
    port: int = typer.Option(8080, "--port", help="the page's port (0: a free one)"),
    foxglove_port: int = typer.Option(8765, "--foxglove-port", help="Foxglove WebSocket port (0: a free one)"),
    no_foxglove: bool = typer.Option(False, "--no-foxglove", help="no Foxglove server"),
    rate: float = typer.Option(12.0, "--rate", help=RATE_HELP + "; at least 10"),
    status_every: float = typer.Option(1.0, "--status-every", help="seconds between status queries"),
    map_interval: float = typer.Option(2.0, "--map-interval", help=MAP_INTERVAL_HELP),
    log_level: str = typer.Option("INFO", "--log-level"),
) -> None:
    """Serve a live page (maps, poses with their 95 % ellipses, trajectories, loop closures,
    status) and a Foxglove WebSocket server; read-only (an operator login where access rules are on)."""
    with _handled():
        _setup_logging(log_level, rich_output=False)
        from service.view.app import ViewProcess  # noqa: PLC0415
        from service.view.config import ViewConfig  # noqa: PLC0415

        try:
            config = ViewConfig(source=_source(connect, user, password_file, tls_ca, mode, status_every, map_interval),
                                host=host, port=port, foxglove_port=None if no_foxglove else foxglove_port, rate=rate)
        except ValidationError as exc:
            raise BadInput(f"invalid option: {first_problem(exc)}") from None
        with _until_signal() as stop, ViewProcess(config) as v:
            fox = f"; Foxglove: ws://{host}:{v.foxglove_port}" if v.foxglove_port is not None else ""
            err_console.print(f"zenloc view: {v.url}{fox}", markup=False, highlight=False)
            v.wait(stop)


@app.command()
def record(
    out: Path = typer.Argument(..., metavar="OUT.mcap", help="MCAP file to write (replaced if it exists)"),
    connect: Optional[list[str]] = Conn.CONNECT,
    user: Optional[str] = Conn.USER,
    password_file: Optional[Path] = Conn.PASSWORD,
    tls_ca: Optional[Path] = Conn.TLS_CA,
    mode: str = typer.Option("peer", "--mode", help="zenoh mode: peer, or client (through a router)"),
    seconds: Optional[float] = typer.Option(None, "--seconds", help="stop after this many seconds "
                                            "(default: at Ctrl-C or SIGTERM)"),
    rate: float = typer.Option(20.0, "--rate", help=RATE_HELP),
    status_every: float = typer.Option(1.0, "--status-every", help="seconds between status queries"),
    map_interval: float = typer.Option(2.0, "--map-interval", help=MAP_INTERVAL_HELP),
    log_level: str = typer.Option("INFO", "--log-level"),
) -> None:
    """Record what `zenloc view` shows on Foxglove (the same channels and schemas) into an MCAP file."""
    with _handled():
        _setup_logging(log_level, rich_output=False)
        from service.view.app import Recorder  # noqa: PLC0415
        from service.view.config import RecordConfig  # noqa: PLC0415

        if seconds is not None and seconds <= 0:
            raise BadInput("--seconds must be > 0")
        try:
            config = RecordConfig(source=_source(connect, user, password_file, tls_ca, mode, status_every,
                                                 map_interval), rate=rate)
        except ValidationError as exc:
            raise BadInput(f"invalid option: {first_problem(exc)}") from None
        with _until_signal(seconds) as stop:
            rec = Recorder(config, out)
            with rec:
                rec.wait(stop)
        total = sum(rec.counts.values())
        err_console.print(f"zenloc record: {total} messages on {len(rec.counts)} channels in {out}",
                          markup=False, highlight=False)
