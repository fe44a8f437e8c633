"""Zenoh session settings: one validated place to build a ``zenoh.Config``.

    settings = ZenohSettings(listen=["tcp/127.0.0.1:7447"])
    with open_session(settings) as session:
        ...

Only the few knobs zenloc needs are modelled (mode, listen, connect,
multicast scouting); anything else can come from a native zenoh JSON5 file
(``config_file``) that the modelled fields are then applied on top of.
"""

from __future__ import annotations

import contextlib
import json
import socket
from pathlib import Path
from typing import Iterator, Literal, Optional

import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator

from .errors import DataError, ServiceUnavailable

__all__ = [
    "DEFAULT_PORT",
    "DEFAULT_SERVE_LISTEN",
    "DEFAULT_CONNECT",
    "ZenohSettings",
    "make_config",
    "open_session",
    "free_port",
    "loopback_pair",
]

DEFAULT_PORT = 7447
#: what ``zenloc serve`` listens on: every interface, so robots on the LAN can connect
DEFAULT_SERVE_LISTEN = [f"tcp/0.0.0.0:{DEFAULT_PORT}"]
#: what ``zenloc replay`` connects to by default: a service on this host
DEFAULT_CONNECT = [f"tcp/127.0.0.1:{DEFAULT_PORT}"]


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

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for e in v:
            proto, sep, rest = e.partition("/")
            if not sep or not proto or not rest or any(c.isspace() for c in e):
                raise ValueError(f"endpoint {e!r} must look like <proto>/<address>, e.g. tcp/127.0.0.1:7447")
        return v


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
    conf.insert_json5("mode", json.dumps(settings.mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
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
