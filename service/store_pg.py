"""The PostgreSQL store backend (``zenloc serve --store postgresql://...``): every robot of every
service host in one database, through psycopg 3.

    one writer per robot   opening a robot's store takes a session advisory lock on its name
                           (waiting, like SQLite's flock, for a worker of a killed host to let go:
                           PostgreSQL drops the lock with the dead connection) and then the
                           robot's lease: ``leases.epoch`` + 1, this writer as its holder
    fencing                every row written carries the writer's epoch and holder; a trigger
                           (``zenloc_fence``) rejects, in the database, a write whose epoch or
                           holder is not the lease's (SQLSTATE ZL001): a writer whose lease was
                           taken over cannot write one more row, whatever its Python does
    audit                  each scan row written is also recorded in ``fence_audit`` (robot,
                           epoch, holder, stamp, time) by the same trigger
    one scan, one commit   ``append`` is one transaction, committed before the scan is acked
    schema versions        ``MIGRATIONS``, applied in order under an advisory transaction lock
                           (hosts starting together migrate once); ``schema_migrations`` lists
                           what was applied; a database newer than this zenloc is refused

Each store keeps one connection of its own (its advisory lock is that session's), so a
connection pool would add nothing for the writers.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from typing import TYPE_CHECKING, Optional

import psycopg

from client.session import read_password_file
from proto.errors import DataError, ServiceUnavailable, ZenlocError
from service.store import batch_rows, build_map, describe

if TYPE_CHECKING:
    from pipelines.records import ScanBatch, StoredMap

__all__ = ["MIGRATIONS", "SCHEMA_VERSION", "PostgresStore", "FenceRejected", "pg_stored_robots", "fence_audit",
           "default_holder"]

#: the SQLSTATE the fence trigger raises
FENCE_SQLSTATE = "ZL001"
_MIGRATE_LOCK = 0x7A656E6C6F63  # "zenloc": hosts starting at once migrate one after the other

_V1 = """
CREATE TABLE robots (robot TEXT PRIMARY KEY, created_at TIMESTAMPTZ NOT NULL DEFAULT now());
CREATE TABLE meta (robot TEXT NOT NULL REFERENCES robots, name TEXT NOT NULL, value TEXT NOT NULL,
                   PRIMARY KEY (robot, name));
CREATE TABLE keyframes (
    robot TEXT NOT NULL REFERENCES robots, key BIGINT NOT NULL, stamp DOUBLE PRECISION NOT NULL,
    pose BYTEA NOT NULL, local_pose BYTEA NOT NULL, odom BYTEA NOT NULL, points BYTEA NOT NULL,
    PRIMARY KEY (robot, key));
CREATE TABLE factors (
    robot TEXT NOT NULL REFERENCES robots, id BIGINT NOT NULL, from_key BIGINT NOT NULL, to_key BIGINT NOT NULL,
    delta BYTEA NOT NULL, covariance BYTEA NOT NULL, kind TEXT NOT NULL, source TEXT NOT NULL,
    robust INTEGER NOT NULL, removed INTEGER NOT NULL DEFAULT 0, PRIMARY KEY (robot, id));
CREATE TABLE queued (
    robot TEXT NOT NULL REFERENCES robots, pos INTEGER NOT NULL, from_key BIGINT NOT NULL, to_key BIGINT NOT NULL,
    delta BYTEA NOT NULL, covariance BYTEA NOT NULL, kind TEXT NOT NULL, source TEXT NOT NULL,
    robust INTEGER NOT NULL, PRIMARY KEY (robot, pos));
CREATE TABLE scans (
    id BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY, robot TEXT NOT NULL REFERENCES robots,
    stamp DOUBLE PRECISION NOT NULL, anchor BIGINT NOT NULL, relative BYTEA NOT NULL, local_pose BYTEA NOT NULL,
    odom BYTEA NOT NULL);
CREATE INDEX scans_robot ON scans (robot, id);
"""

# Leases and fencing: a write is the lease holder's, at the lease's epoch, or it is rejected here.
_V2 = """
CREATE TABLE leases (robot TEXT PRIMARY KEY REFERENCES robots, epoch BIGINT NOT NULL, holder TEXT NOT NULL,
                     taken_at TIMESTAMPTZ NOT NULL DEFAULT clock_timestamp());
