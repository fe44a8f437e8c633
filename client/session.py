"""Zenoh session settings: one validated place to build a ``zenoh.Config``.

    settings = ZenohSettings(listen=["tcp/127.0.0.1:7447"])
    with open_session(settings) as session:
        ...

Only the few knobs zenloc needs are modelled (mode, listen, connect,
multicast scouting, TLS, user/password login, access control); anything else can come
from a native zenoh JSON5 file (``config_file``) that the modelled fields are then
applied on top of.

Securing a LAN deployment (see client/access.py for the rules)::

    router:  ZenohSettings(mode="router", listen=["tls/0.0.0.0:7447"], users_file=USERS,
                           tls=TlsSettings(certificate=CERT, private_key=KEY),
                           access=AccessControl.from_users(USERS))
    service: ZenohSettings(mode="client", connect=["tls/host:7447"], user="zenloc",
                           password_file=PW, tls=TlsSettings(root_ca=CA))
    robot:   the same with its own account
"""

from __future__ import annotations

import contextlib
import json
import socket
from pathlib import Path
from typing import Iterator, Literal, Optional

import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from client.access import AccessControl, acl_rules, rate_limits, read_users
from proto.errors import DataError, ServiceUnavailable

__all__ = [
    "DEFAULT_PORT",
    "DEFAULT_SERVE_LISTEN",
    "DEFAULT_CONNECT",
    "ZenohSettings",
    "TlsSettings",
    "make_config",
    "config_entries",
    "config_document",
    "open_session",
    "free_port",
    "loopback_pair",
]

DEFAULT_PORT = 7447
#: what ``zenloc serve`` listens on: every interface, so robots on the LAN can connect
DEFAULT_SERVE_LISTEN = [f"tcp/0.0.0.0:{DEFAULT_PORT}"]
#: what ``zenloc replay`` connects to by default: a service on this host
DEFAULT_CONNECT = [f"tcp/127.0.0.1:{DEFAULT_PORT}"]


