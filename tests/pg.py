"""A throwaway PostgreSQL cluster for the tests (and benchmarks): initdb in a temporary folder,
pg_ctl start on a free loopback port, trust login for the user ``zenloc``; never a
system-wide cluster.

Debian's ``postgresql`` package (setup.sh installs it) puts initdb and pg_ctl under
/usr/lib/postgresql/<version>/bin. initdb refuses to run as root: as root the cluster is
made and run by the unprivileged user ``nobody`` (runuser), and its folder is given to it.

Fixtures: ``pg_cluster`` (session-scoped: one cluster for the whole run), ``pg_url`` (a fresh
database of it per test). Without PostgreSQL they skip, and fail under CI=true (as a missing
../shared/data does, tests/conftest.py).
"""

from __future__ import annotations

import glob
import os
import shutil
import subprocess
import tempfile
import time
import uuid
from pathlib import Path
from typing import Optional

import pytest

USER = "zenloc"


def pg_bin() -> Optional[Path]:
    """The newest installed PostgreSQL's bin folder (with initdb and pg_ctl), or None."""
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(Path(p).parts[-3]))
    if found:
        return Path(found[-1]).parent
    initdb = shutil.which("initdb")
    return Path(initdb).parent if initdb else None


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ThrowawayPostgres:
    """initdb + pg_ctl in a temporary folder; ``url`` for the ``postgres`` database; stop() removes it."""

    def __init__(self, bin_dir: Path):
        self.bin = bin_dir
        self.root = Path(tempfile.mkdtemp(prefix="zenloc-pg-"))
        self.data = self.root / "data"
        self.port = _free_port()
        self.as_user: list[str] = []
        if os.geteuid() == 0:  # initdb refuses root: the cluster belongs to nobody
            os.chown(self.root, *_nobody())
            self.as_user = ["runuser", "-u", "nobody", "--"]
        self._run([str(self.bin / "initdb"), "-D", str(self.data), "-U", USER, "--auth=trust", "-E", "UTF8",
                   "--no-sync"])
        # fsync off: the tests kill zenloc processes, never this server; keeps a 2-core machine quick
        opts = (f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1 -c fsync=off "
                f"-c max_connections=200 -c shared_buffers=32MB")
        self._run([str(self.bin / "pg_ctl"), "-D", str(self.data), "-l", str(self.root / "server.log"), "-w",
                   "-t", "60", "-o", opts, "start"])
        self.url = f"postgresql://{USER}@127.0.0.1:{self.port}/postgres"

    def _run(self, cmd: list[str]) -> None:
        r = subprocess.run(self.as_user + cmd, cwd=self.root, capture_output=True, text=True, timeout=120)
        if r.returncode:
            raise RuntimeError(f"{' '.join(cmd[:1])} failed ({r.returncode}): {r.stderr.strip() or r.stdout.strip()}")

    def database(self, name: str | None = None) -> str:
        """A new, empty database; its URL."""
        import psycopg

        name = name or f"t_{uuid.uuid4().hex[:12]}"
        with psycopg.connect(self.url, autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return self.url.rsplit("/", 1)[0] + f"/{name}"

    def stop(self) -> None:
        try:
            self._run([str(self.bin / "pg_ctl"), "-D", str(self.data), "-m", "immediate", "-w", "stop"])
        except Exception:
            pass
        shutil.rmtree(self.root, ignore_errors=True)


def _nobody() -> tuple[int, int]:
    import pwd

    p = pwd.getpwnam("nobody")
    return p.pw_uid, p.pw_gid


def _in_ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


def _unavailable(why: str):
    if _in_ci():
        pytest.fail(f"PostgreSQL is needed ({why}; CI=true: the PostgreSQL tests must run; ./setup.sh installs it)",
                    pytrace=False)
    pytest.skip(f"PostgreSQL not available: {why}")


@pytest.fixture(scope="session")
def pg_cluster():
    bin_dir = pg_bin()
    if bin_dir is None:
        _unavailable("no initdb under /usr/lib/postgresql/*/bin")
    try:
        import psycopg  # noqa: F401
    except ImportError:
        _unavailable("psycopg is not installed (pip install -e '.[service]')")
    t = time.monotonic()
    cluster = ThrowawayPostgres(bin_dir)
    cluster.started_s = time.monotonic() - t
    try:
        yield cluster
    finally:
        cluster.stop()


@pytest.fixture
def pg_url(pg_cluster) -> str:
    """A fresh database of the session's cluster."""
    return pg_cluster.database()
