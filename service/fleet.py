"""Several service hosts, one PostgreSQL store: who owns which robot.

    liveliness   each host declares the zenoh liveliness token ``zenloc/hosts/<host>``; a
                 liveliness subscriber (with history) tells every host who is alive. A host
                 killed with SIGKILL loses its token when zenoh sees its transport gone: at once
                 when its TCP link closes, after the transport lease at most (``lease_ms``,
                 short in a fleet)
    ownership    rendezvous hashing over the live hosts: a robot is owned by the host whose
                 hash of (host, robot) is highest, so every host computes the same owner from
                 the same set, and a host joining or leaving moves only its own share
    the owner    alone takes a robot's input, answers its concrete keys (the others stay
                 silent: a query gets one answer) and writes its store, under the robot's lease
                 in PostgreSQL (service/store_pg.py): an advisory lock and an epoch the
                 database fences every write with, so two hosts never write one robot
    rebalance    on every change of the live set: a robot this host runs but no longer owns is
                 flushed (its queue drained, its last scan committed and acked) and released
                 (store closed: lock gone); a stored robot it now owns is restored from the
                 store at once (its new worker waits for the old owner's lock, and takes the
                 lease over after ``lock_timeout`` all the same: then the fence stops the old one)

Input for a robot this host does not own is ignored here (its owner takes it); while two
hosts briefly disagree on the live set, a scan both took is written once (the lease) and the
new owner skips the scans its restored store already holds (``Robot.handed_over``).
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import socket
import threading
from typing import TYPE_CHECKING, Callable, Iterable, Optional

import zenoh

from proto import keys

if TYPE_CHECKING:
    from service.server import ZenlocService

__all__ = ["Fleet", "HOSTS_PREFIX", "owner_of", "default_host_id"]

log = logging.getLogger("zenloc.service")

HOSTS_PREFIX = f"{keys.PREFIX}/hosts"


def default_host_id() -> str:
    return safe_host_id(f"{socket.gethostname()}-{os.getpid()}")


def safe_host_id(name: str) -> str:
    """A host id usable as one key chunk (no '/', wildcards or zenoh's reserved characters)."""
    out = re.sub(r"[^A-Za-z0-9_.-]", "-", name).strip("-.")[:64]
    if not out:
        raise ValueError(f"host id {name!r} has no usable character")
    return out


def _score(host: str, robot: str) -> int:
    return int.from_bytes(hashlib.blake2b(f"{host}\x00{robot}".encode(), digest_size=8).digest(), "big")


def owner_of(robot: str, hosts: Iterable[str]) -> Optional[str]:
    """The rendezvous (highest random weight) owner of ``robot`` among ``hosts`` (ties: by name)."""
    return max(hosts, key=lambda h: (_score(h, robot), h), default=None)


class Fleet:
    """This host's view of the live hosts and which robots it owns; calls ``on_change`` (on its
    own thread, debounced) whenever the live set changed."""

    def __init__(self, host_id: str, on_change: Callable[[], None], settle: float = 0.2):
        self.host_id = safe_host_id(host_id)
        self.on_change = on_change
        self.settle = settle
        self._lock = threading.Lock()
        self._hosts: set[str] = {self.host_id}   # as the liveliness samples say, moment by moment
        self._view: set[str] = {self.host_id}    # settled: what ownership is computed from
        self.gone: set[str] = set()               # hosts that left at the last change
        self._changed = threading.Event()
        self._halt = threading.Event()
        self._token = None
        self._sub = None
        self._thread: Optional[threading.Thread] = None
        self.changes = 0
        self.previous: set[str] = set(self._view)

    def previous_owner_gone(self, robot: str) -> bool:
        """Did ``robot``'s owner before the last change leave (not hand it over alive)?"""
        with self._lock:
            before = owner_of(robot, self.previous)
            return before is not None and before in self.gone

    # -- membership ---------------------------------------------------------------------------
    @property
    def hosts(self) -> list[str]:
        """The live hosts ownership is computed from: the liveliness samples' set once it has
        been stable for ``settle`` s (a host flapping for a moment, as a loaded router's link
        can, moves no robot)."""
        with self._lock:
            return sorted(self._view)

    def owner(self, robot: str) -> Optional[str]:
        with self._lock:
            return owner_of(robot, self._view)

    def owns(self, robot: str) -> bool:
        return self.owner(robot) == self.host_id

    def start(self, session: zenoh.Session) -> None:
        lv = session.liveliness()
        self._sub = lv.declare_subscriber(f"{HOSTS_PREFIX}/*", self._on_token, history=True)
        self._token = lv.declare_token(f"{HOSTS_PREFIX}/{self.host_id}")
        for reply in lv.get(f"{HOSTS_PREFIX}/*", timeout=1.0):  # who is there already, before any robot
            if reply.ok is not None:
                with self._lock:
                    self._hosts.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        with self._lock:
            self._view = set(self._hosts)
        self._changed.clear()
        self._thread = threading.Thread(target=self._run, name="zenloc-fleet", daemon=True)
        self._thread.start()
        log.info("fleet: host %s, live hosts %s", self.host_id, ", ".join(self.hosts))

    def _on_token(self, sample: zenoh.Sample) -> None:
        try:
            host = str(sample.key_expr).rsplit("/", 1)[-1]
            with self._lock:
                before = set(self._hosts)
                if sample.kind == zenoh.SampleKind.DELETE:
                    self._hosts.discard(host)
                else:
                    self._hosts.add(host)
                self._hosts.add(self.host_id)  # this host is alive while it runs
                changed = self._hosts != before
            if changed:
                log.warning("fleet: host %s %s; live hosts %s", host,
                            "left" if sample.kind == zenoh.SampleKind.DELETE else "joined",
                            ", ".join(sorted(self._hosts)))
                self._changed.set()
        except Exception:  # nothing may escape into zenoh's thread
            log.exception("fleet: bad liveliness sample on %s", sample.key_expr)

    def _run(self) -> None:
        while not self._halt.is_set():
            if not self._changed.wait(0.5):
                continue
            # a host leaving with others comes as several samples, a flap as a leave and a join:
            # wait until the set has not changed for ``settle`` s
            while self._changed.is_set() and not self._halt.is_set():
                self._changed.clear()
                self._halt.wait(self.settle)
            if self._halt.is_set():
                return
            with self._lock:
                if self._view == self._hosts:
                    continue  # it came back as it was
                self.gone = self._view - self._hosts
                self.previous = set(self._view)
                self._view = set(self._hosts)
            self.changes += 1
            try:
                self.on_change()
            except Exception:
                log.exception("fleet: rebalancing failed")

    def stop(self) -> None:
        """Leave the fleet: the token goes (the others take this host's robots over)."""
        self._halt.set()
        for ent in (self._token, self._sub):
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:
                    log.debug("fleet: undeclare failed", exc_info=True)
        self._token = self._sub = None
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(5.0)
