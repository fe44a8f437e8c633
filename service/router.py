"""``zenloc router``: the LAN's zenoh router, with the deployment's logins and rules.

    robots (clients) ──┐
                       ├─► router: usrpwd login, TLS, access control ◄── service (client)
    robots (clients) ──┘

zenoh's own ``zenohd`` does the same job from the file ``zenloc router --print-config`` writes; this
command builds that configuration from the users file, so the rules always match the
accounts (client/access.py), and needs nothing beyond the Python package.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Optional

from proto.errors import BadInput

from client.access import AccessControl
from client.session import DEFAULT_SERVE_LISTEN, TlsSettings, ZenohSettings, open_session

__all__ = ["router_settings", "run_router"]

log = logging.getLogger("zenloc.router")


def router_settings(listen: Optional[list[str]] = None, users_file: Optional[Path] = None,
                    service_user: str = "zenloc", tls: Optional[TlsSettings] = None,
                    config_file: Optional[Path] = None, max_input_rate: Optional[float] = None,
                    operators: Optional[list[str]] = None) -> ZenohSettings:
    """Router settings; with ``users_file`` every session must log in and robots are confined
    (``operators``: the accounts that read the fleet's status; default: ``operator`` if the
    file has it); ``max_input_rate`` (Hz) caps what each session may send per input key pattern."""
    if operators and users_file is None:
        raise BadInput("--operator needs --users (an operator is an account)")
    access = AccessControl.from_users(users_file, service_user, operators or None) \
        if users_file is not None else None
    return ZenohSettings(mode="router", listen=listen or DEFAULT_SERVE_LISTEN, users_file=users_file,
                         tls=tls, access=access, config_file=config_file, max_input_rate=max_input_rate)


def run_router(settings: ZenohSettings, stop: threading.Event,
               ready: Optional[threading.Event] = None) -> None:
    """Route until ``stop`` is set."""
    with open_session(settings):
        access = settings.access
        if access is None:
            log.warning("router on %s WITHOUT login or access control: any session may publish anything",
                        ", ".join(settings.listen))
        else:
            log.info("router on %s: service account %r, %d robot accounts (%s), each confined to "
                     "zenloc/<robot>/; read-only operators: %s", ", ".join(settings.listen), access.service_user,
                     len(access.robots), ", ".join(access.robots) or "none", ", ".join(access.operators) or "none")
        if ready is not None:
            ready.set()
        stop.wait()
    log.info("router stopped")
