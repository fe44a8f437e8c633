"""zenloc serve, router, certs: run the service, the LAN's router, make TLS certificates."""

from __future__ import annotations

import json
import os
import signal
import threading
from pathlib import Path
from typing import Optional

import typer
from pydantic import ValidationError

from proto.errors import BadInput, DataError, first_problem
from service.cli.common import (MATCHER_HELP, MAX_RATE_HELP, PASSWORD_OPT, TLS_CA_OPT, USER_OPT, app, console,
                                _handled, log, _need_file, _setup_logging)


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
    store: Optional[str] = typer.Option(None, "--store", envvar="ZENLOC_STORE",
                                        help="durable store: a directory (SQLite, as --data-dir) or "
                                        "postgresql://USER@HOST/DB (PostgreSQL: several hosts share it)"),
    store_password_file: Optional[Path] = typer.Option(
        None, "--store-password-file", envvar="ZENLOC_STORE_PASSWORD_FILE",
        help="the PostgreSQL store's password: a file whose first line it is (never in the URL)"),
    workers: str = typer.Option("process", "--workers", help="where the robots' pipelines run: process (a pool "
                                "of worker processes they share, supervised: a robot whose worker dies is "
                                "restored from the store on another) or thread (in the service process)"),
    pool: Optional[int] = typer.Option(None, "--pool", min=1, help="worker processes the robots share "
                                       "(default: one per core)"),
    spares: int = typer.Option(0, "--spares", min=0, help="ignored (the worker pool replaced the spare "
                               "per-robot processes); kept so that older command lines still run"),
    fleet: bool = typer.Option(False, "--fleet", help="one of several hosts on the --store postgresql:// "
                               "database: robots are shared out over the live hosts (rendezvous hashing)"),
    host_id: Optional[str] = typer.Option(None, "--host-id", help="this host's name in the fleet "
                                          "(default: hostname-pid)"),
    lease: Optional[float] = typer.Option(None, "--lease", help="zenoh transport lease, seconds (a failed "
                                          "host is seen gone after it; default 10, with --fleet 2)"),
    map_file: Optional[Path] = typer.Option(None, "--map", help="localize every robot on this saved map "
                                            "(zenloc map save), frozen, instead of mapping"),
    user: Optional[str] = USER_OPT,
    password_file: Optional[Path] = PASSWORD_OPT,
    tls_ca: Optional[Path] = TLS_CA_OPT,
    users: Optional[Path] = typer.Option(None, "--users", envvar="ZENLOC_USERS",
                                         help="robots connect to this service directly: their user:password "
                                         "file; each account may only publish under zenloc/<account>/"),
    service_user: str = typer.Option("zenloc", "--service-user", help="the service's account in --users"),
    operator: Optional[list[str]] = typer.Option(None, "--operator", help="an operator account in --users "
                                                 "(reads zenloc/status and every robot; repeatable; default "
                                                 "'operator')"),
    tls_cert: Optional[Path] = typer.Option(None, "--tls-cert", help="certificate (PEM) for tls/ listeners"),
    tls_key: Optional[Path] = typer.Option(None, "--tls-key", help="its private key"),
    max_rate: Optional[float] = typer.Option(None, "--max-rate", help=MAX_RATE_HELP),
    log_level: str = typer.Option("INFO", "--log-level"),
) -> None:
    """Run the localization service until Ctrl-C or SIGTERM."""
    with _handled():
        _setup_logging(log_level, rich_output=False)
        from service.server import ServiceConfig, ZenlocService  # noqa: PLC0415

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
        if lease is not None or (fleet and z.get("lease_ms") is None):
            z["lease_ms"] = int(1000 * (lease if lease is not None else 2.0))
        if operator and users is None:
            raise BadInput("--operator needs --users (an operator is an account)")
        if users is not None:
            from client.access import AccessControl  # noqa: PLC0415

            z["users_file"] = str(users)
            z["access"] = AccessControl.from_users(users, service_user, operator or None).model_dump()
        updates = {"zenoh": z}
        if max_queue is not None:
            updates["max_queue"] = max_queue
        if status_every is not None:
            updates["status_every"] = status_every
        if data_dir is not None:
            updates["data_dir"] = str(data_dir)
        if store is not None:
            updates["store"] = store
        if store_password_file is not None:  # the workers (child processes) read it too
            _need_file(store_password_file, "store password file")
            os.environ["ZENLOC_STORE_PASSWORD_FILE"] = str(store_password_file)
        if fleet:
            updates["fleet"] = True
        if host_id is not None:
            updates["host_id"] = host_id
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
                               data_dir=cfg.data_dir, store=cfg.store, map_file=cfg.map,
                               fleet=cfg.fleet, holder=cfg.host_id, workers=workers, pool=pool,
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
    operator: Optional[list[str]] = typer.Option(None, "--operator", help="an operator account in --users "
                                                 "(reads zenloc/status and every robot; repeatable; default "
                                                 "'operator')"),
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
        from service.router import router_settings, run_router  # noqa: PLC0415
        from client.session import TlsSettings  # noqa: PLC0415

        try:
            tls = TlsSettings(certificate=tls_cert, private_key=tls_key) if tls_cert or tls_key else None
            settings = router_settings(listen, users, service_user, tls, zenoh_config, max_rate, operator)
        except ValidationError as exc:
            raise BadInput(f"invalid option: {first_problem(exc)}") from None
        if print_config:
            from client.session import config_document  # noqa: PLC0415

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
        from service.certs import make_certificates  # noqa: PLC0415

        c = make_certificates(directory, host, days)
        console.print(f"CA {c.ca} (give it to the service and every robot: --tls-ca)\n"
                      f"router certificate {c.certificate}, key {c.private_key} (zenloc router --tls-cert "
                      f"--tls-key)", highlight=False)


def _load_config(config: Optional[Path], matcher: Optional[str]):
    """The service config from --config FILE.json (or the defaults), with --matcher applied."""
    from service.server import ServiceConfig  # noqa: PLC0415

    cfg = ServiceConfig()
    if config is not None:
        _need_file(config, "config file")
        try:
            cfg = ServiceConfig.model_validate_json(config.read_text())
        except OSError as exc:
            raise DataError(f"cannot read {config}: {exc}") from None
        except ValidationError as exc:
            raise BadInput(f"invalid config {config}: {first_problem(exc)}") from None
    if matcher is not None:  # checked with the rest of the pipeline's config, by the pipeline workers
        d = cfg.model_dump()
        laser = d["pipeline"].get("laser")
        d["pipeline"]["laser"] = {**(laser if isinstance(laser, dict) else {}), "matcher": matcher}
        cfg = ServiceConfig.model_validate(d)
    return cfg
