"""Durable map store: a robot's keyframes, factors and scan rows, one transaction per scan.

The worker writes what a scan added (its row, and the keyframe and factors it made)
and commits before the scan is acknowledged, so an acknowledged scan survives a
kill -9. The same file, holding one robot, is also what ``zenloc map save`` writes
and ``zenloc serve --map`` loads.

``MapStore`` is the interface (append one ``ScanBatch``, load everything back, close);
``open_store(target, robot)`` opens the backend a target names:

    a directory          ``SQLiteStore``, the embedded default: one DIR/<robot>.zlmap per robot,
                         SQLite in WAL mode with synchronous=NORMAL, which survives the process
                         being killed at any instant (the WAL is in the OS once COMMIT returns;
                         only a power cut can lose the last transactions); one writer per file
                         (an flock on FILE.lock)
    postgresql://...     ``PostgresStore`` (service/store_pg.py): every robot of every host in one
                         database, for several hosts; one writer per robot (an advisory lock, and
                         a lease epoch every write is fenced with, checked by the database)

Both keep a schema version and migrate older stores forward when they open them
(``SQLITE_MIGRATIONS`` here, ``store_pg.MIGRATIONS``); a store newer than this zenloc is refused.
"""

from __future__ import annotations

import fcntl
import json
import os
import sqlite3
from pathlib import Path
from typing import TYPE_CHECKING, Optional, Protocol

import numpy as np

from proto.factors import RelativePoseFactor

from proto.errors import DataError, ServiceUnavailable

if TYPE_CHECKING:  # imported where a map is built (build_map): pipelines.records pulls scipy in
    from pipelines.records import ScanBatch, StoredMap

FORMAT = "zenloc-map"
FORMAT_VERSION = 1
SUFFIX = ".zlmap"

#: the schema in versions: (version, what, SQL), applied in order by the first writer that opens
#: an older file (PRAGMA user_version holds the version; files from before versions are 0)
_SCHEMA_V1 = """
CREATE TABLE IF NOT EXISTS meta (name TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS keyframes (
    key INTEGER PRIMARY KEY, stamp REAL NOT NULL,
    pose BLOB NOT NULL,        -- map-frame estimate (at insertion; final in a saved map)
    local_pose BLOB NOT NULL,  -- in the frontend's local frame
    odom BLOB NOT NULL,
    points BLOB NOT NULL       -- (N, 2) float64, base_link
);
CREATE TABLE IF NOT EXISTS factors (
    id INTEGER PRIMARY KEY,    -- the factor's position in the graph's (append-only) factor list
    from_key INTEGER NOT NULL, to_key INTEGER NOT NULL,
    delta BLOB NOT NULL, covariance BLOB NOT NULL, kind TEXT NOT NULL, source TEXT NOT NULL,
    robust INTEGER NOT NULL,
    removed INTEGER NOT NULL DEFAULT 0  -- taken out again (a loop closure the TLS check rejected)
);
CREATE TABLE IF NOT EXISTS queued (  -- accepted factors waiting for the graph's next batched update
    pos INTEGER PRIMARY KEY, from_key INTEGER NOT NULL, to_key INTEGER NOT NULL,
    delta BLOB NOT NULL, covariance BLOB NOT NULL, kind TEXT NOT NULL, source TEXT NOT NULL,
    robust INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS scans (
    id INTEGER PRIMARY KEY, stamp REAL NOT NULL, anchor INTEGER NOT NULL,
    relative BLOB NOT NULL, local_pose BLOB NOT NULL, odom BLOB NOT NULL
);
"""
SQLITE_MIGRATIONS: list[tuple[int, str, str]] = [
    (1, "keyframes, factors, queued loop closures, scans, meta", _SCHEMA_V1),
    (2, "scans by stamp (resume looks the last one up)", "CREATE INDEX IF NOT EXISTS scans_stamp ON scans (stamp);"),
]
SCHEMA_VERSION = SQLITE_MIGRATIONS[-1][0]


def _blob(a) -> bytes:
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


def _array(b: bytes, shape) -> np.ndarray:
    return np.frombuffer(b, dtype="<f8").reshape(shape).copy()


