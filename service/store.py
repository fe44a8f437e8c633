"""Durable map store: a robot's keyframes, factors and scan rows, one transaction per scan.

The worker writes what a scan added (its row, and the keyframe and factors it made)
and commits before the scan is acknowledged, so an acknowledged scan survives a
kill -9. The same file, holding one robot, is also what ``zenloc map save`` writes
and ``zenloc serve --map`` loads.

``MapStore`` is the interface (append one ``ScanBatch``, load everything back);
``SQLiteStore`` is the default backend: SQLite in WAL mode with synchronous=NORMAL,
which survives the process being killed at any instant (the WAL is in the OS once
COMMIT returns; only a power cut can lose the last transactions).
"""

from __future__ import annotations

import fcntl
import json
import os
import sqlite3
from pathlib import Path
from typing import Optional, Protocol

import numpy as np

from pipelines.records import KeyframeRow, ScanBatch, ScanRow, StoredMap
from proto.factors import RelativePoseFactor

from proto.errors import DataError, ServiceUnavailable

FORMAT = "zenloc-map"
FORMAT_VERSION = 1
SUFFIX = ".zlmap"

_SCHEMA = """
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


def _blob(a) -> bytes:
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


def _array(b: bytes, shape) -> np.ndarray:
    return np.frombuffer(b, dtype="<f8").reshape(shape).copy()


class MapStore(Protocol):
    def append(self, batch: ScanBatch) -> None: ...
    def load(self) -> StoredMap: ...
    def close(self) -> None: ...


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
            if create:
                self.db.executescript(_SCHEMA)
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
        db.execute("BEGIN")
        try:
            if batch.keyframes:
                db.executemany("INSERT INTO keyframes VALUES (?, ?, ?, ?, ?, ?)",
                               [(k.key, k.stamp, _blob(k.pose), _blob(k.local_pose), _blob(k.odom),
                                 _blob(k.points)) for k in batch.keyframes])
            if batch.factors:
                db.executemany(_INSERT_FACTOR, [(batch.first_factor + i, *_factor_row(f), 0)
                                                for i, f in enumerate(batch.factors)])
            if batch.removed:
                db.executemany("UPDATE factors SET removed = 1 WHERE id = ?", [(int(i),) for i in batch.removed])
            if batch.queued is not None:
                db.execute("DELETE FROM queued")
                db.executemany("INSERT INTO queued VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                               [(i, *_factor_row(f)) for i, f in enumerate(batch.queued)])
            s = batch.scan
            db.execute("INSERT INTO scans (stamp, anchor, relative, local_pose, odom) VALUES (?, ?, ?, ?, ?)",
                       (s.stamp, s.anchor, _blob(s.relative), _blob(s.local_pose), _blob(s.odom)))
            if batch.meta:
                db.executemany("INSERT OR REPLACE INTO meta VALUES (?, ?)",
                               [(k, json.dumps(v)) for k, v in batch.meta.items()])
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
        kfs = [KeyframeRow(k, t, _array(p, 3), _array(lp, 3), _array(o, 3), _array(pts, (-1, 2)))
               for k, t, p, lp, o, pts in db.execute("SELECT * FROM keyframes ORDER BY key")]
        rows = list(db.execute("SELECT id, from_key, to_key, delta, covariance, kind, source, robust, removed "
                               "FROM factors ORDER BY id"))
        if [r[0] for r in rows] != list(range(len(rows))):
            raise DataError(f"{self.path}: factor positions are not 0..{len(rows) - 1}")
        factors = [RelativePoseFactor(a, b, _array(d, 3), _array(c, (3, 3)), kind, bool(r), source=src)
                   for _, a, b, d, c, kind, src, r, _ in rows]
        removed = {i for i, *_, gone in rows if gone}
        queued = [RelativePoseFactor(a, b, _array(d, 3), _array(c, (3, 3)), kind, bool(r), source=src)
                  for a, b, d, c, kind, src, r in db.execute(
                      "SELECT from_key, to_key, delta, covariance, kind, source, robust FROM queued ORDER BY pos")]
        scans = [ScanRow(t, a, _array(r, 3), _array(lp, 3), _array(o, 3))
                 for t, a, r, lp, o in db.execute(
                     "SELECT stamp, anchor, relative, local_pose, odom FROM scans ORDER BY id")]
        meta = {}
        for name, value in db.execute("SELECT name, value FROM meta"):
            if name in ("format", "version", "robot"):
                continue
            try:
                meta[name] = json.loads(value)
            except ValueError:
                meta[name] = value
        known = {k.key for k in kfs}
        bad = [f for f in factors + queued if f.from_key not in known or f.to_key not in known]
        if bad or any(s.anchor not in known for s in scans):
            raise DataError(f"{self.path}: factors or scans refer to keyframes it does not hold")
        return StoredMap(self.robot, kfs, factors, scans, meta, removed, queued)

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


def robot_store_path(data_dir: Path | str, robot: str) -> Path:
    return Path(data_dir) / f"{robot}{SUFFIX}"


def stored_robots(data_dir: Path | str) -> list[str]:
    """Robots with a store in ``data_dir`` (names are validated proto names, so file-safe)."""
    d = Path(data_dir)
    if not d.is_dir():
        return []
    return sorted(p.name[: -len(SUFFIX)] for p in d.glob(f"*{SUFFIX}") if p.is_file())


def read_map(path: Path | str) -> StoredMap:
    """A saved map, read only (no lock: serving it never writes)."""
    store = SQLiteStore(path, robot="", create=False)
    try:
        return store.load()
    finally:
        store.close()
