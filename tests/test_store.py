"""The durable store: what a scan adds is on disk when add_scan returns, and a restart
resumes the same map (a real Intel segment, restarted in the middle). Every test of the
store interface runs on both backends: SQLite (a directory) and PostgreSQL (a throwaway
cluster's fresh database, tests/pg.py)."""

import sqlite3

import numpy as np
import pytest

from proto.factors import RelativePoseFactor
from formats.carmen import OdomRecord
from proto.errors import DataError, ServiceUnavailable
from evaluation.relations import load_relations, relation_error
from pipelines.mapping2d import PipelineConfig
from pipelines.records import KeyframeRow, ScanBatch, ScanRow
from service.replay import _scan
from service.store import SQLiteStore, is_url, open_store, read_map, robot_store_path, stored_robots
from service.workers import PipelineSettings, RobotHost


@pytest.fixture(params=["sqlite", "postgresql"])
def target(request, tmp_path):
    """A store target of each backend: a directory, or a fresh PostgreSQL database's URL."""
    if request.param == "sqlite":
        return str(tmp_path / "store")
    return request.getfixturevalue("pg_url")


def _stored(target, robot):
    """What a later writer of ``robot`` loads (for SQLite also the file as map save reads it)."""
    if not is_url(target):
        return read_map(robot_store_path(target, robot))
    with open_store(target, robot) as store:
        return store.load()


def _batch(i, kf=True):
    rows = [KeyframeRow(i, float(i), np.array([i, 0, 0.1]), np.array([i, 0, 0.0]), np.zeros(3),
                        np.random.default_rng(i).normal(size=(50, 2)))] if kf else []
    factors = [RelativePoseFactor(i - 1, i, np.array([1.0, 0, 0]), np.eye(3) * 1e-4, "scan", source="icp")] if i else []
    return ScanBatch(ScanRow(float(i), i, np.zeros(3), np.array([i, 0, 0.0]), np.zeros(3)), rows, factors,
                     first_factor=max(i - 1, 0), meta={"loops_accepted": i})


def test_round_trip_and_one_writer(target):
    with open_store(target, "r1") as store:
        for i in range(5):
            store.append(_batch(i))
        with pytest.raises(ServiceUnavailable, match="in use"):
            open_store(target, "r1", lock_timeout=0.2)
        with open_store(target, "r2") as other:  # another robot: another writer, at once
            other.append(_batch(0))
    m = _stored(target, "r1")
    assert m.robot == "r1" and len(m.keyframes) == 5 and len(m.factors) == 4 and len(m.scans) == 5
    assert m.meta["loops_accepted"] == 4 and m.last_scan_stamp == 4.0
    np.testing.assert_array_equal(m.keyframes[3].points, _batch(3).keyframes[0].points)
    np.testing.assert_array_equal(m.factors[0].covariance, np.eye(3) * 1e-4)
    assert stored_robots(target) == ["r1", "r2"] and m.removed == set()
    assert len(_stored(target, "r2").scans) == 1


def test_a_removed_factor_and_the_loop_queue_stay_as_written(target):
    with open_store(target, "r") as store:
        for i in range(4):
            store.append(_batch(i))
        b = _batch(4)
        b.removed.append(1)  # the second factor (keyframe 1 -> 2) taken out again
        loop = RelativePoseFactor(0, 3, np.array([3.0, 0, 0]), np.eye(3) * 1e-3, "loop", robust=True, source="icp")
        b.queued = [loop]
        store.append(b)
        b = _batch(5)
        b.queued = [loop, loop]
        store.append(b)
    m = _stored(target, "r")
    assert len(m.factors) == 5 and m.removed == {1}
    assert [(f.from_key, f.to_key, f.kind, f.robust) for f in m.queued] == [(0, 3, "loop", True)] * 2


def test_a_failed_transaction_leaves_nothing(target):
    with open_store(target, "r") as store:
        store.append(_batch(0))
        with pytest.raises((sqlite3.IntegrityError, DataError)):
            store.append(_batch(0))  # the same keyframe key twice
        assert len(store.load().scans) == 1
        store.append(_batch(1))      # and the store goes on
        assert len(store.load().scans) == 2