class TlsSettings(BaseModel):
    """PEM files for ``tls/`` endpoints: listeners present a certificate, connectors check it."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    root_ca: Optional[Path] = Field(None, description="CA certificate that signed the listener's certificate "
                                                      "(the connecting side verifies against it)")
    certificate: Optional[Path] = Field(None, description="this session's certificate for its tls/ listeners")
    private_key: Optional[Path] = Field(None, description="the private key of ``certificate``")

    @model_validator(mode="after")
    def _pair(self) -> "TlsSettings":
        if (self.certificate is None) != (self.private_key is None):
            raise ValueError("a TLS certificate needs its private key and the other way round")
        return self


class ZenohSettings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] = Field(default_factory=list, description="endpoints to listen on, e.g. tcp/0.0.0.0:7447")
    connect: list[str] = Field(default_factory=list, description="endpoints to connect to, e.g. tcp/10.0.0.5:7447")
    multicast_scouting: bool = Field(
        False, description="discover peers by UDP multicast; off by default so a session only talks to "
        "the endpoints it was given (and tests never see each other)")
    config_file: Optional[Path] = Field(
        None, description="native zenoh JSON5 config applied first; the fields above override it")
    user: Optional[str] = Field(None, description="account to log in with (zenoh usrpwd authentication)")
    password_file: Optional[Path] = Field(None, description="file holding that account's password (one line); "
                                                            "never on a command line")
    users_file: Optional[Path] = Field(
        None, description="listening side: zenoh's user:password dictionary; sessions that do not log in "
        "with one of its accounts are refused")
    tls: Optional[TlsSettings] = None
    access: Optional[AccessControl] = Field(
        None, description="access-control rules this session enforces on the sessions connected to it "
        "(needs users_file: the rules are per account)")
    lease_ms: Optional[int] = Field(
        None, ge=200, le=600_000, description="zenoh transport lease announced to the other side: it sees this "
        "session gone (its liveliness tokens removed) when nothing came for this long (zenoh's default: 10 s; "
        "a fleet of service hosts sets it short so a failed host's robots move on quickly)")
    max_input_rate: Optional[float] = Field(
        None, gt=0, description="flood guard (see access.rate_limits): a connected session's odom or scan "
        "message sooner than 1/max_input_rate s after its previous one is dropped here, silently")

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for e in v:
            proto, sep, rest = e.partition("/")
            if not sep or not proto or not rest or any(c.isspace() for c in e):
                raise ValueError(f"endpoint {e!r} must look like <proto>/<address>, e.g. tcp/127.0.0.1:7447")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> "ZenohSettings":
        if (self.user is None) != (self.password_file is None):
            raise ValueError("user and password_file go together")
        if self.access is not None and self.users_file is None:
            raise ValueError("access control needs users_file (its rules are per account)")
        if any(e.startswith("tls/") for e in self.listen) and (self.tls is None or self.tls.certificate is None):
            raise ValueError("a tls/ listen endpoint needs tls.certificate and tls.private_key")
        if any(e.startswith("tls/") for e in self.connect) and (self.tls is None or self.tls.root_ca is None):
            raise ValueError("a tls/ connect endpoint needs tls.root_ca (the CA that signed the router's "
                             "certificate)")
        return self


def _existing(path: Path, what: str) -> str:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{what} not found: {path}")
    return str(path.resolve())


def read_password_file(path: Path | str) -> str:
    """The first line of a password file (a clear DataError when unreadable or empty)."""
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as exc:
        raise DataError(f"cannot read password file {path}: {exc}") from None
    if not lines or not lines[0]:
        raise DataError(f"password file {path} is empty")
    return lines[0]


def config_entries(settings: ZenohSettings) -> dict[str, object]:
    """What ``settings`` sets in zenoh's configuration, as {path: value} (files checked and
    read: a password goes in as its text, a users file must parse)."""
    out: dict[str, object] = {
        "mode": settings.mode,
        "listen/endpoints": list(settings.listen),
        "connect/endpoints": list(settings.connect),
        "scouting/multicast/enabled": settings.multicast_scouting,
    }
    if settings.user is not None:
        out["transport/auth/usrpwd/user"] = settings.user
        out["transport/auth/usrpwd/password"] = read_password_file(settings.password_file)
    if settings.users_file is not None:
        read_users(settings.users_file)  # a malformed file is refused here, with its line
        out["transport/auth/usrpwd/dictionary_file"] = _existing(settings.users_file, "users file")
    tls = settings.tls
    if tls is not None:
        link = "transport/link/tls"
        if tls.root_ca is not None:
            out[f"{link}/root_ca_certificate"] = _existing(tls.root_ca, "TLS CA certificate")
        if tls.certificate is not None:
            out[f"{link}/listen_certificate"] = _existing(tls.certificate, "TLS certificate")
            out[f"{link}/listen_private_key"] = _existing(tls.private_key, "TLS key")
    if settings.access is not None:
        out["access_control"] = acl_rules(settings.access)
    if settings.max_input_rate is not None:
        out["downsampling"] = rate_limits(settings.max_input_rate)
    if settings.lease_ms is not None:
        out["transport/link/tx/lease"] = settings.lease_ms
        out["transport/link/tx/keep_alive"] = 4  # keep-alives per lease (zenoh's default ratio)
    return out


def config_document(settings: ZenohSettings) -> dict:
    """``config_entries`` as one nested document: a config file for zenoh's own ``zenohd``."""
    doc: dict = {}
    for path, value in config_entries(settings).items():
        *parents, leaf = path.split("/")
        node = doc
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return doc


def make_config(settings: ZenohSettings) -> zenoh.Config:
    """A ``zenoh.Config`` for ``settings`` (the optional native file first, then our fields)."""
    if settings.config_file is not None:
        path = Path(settings.config_file)
        if not path.is_file():
            raise DataError(f"zenoh config file not found: {path}")
        try:
            conf = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise DataError(f"cannot read zenoh config {path}: {exc}") from None
    else:
        conf = zenoh.Config()
    for key, value in config_entries(settings).items():
        conf.insert_json5(key, json.dumps(value))
    return conf


@contextlib.contextmanager
def open_session(settings: ZenohSettings) -> Iterator[zenoh.Session]:
    """Open a session for ``settings``; closed on exit. Failure -> ServiceUnavailable."""
    conf = make_config(settings)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        where = ", ".join(settings.listen + settings.connect) or "no endpoints"
        raise ServiceUnavailable(f"cannot open zenoh session ({settings.mode}; {where}): {exc}") from None
    with session:
        yield session


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (for loopback tests and ``zenloc run``)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def loopback_pair(port: int | None = None) -> tuple[ZenohSettings, ZenohSettings]:
    """(service, robot) settings for two sessions on loopback, scouting off."""
    port = port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    return (ZenohSettings(listen=[endpoint]), ZenohSettings(connect=[endpoint]))
