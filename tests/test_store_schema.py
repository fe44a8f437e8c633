"""The store's schema versions (both backends migrate an older store forward and refuse a newer
one) and PostgreSQL's fencing: a writer whose lease was taken over cannot write one more row,
and it is the database that refuses it."""

import sqlite3

import numpy as np
import pytest

from proto.errors import DataError
from service import store as sqlite_store
from service.store import open_store, read_map, robot_store_path
from tests.test_store import _batch


def _old_file(path):
    """A store as zenloc wrote it before schema versions: the v1 tables, user_version 0."""
    db = sqlite3.connect(str(path), isolation_level=None)
    db.executescript(sqlite_store.SQLITE_MIGRATIONS[0][2])
    db.executemany("INSERT INTO meta VALUES (?, ?)", [("format", sqlite_store.FORMAT), ("version", "1"),
                                                     ("robot", "old")])
    db.close()


def test_sqlite_migrates_an_old_file_and_refuses_a_newer_one(tmp_path):
    d = tmp_path / "store"
    d.mkdir()
    path = robot_store_path(d, "old")
    _old_file(path)
    assert read_map(path).scans == []          # reading does not migrate (a saved map stays as it is)
    with open_store(d, "old") as store:
        store.append(_batch(0))
    db = sqlite3.connect(str(path))
    assert db.execute("PRAGMA user_version").fetchone()[0] == sqlite_store.SCHEMA_VERSION >= 2
    assert db.execute("SELECT name FROM sqlite_master WHERE name = 'scans_stamp'").fetchone()
    db.execute(f"PRAGMA user_version = {sqlite_store.SCHEMA_VERSION + 1}")
    db.close()
    for opening in (lambda: open_store(d, "old"), lambda: read_map(path)):
        with pytest.raises(DataError, match="schema version"):
            opening()


def test_postgresql_migrates_a_v1_database_and_refuses_a_newer_one(pg_url):
    import psycopg

    from service import store_pg

    with psycopg.connect(pg_url, autocommit=True) as c:   # a database of the first schema version
        c.execute("CREATE TABLE schema_migrations (version INTEGER PRIMARY KEY, what TEXT NOT NULL, "
                  "applied_at TIMESTAMPTZ NOT NULL DEFAULT now())")
        c.execute(store_pg.MIGRATIONS[0][2])
        c.execute("INSERT INTO schema_migrations (version, what) VALUES (1, 'v1')")
        c.execute("INSERT INTO robots (robot) VALUES ('old')")
        row = sqlite_store.batch_rows(_batch(0))
        c.execute("INSERT INTO keyframes VALUES ('old', %s, %s, %s, %s, %s, %s)", row["keyframes"][0])
        c.execute("INSERT INTO scans (robot, stamp, anchor, relative, local_pose, odom) VALUES "
                  "('old', %s, %s, %s, %s, %s)", row["scan"])
    with open_store(pg_url, "old") as store:
        assert len(store.load().scans) == 1
        store.append(_batch(1))
        assert store.epoch == 1
    with psycopg.connect(pg_url, autocommit=True) as c:
        assert [v for (v,) in c.execute("SELECT version FROM schema_migrations ORDER BY version")] == \
            list(range(1, store_pg.SCHEMA_VERSION + 1))
        c.execute("INSERT INTO schema_migrations (version, what) VALUES (%s, 'from the future')",
                  (store_pg.SCHEMA_VERSION + 1,))
    store_pg._migrated.discard(pg_url)    # this process checked it already; a new one would not have
    with pytest.raises(DataError, match="schema"):
        open_store(pg_url, "old")


def test_a_taken_over_writer_is_fenced_off_by_the_database(pg_url):
    import psycopg

    from service.store_pg import FENCE_SQLSTATE, FenceRejected, PostgresStore, fence_audit

    a = open_store(pg_url, "r", holder="host-a")
    a.append(_batch(0))
    # host-a is alive but was declared gone (a partition): host-b takes the lease without its lock
    b = PostgresStore(pg_url, "r", holder="host-b", lock_timeout=0.2, steal=True)
    assert (a.epoch, b.epoch, b.locked) == (1, 2, False)
    with pytest.raises(FenceRejected, match="epoch 2 held by host-b"):
        a.append(_batch(1))
    b.append(_batch(1))
    # not a Python check: the database itself refuses a stale epoch, and a wrong holder
    row = sqlite_store.batch_rows(_batch(2))["scan"]
    with psycopg.connect(pg_url, autocommit=True) as c:
        for epoch, holder in ((1, "host-a"), (2, "host-a"), (3, "host-b")):
            with pytest.raises(psycopg.Error) as err:
                c.execute("INSERT INTO scans (robot, stamp, anchor, relative, local_pose, odom, epoch, holder) "
                          "VALUES ('r', %s, %s, %s, %s, %s, %s, %s)", (*row, epoch, holder))
            assert err.value.sqlstate == FENCE_SQLSTATE
        with pytest.raises(psycopg.Error):
            c.execute("UPDATE factors SET removed = 1, epoch = 1, holder = 'host-a' WHERE robot = 'r'")
    m = b.load()
    assert [s.stamp for s in m.scans] == [0.0, 1.0] and len(m.keyframes) == 2
    a.close()
    b.close()
    audit = fence_audit(pg_url)
    assert [(r, e, h, s) for r, e, h, s, _ in audit] == [("r", 1, "host-a", 0.0), ("r", 2, "host-b", 1.0)]
    np.testing.assert_array_less(audit[0][4], audit[1][4] + 1e-9)


def test_the_sessions_of_a_dead_hosts_orphan_are_ended_to_take_over(pg_url):
    """A fleet host whose previous owner is gone does not wait out the orphaned pipeline that
    still holds the robot's lock: its database sessions are ended, the lock and its open
    transaction go with them, and the orphan cannot write again."""
    from proto.errors import ServiceUnavailable
    from service.store_pg import PostgresStore

    orphan = open_store(pg_url, "r", holder="dead-host")
    orphan.append(_batch(0))
    t = __import__("time").monotonic()
    b = PostgresStore(pg_url, "r", holder="host-b", lock_timeout=10.0, terminate_after=0.2)
    assert b.locked and b.terminated == 1 and __import__("time").monotonic() - t < 5
    with pytest.raises(ServiceUnavailable):
        orphan.append(_batch(1))
    b.append(_batch(1))
    assert [s.stamp for s in b.load().scans] == [0.0, 1.0]
    orphan.close()
    b.close()