def test_not_a_map(tmp_path):
    bad = tmp_path / "x.zlmap"
    bad.write_bytes(b"not sqlite at all" * 100)
    with pytest.raises(DataError):
        read_map(bad)
    with pytest.raises(DataError):
        read_map(tmp_path / "missing.zlmap")


def _durable(config, target) -> RobotHost:
    """A robot of ``zenloc serve --store TARGET`` as its worker holds it: restored from, and
    journaled to, TARGET (DIR/intel.zlmap, or its rows in a PostgreSQL database)."""
    return RobotHost("intel", PipelineSettings(mapping=config, store=str(target)))


def _feed(host, records):
    for r in records:
        if isinstance(r, OdomRecord):
            host.add_odometry(r.stamp, r.x, r.y, r.theta)
        else:
            host.add(_scan(r, "laser"))


@pytest.mark.realdata
def test_restart_in_the_middle_resumes_the_same_map(tmp_path, target, intel_head, data_dir):
    cfg = PipelineConfig()
    records = [r for r in intel_head.records if r.stamp - intel_head.records[0].stamp < 250]
    cut = len(records) // 2
    whole_host = _durable(cfg, tmp_path / "a")
    _feed(whole_host, records)
    whole = whole_host.pipeline
    first_host = _durable(cfg, target)
    _feed(first_host, records[:cut])
    first = first_host.pipeline
    n_kf, n_f, n_s = len(first.keyframes), len(first.graph.factors), len(first.graph.scans)
    first_host.close()  # what a kill leaves: the committed transactions
    stored = _stored(target, "intel")
    assert (len(stored.keyframes), len(stored.factors), len(stored.scans)) == (n_kf, n_f, n_s)

    queued = [(f.from_key, f.to_key, f.kind) for f in first.loops.book.queued]  # accepted, not yet in the graph
    second_host = _durable(cfg, target)
    second = second_host.pipeline
    assert len(second.keyframes) == n_kf and len(second.graph.scans) == n_s
    assert [(f.from_key, f.to_key, f.kind) for f in second.loops.book.queued] == queued
    np.testing.assert_allclose(second.graph.poses(), first.graph.poses(), atol=1e-3)
    last_scan = stored.last_scan_stamp
    _feed(second_host, [r for r in records[cut:] if r.stamp > last_scan])
    st_a, pa = whole.trajectory()
    st_b, pb = second.trajectory()
    np.testing.assert_array_equal(st_a, st_b)
    rel = load_relations(data_dir / "carmen" / "intel.relations")
    written = np.array([r.stamp_written for r in records if not isinstance(r, OdomRecord)])
    keep = np.isin(np.round(rel[:, 0], 6), np.round(written, 6)) & np.isin(np.round(rel[:, 1], 6), np.round(written, 6))
    ea, eb = relation_error(written, pa, rel[keep]), relation_error(written, pb, rel[keep])
    assert eb.trans.mean() <= 1.05 * ea.trans.mean() + 1e-3
    # and the whole run is on disk as it is in memory
    whole_host.close()
    again = read_map(robot_store_path(tmp_path / "a", "intel"))
    assert len(again.scans) == len(st_a) and len(again.factors) == len(whole.graph.factors)
    m = second.snapshot()
    assert len(m.keyframes) == len(second.keyframes)
    second_host.close()


def test_restored_graph_keeps_removals_and_can_remove_more():
    from graph.pose_graph import PoseGraph2D

    chain = [RelativePoseFactor(k, k + 1, np.array([1.0, 0, 0]), np.eye(3) * 1e-4, "scan") for k in range(4)]
    wrong = RelativePoseFactor(0, 4, np.array([0.0, 3.0, 0]), np.eye(3) * 1e-4, "loop", robust=True)
    fine = RelativePoseFactor(0, 4, np.array([4.0, 0, 0]), np.eye(3) * 1e-3, "loop", robust=True)
    g = PoseGraph2D()
    g.restore(list(range(5)), [float(k) for k in range(5)], np.c_[np.arange(5.0), np.zeros(5), np.zeros(5)],
              chain + [wrong, fine], removed={4})
    assert len(g.factors) == 6 and g.removed == [wrong] and g.loop_closures == 1
    np.testing.assert_allclose(g.poses()[4], [4.0, 0, 0], atol=1e-6)  # the removed loop pulls nothing
    assert g.remove_factors([fine]) == 1 and g.removed == [wrong, fine]