class MapStore(Protocol):
    """One robot's durable state, whatever holds it."""

    robot: str
    #: the lease epoch this store writes with (SQLite: 0, its flock is the fence)
    epoch: int

    def append(self, batch: ScanBatch) -> None:
        """Commit what one scan added, in one transaction, before the scan is acknowledged."""

    def load(self) -> StoredMap: ...

    def close(self) -> None: ...

    def __enter__(self) -> "MapStore": ...

    def __exit__(self, *exc) -> None: ...


def is_url(target: str | Path) -> bool:
    """Does a store target name a PostgreSQL database (otherwise it is a directory)?"""
    return isinstance(target, str) and target.startswith(("postgresql://", "postgres://"))


def describe(target: str | Path) -> str:
    """A store target for logs, without its password."""
    if not is_url(target):
        return str(target)
    scheme, rest = str(target).split("://", 1)
    if "@" in rest:
        login, host = rest.rsplit("@", 1)
        rest = login.split(":", 1)[0] + "@" + host
    return f"{scheme}://{rest}"


def open_store(target: str | Path, robot: str, *, holder: Optional[str] = None,
               lock_timeout: float = 10.0, steal: bool = False, terminate_after: Optional[float] = None) -> MapStore:
    """The store of ``robot`` in ``target`` (a directory or a postgresql:// URL), created if new,
    locked for this writer, migrated to this zenloc's schema. ``holder`` names the writer in
    PostgreSQL's lease and fence audit (default: host:pid); ``steal`` (PostgreSQL): after
    ``lock_timeout`` take the lease from a writer still holding the lock (it is fenced off);
    ``terminate_after`` (PostgreSQL): the previous writer is known dead: end its sessions then."""
    if is_url(target):
        from service.store_pg import PostgresStore  # noqa: PLC0415 (psycopg only when used)

        return PostgresStore(str(target), robot, holder=holder, lock_timeout=lock_timeout, steal=steal,
                             terminate_after=terminate_after)
    Path(target).mkdir(parents=True, exist_ok=True)
    return SQLiteStore(robot_store_path(target, robot), robot, lock_timeout=lock_timeout)