CREATE TABLE fence_audit (id BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY, robot TEXT NOT NULL,
                          epoch BIGINT NOT NULL, holder TEXT NOT NULL, stamp DOUBLE PRECISION,
                          at TIMESTAMPTZ NOT NULL DEFAULT clock_timestamp());
CREATE INDEX fence_audit_robot ON fence_audit (robot, id);
ALTER TABLE keyframes ADD COLUMN epoch BIGINT, ADD COLUMN holder TEXT;
ALTER TABLE factors ADD COLUMN epoch BIGINT, ADD COLUMN holder TEXT;
ALTER TABLE queued ADD COLUMN epoch BIGINT, ADD COLUMN holder TEXT;
ALTER TABLE scans ADD COLUMN epoch BIGINT, ADD COLUMN holder TEXT;
ALTER TABLE meta ADD COLUMN epoch BIGINT, ADD COLUMN holder TEXT;
CREATE FUNCTION zenloc_fence() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE
    current BIGINT;
    owner TEXT;
BEGIN
    -- FOR SHARE: a takeover (UPDATE leases) waits for this transaction, and this one sees its result
    SELECT epoch, holder INTO current, owner FROM leases WHERE robot = NEW.robot FOR SHARE;
    IF current IS NULL OR NEW.epoch IS DISTINCT FROM current OR NEW.holder IS DISTINCT FROM owner THEN
        RAISE EXCEPTION 'zenloc fence: % of robot % by % at epoch % refused: the lease is at epoch % held by %',
            TG_TABLE_NAME, NEW.robot, NEW.holder, NEW.epoch, current, owner USING ERRCODE = 'ZL001';
    END IF;
    IF TG_TABLE_NAME = 'scans' THEN
        INSERT INTO fence_audit (robot, epoch, holder, stamp) VALUES (NEW.robot, NEW.epoch, NEW.holder, NEW.stamp);
    END IF;
    RETURN NEW;
END $$;
CREATE TRIGGER fence BEFORE INSERT OR UPDATE ON keyframes FOR EACH ROW EXECUTE FUNCTION zenloc_fence();
CREATE TRIGGER fence BEFORE INSERT OR UPDATE ON factors FOR EACH ROW EXECUTE FUNCTION zenloc_fence();
CREATE TRIGGER fence BEFORE INSERT OR UPDATE ON queued FOR EACH ROW EXECUTE FUNCTION zenloc_fence();
CREATE TRIGGER fence BEFORE INSERT OR UPDATE ON scans FOR EACH ROW EXECUTE FUNCTION zenloc_fence();
CREATE TRIGGER fence BEFORE INSERT OR UPDATE ON meta FOR EACH ROW EXECUTE FUNCTION zenloc_fence();
"""

MIGRATIONS: list[tuple[int, str, str]] = [
    (1, "robots, keyframes, factors, queued loop closures, scans, meta", _V1),
    (2, "leases, fencing trigger, fence audit", _V2),
]
SCHEMA_VERSION = MIGRATIONS[-1][0]

_migrated: set[str] = set()
_migrated_lock = threading.Lock()


class FenceRejected(ServiceUnavailable):
    """The database refused a write: this writer's lease on the robot was taken over."""


def default_holder() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


#: a file whose first line is the store's password (never on a command line nor in the URL)
PASSWORD_FILE_ENV = "ZENLOC_STORE_PASSWORD_FILE"


def _password() -> dict:
    path = os.environ.get(PASSWORD_FILE_ENV)
    return {"password": read_password_file(path)} if path else {}


def _connect(url: str, **kw) -> psycopg.Connection:
    try:
        return psycopg.connect(url, autocommit=True, connect_timeout=10, **_password(), **kw)
    except psycopg.OperationalError as exc:
        raise ServiceUnavailable(f"cannot reach the store {describe(url)}: {str(exc).strip()}") from None


def migrate(conn: psycopg.Connection) -> int:
    """Apply the migrations the database lacks; its schema version afterwards."""
    with conn.transaction():
        conn.execute("SELECT pg_advisory_xact_lock(%s)", (_MIGRATE_LOCK,))
        conn.execute("CREATE TABLE IF NOT EXISTS schema_migrations (version INTEGER PRIMARY KEY, what TEXT NOT NULL, "
                     "applied_at TIMESTAMPTZ NOT NULL DEFAULT now())")
        have = conn.execute("SELECT coalesce(max(version), 0) FROM schema_migrations").fetchone()[0]
        if have > SCHEMA_VERSION:
            raise DataError(f"the store's schema is at version {have}; this zenloc knows up to {SCHEMA_VERSION} "
                            "(a newer zenloc migrated it)")
        for version, what, sql in MIGRATIONS:
            if version > have:
                conn.execute(sql)
                conn.execute("INSERT INTO schema_migrations (version, what) VALUES (%s, %s)", (version, what))
    return max(have, SCHEMA_VERSION)


def _ensure_schema(url: str, conn: psycopg.Connection) -> None:
    with _migrated_lock:
        if url in _migrated:
            return
    migrate(conn)
    with _migrated_lock:
        _migrated.add(url)


class PostgresStore:
    """One robot's store in a PostgreSQL database: its lock, its lease, its rows."""

    def __init__(self, url: str, robot: str, *, holder: Optional[str] = None, lock_timeout: float = 10.0,
                 steal: bool = False, terminate_after: Optional[float] = None):
        """``steal``: when the advisory lock is still held after ``lock_timeout`` (a writer that is
        alive but was declared gone: a partitioned host), take the lease all the same; the old
        writer's next write is then refused by the fence. ``terminate_after``: the previous
        writer's host is known dead (a fleet saw it go): after this many seconds end its
        database sessions on this robot (its orphaned pipeline may still hold the lock), which
        drops the lock and its uncommitted transaction at once."""
        self.url, self.robot = url, robot
        self.holder = holder or default_holder()
        self.path = f"{describe(url)} robot {robot}"  # what messages name
        self.conn: Optional[psycopg.Connection] = _connect(url, application_name=f"zenloc {self.holder} {robot}"[:63])
        self.terminated = 0
        try:
            _ensure_schema(url, self.conn)
            self.locked = self._lock(lock_timeout, steal, terminate_after)
            with self.conn.transaction():
                self.conn.execute("INSERT INTO robots (robot) VALUES (%s) ON CONFLICT DO NOTHING", (robot,))
                self.epoch = self.conn.execute(
                    "INSERT INTO leases (robot, epoch, holder) VALUES (%s, 1, %s) ON CONFLICT (robot) DO UPDATE "
                    "SET epoch = leases.epoch + 1, holder = EXCLUDED.holder, taken_at = clock_timestamp() "
                    "RETURNING epoch", (robot, self.holder)).fetchone()[0]
        except BaseException:
            self.close()
            raise

    def _lock(self, timeout: float, steal: bool, terminate_after: Optional[float] = None) -> bool:
        # A worker of a killed host can still be finishing its last scan: wait for it.
        t0 = time.monotonic()
        deadline = t0 + timeout
        while not self.conn.execute("SELECT pg_try_advisory_lock(hashtext('zenloc:' || %s))",
                                    (self.robot,)).fetchone()[0]:
            if terminate_after is not None and not self.terminated and time.monotonic() - t0 >= terminate_after:
                self.terminated = sum(ok for (ok,) in self.conn.execute(
                    "SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE pid <> pg_backend_pid() "
                    "AND application_name LIKE 'zenloc %%' AND split_part(application_name, ' ', 3) = %s",
                    (self.robot,)).fetchall()) or -1
                continue
            if time.monotonic() > deadline:
                if steal:
                    return False
                raise ServiceUnavailable(f"{self.path} is in use by another zenloc process")
            time.sleep(0.05)
        return True

    # -- writing ---------------------------------------------------------------------------
    def append(self, batch: ScanBatch) -> None:
        rows = batch_rows(batch)
        r, e, h = self.robot, self.epoch, self.holder
        try:
            with self.conn.transaction(), self.conn.cursor() as cur:
                if rows["keyframes"]:
                    cur.executemany("INSERT INTO keyframes (robot, key, stamp, pose, local_pose, odom, points, epoch, "
                                    "holder) VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s)",
                                    [(r, *row, e, h) for row in rows["keyframes"]])
                if rows["factors"]:
                    cur.executemany("INSERT INTO factors (robot, id, from_key, to_key, delta, covariance, kind, "
                                    "source, robust, removed, epoch, holder) VALUES "
                                    "(%s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s)",
                                    [(r, *row, e, h) for row in rows["factors"]])
                if rows["removed"]:
                    cur.executemany("UPDATE factors SET removed = 1, epoch = %s, holder = %s WHERE robot = %s "
                                    "AND id = %s", [(e, h, r, i) for i in rows["removed"]])
                if rows["queued"] is not None:
                    cur.execute("DELETE FROM queued WHERE robot = %s", (r,))
                    if rows["queued"]:
                        cur.executemany("INSERT INTO queued (robot, pos, from_key, to_key, delta, covariance, kind, "
                                        "source, robust, epoch, holder) VALUES "
                                        "(%s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s)",
                                        [(r, *row, e, h) for row in rows["queued"]])
                # the scan row last: its fence check (and audit row) is what every transaction has
                cur.execute("INSERT INTO scans (robot, stamp, anchor, relative, local_pose, odom, epoch, holder) "
                            "VALUES (%s, %s, %s, %s, %s, %s, %s, %s)", (r, *rows["scan"], e, h))
                if rows["meta"]:
                    cur.executemany("INSERT INTO meta (robot, name, value, epoch, holder) VALUES (%s, %s, %s, %s, %s) "
                                    "ON CONFLICT (robot, name) DO UPDATE SET value = EXCLUDED.value, "
                                    "epoch = EXCLUDED.epoch, holder = EXCLUDED.holder",
                                    [(r, *row, e, h) for row in rows["meta"]])
        except psycopg.Error as exc:
            raise _translate(exc, self) from None

    # -- reading ---------------------------------------------------------------------------
    def load(self) -> StoredMap:
        c, r = self.conn, (self.robot,)
        try:
            with c.transaction():  # one snapshot of all tables
                c.execute("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ")
                return build_map(
                    self.robot, self.path,
                    c.execute("SELECT key, stamp, pose, local_pose, odom, points FROM keyframes WHERE robot = %s "
                              "ORDER BY key", r).fetchall(),
                    c.execute("SELECT id, from_key, to_key, delta, covariance, kind, source, robust, removed "
                              "FROM factors WHERE robot = %s ORDER BY id", r).fetchall(),
                    c.execute("SELECT from_key, to_key, delta, covariance, kind, source, robust FROM queued "
                              "WHERE robot = %s ORDER BY pos", r).fetchall(),
                    c.execute("SELECT stamp, anchor, relative, local_pose, odom FROM scans WHERE robot = %s "
                              "ORDER BY id", r).fetchall(),
                    c.execute("SELECT name, value FROM meta WHERE robot = %s", r).fetchall())
        except psycopg.Error as exc:
            raise _translate(exc, self) from None

    def close(self) -> None:
        conn, self.conn = getattr(self, "conn", None), None
        if conn is not None:
            try:
                conn.close()  # ends the session: its advisory lock goes with it
            except Exception:
                pass

    def __enter__(self) -> "PostgresStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _translate(exc: psycopg.Error, store: PostgresStore) -> ZenlocError:
    if getattr(exc, "sqlstate", None) == FENCE_SQLSTATE:
        return FenceRejected(f"{store.path}: {exc.diag.message_primary or exc}")
    if isinstance(exc, psycopg.OperationalError):
        return ServiceUnavailable(f"{store.path}: the store is unreachable: {str(exc).strip()}")
    return DataError(f"{store.path}: {type(exc).__name__}: {str(exc).strip()}")


def pg_stored_robots(url: str) -> list[str]:
    with _connect(url) as conn:
        _ensure_schema(url, conn)
        return [r for (r,) in conn.execute("SELECT robot FROM robots ORDER BY robot")]


def fence_audit(url: str) -> list[tuple[str, int, str, float, float]]:
    """Every scan write the fence let through: (robot, epoch, holder, stamp, unix time), in order."""
    with _connect(url) as conn:
        return [(r, int(e), h, s, t) for r, e, h, s, t in conn.execute(
            "SELECT robot, epoch, holder, stamp, extract(epoch FROM at)::float8 FROM fence_audit ORDER BY id")]