class SQLiteStore:
    """One robot's store in one SQLite file; one writer at a time (an flock on FILE.lock)."""

    def __init__(self, path: Path | str, robot: str, *, create: bool = True, lock_timeout: float = 10.0):
        self.path = Path(path)
        self.robot = robot
        if not create and not self.path.is_file():
            raise DataError(f"no map file {self.path}")
        self._lock_fd: Optional[int] = None
        if create:
            self._lock(lock_timeout)
        try:
            self.db = sqlite3.connect(str(self.path), timeout=lock_timeout, isolation_level=None,
                                      check_same_thread=False)
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=NORMAL")
            self._migrate(create)
            self._check_format(create)
        except sqlite3.DatabaseError as exc:
            self.close()
            raise DataError(f"{self.path} is not a zenloc map store: {exc}") from None

    def _lock(self, timeout: float) -> None:
        # A worker of a killed service can still be finishing its last scan: wait for it.
        import time

        fd = os.open(str(self.path) + ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        deadline = time.monotonic() + timeout
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                self._lock_fd = fd
                return
            except BlockingIOError:
                if time.monotonic() > deadline:
                    os.close(fd)
                    raise ServiceUnavailable(f"{self.path} is in use by another zenloc process") from None
                time.sleep(0.05)

    epoch = 0

    def _migrate(self, create: bool) -> None:
        """Bring the file to SCHEMA_VERSION (a writer), or check that this zenloc reads it."""
        version = self.db.execute("PRAGMA user_version").fetchone()[0]
        if version > SCHEMA_VERSION:
            raise DataError(f"{self.path} has schema version {version}; this zenloc knows up to {SCHEMA_VERSION} "
                            "(a newer zenloc wrote it)")
        if not create:
            return
        for v, _, sql in SQLITE_MIGRATIONS:
            if v > version:  # each step and its version in one transaction
                self.db.executescript(f"BEGIN;\n{sql}\nPRAGMA user_version = {v};\nCOMMIT;")

    def _check_format(self, create: bool) -> None:
        rows = dict(self.db.execute("SELECT name, value FROM meta WHERE name IN ('format', 'version', 'robot')"))
        if not rows:
            if not create:
                raise DataError(f"{self.path} is not a zenloc map (no meta table rows)")
            self.db.executemany("INSERT INTO meta VALUES (?, ?)",
                                [("format", FORMAT), ("version", str(FORMAT_VERSION)), ("robot", self.robot)])
            return
        if rows.get("format") != FORMAT or rows.get("version") != str(FORMAT_VERSION):
            raise DataError(f"{self.path}: format {rows.get('format')!r} version {rows.get('version')!r}, "
                            f"this zenloc reads {FORMAT!r} version {FORMAT_VERSION}")
        self.robot = rows.get("robot", self.robot)

    # -- writing ---------------------------------------------------------------------------
    def append(self, batch: ScanBatch) -> None:
        db = self.db
        rows = batch_rows(batch)
        db.execute("BEGIN")
        try:
            if rows["keyframes"]:
                db.executemany("INSERT INTO keyframes VALUES (?, ?, ?, ?, ?, ?)", rows["keyframes"])
            if rows["factors"]:
                db.executemany(_INSERT_FACTOR, rows["factors"])
            if rows["removed"]:
                db.executemany("UPDATE factors SET removed = 1 WHERE id = ?", [(i,) for i in rows["removed"]])
            if rows["queued"] is not None:
                db.execute("DELETE FROM queued")
                db.executemany("INSERT INTO queued VALUES (?, ?, ?, ?, ?, ?, ?, ?)", rows["queued"])
            db.execute("INSERT INTO scans (stamp, anchor, relative, local_pose, odom) VALUES (?, ?, ?, ?, ?)",
                       rows["scan"])
            if rows["meta"]:
                db.executemany("INSERT OR REPLACE INTO meta VALUES (?, ?)", rows["meta"])
            db.execute("COMMIT")
        except BaseException:
            db.execute("ROLLBACK")
            raise

    def write_map(self, m: StoredMap) -> None:
        """Replace the contents with ``m`` (map save), in one transaction."""
        db = self.db
        db.execute("BEGIN")
        try:
            for table in ("keyframes", "factors", "scans"):
                db.execute(f"DELETE FROM {table}")
            db.executemany("INSERT INTO keyframes VALUES (?, ?, ?, ?, ?, ?)",
                           [(k.key, k.stamp, _blob(k.pose), _blob(k.local_pose), _blob(k.odom), _blob(k.points))
                            for k in m.keyframes])
            db.executemany(_INSERT_FACTOR, [(i, *_factor_row(f), int(i in m.removed))
                                            for i, f in enumerate(m.factors)])
            db.executemany("INSERT INTO scans (stamp, anchor, relative, local_pose, odom) VALUES (?, ?, ?, ?, ?)",
                           [(s.stamp, s.anchor, _blob(s.relative), _blob(s.local_pose), _blob(s.odom))
                            for s in m.scans])
            db.executemany("INSERT OR REPLACE INTO meta VALUES (?, ?)",
                           [(k, json.dumps(v)) for k, v in m.meta.items()] + [("robot", m.robot)])
            db.execute("COMMIT")
        except BaseException:
            db.execute("ROLLBACK")
            raise

    # -- reading ---------------------------------------------------------------------------
    def load(self) -> StoredMap:
        db = self.db
        return build_map(
            self.robot, str(self.path),
            db.execute("SELECT key, stamp, pose, local_pose, odom, points FROM keyframes ORDER BY key"),
            db.execute("SELECT id, from_key, to_key, delta, covariance, kind, source, robust, removed "
                       "FROM factors ORDER BY id"),
            db.execute("SELECT from_key, to_key, delta, covariance, kind, source, robust FROM queued ORDER BY pos"),
            db.execute("SELECT stamp, anchor, relative, local_pose, odom FROM scans ORDER BY id"),
            db.execute("SELECT name, value FROM meta"))

    def close(self) -> None:
        db = getattr(self, "db", None)
        if db is not None:
            try:
                db.close()
            except sqlite3.Error:
                pass
            self.db = None
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # releases the flock
            self._lock_fd = None

    def __enter__(self) -> "SQLiteStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_INSERT_FACTOR = ("INSERT INTO factors (id, from_key, to_key, delta, covariance, kind, source, robust, removed) "
                  "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)")


def _factor_row(f: RelativePoseFactor) -> tuple:
    return (int(f.from_key), int(f.to_key), _blob(f.delta), _blob(f.covariance), f.kind, f.source, int(f.robust))


def build_map(robot: str, where: str, keyframes, factors, queued, scans, meta) -> StoredMap:
    """A StoredMap from a store's rows (either backend: the same columns, in order), checked."""
    from pipelines.records import KeyframeRow, ScanRow, StoredMap  # noqa: PLC0415 (where the pipeline runs)

    kfs = [KeyframeRow(int(k), t, _array(p, 3), _array(lp, 3), _array(o, 3), _array(pts, (-1, 2)))
           for k, t, p, lp, o, pts in keyframes]
    rows = list(factors)
    if [r[0] for r in rows] != list(range(len(rows))):
        raise DataError(f"{where}: factor positions are not 0..{len(rows) - 1}")
    factors = [RelativePoseFactor(int(a), int(b), _array(d, 3), _array(c, (3, 3)), kind, bool(r), source=src)
               for _, a, b, d, c, kind, src, r, _ in rows]
    removed = {int(i) for i, *_, gone in rows if gone}
    queued = [RelativePoseFactor(int(a), int(b), _array(d, 3), _array(c, (3, 3)), kind, bool(r), source=src)
              for a, b, d, c, kind, src, r in queued]
    scans = [ScanRow(t, int(a), _array(r, 3), _array(lp, 3), _array(o, 3)) for t, a, r, lp, o in scans]
    values = {}
    for name, value in meta:
        if name in ("format", "version", "robot"):
            continue
        try:
            values[name] = json.loads(value)
        except ValueError:
            values[name] = value
    known = {k.key for k in kfs}
    bad = [f for f in factors + queued if f.from_key not in known or f.to_key not in known]
    if bad or any(s.anchor not in known for s in scans):
        raise DataError(f"{where}: factors or scans refer to keyframes it does not hold")
    return StoredMap(robot, kfs, factors, scans, values, removed, queued)


def batch_rows(batch: ScanBatch) -> dict:
    """One ScanBatch as the rows both backends write (keyframes, factors, removed ids, queued
    or None, the scan, meta), each a tuple in column order."""
    s = batch.scan
    return {
        "keyframes": [(int(k.key), float(k.stamp), _blob(k.pose), _blob(k.local_pose), _blob(k.odom),
                       _blob(k.points)) for k in batch.keyframes],
        "factors": [(batch.first_factor + i, *_factor_row(f), 0) for i, f in enumerate(batch.factors)],
        "removed": [int(i) for i in batch.removed],
        "queued": None if batch.queued is None else [(i, *_factor_row(f)) for i, f in enumerate(batch.queued)],
        "scan": (float(s.stamp), int(s.anchor), _blob(s.relative), _blob(s.local_pose), _blob(s.odom)),
        "meta": [(k, json.dumps(v)) for k, v in batch.meta.items()],
    }


def robot_store_path(data_dir: Path | str, robot: str) -> Path:
    return Path(data_dir) / f"{robot}{SUFFIX}"


def stored_robots(target: Path | str) -> list[str]:
    """Robots with a store in ``target``: a directory's DIR/<robot>.zlmap files (names are validated
    proto names, so file-safe), or a PostgreSQL database's robots."""
    if is_url(target):
        from service.store_pg import pg_stored_robots  # noqa: PLC0415

        return pg_stored_robots(str(target))
    d = Path(target)
    if not d.is_dir():
        return []
    return sorted(p.name[: -len(SUFFIX)] for p in d.glob(f"*{SUFFIX}") if p.is_file())


def map_keyframes(path: Path | str) -> tuple[str, int]:
    """(robot, keyframes) of a saved map, checked as read_map checks it but not loaded (the
    service checks ``--map`` at start without the pipeline's modules)."""
    store = SQLiteStore(path, robot="", create=False)
    try:
        return store.robot, int(store.db.execute("SELECT count(*) FROM keyframes").fetchone()[0])
    except sqlite3.DatabaseError as exc:
        raise DataError(f"{path} is not a zenloc map store: {exc}") from None
    finally:
        store.close()


def read_map(path: Path | str) -> StoredMap:
    """A saved map, read only (no lock: serving it never writes)."""
    store = SQLiteStore(path, robot="", create=False)
    try:
        return store.load()
    finally:
        store.close()
