"""The kill test in its short form: kill -9 the service during a replay of the first 120 s of
Intel (three times on SQLite, twice in the first 60 s on PostgreSQL). After each kill, before
anything is resent, the restarted service's restored last scan must be at least the newest scan
acknowledged before the kill; at the end nothing acknowledged is lost and the result matches an
uninterrupted run (the full form, 20 kills over the whole log, is benchmarks/bench_kill.py)."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_kill  # noqa: E402

pytestmark = pytest.mark.realdata


def _check(res, kills):
    k, u = res["killed"], res["uninterrupted"]
    assert k["kills"] == kills and k["replay_retries"] >= 1
    # the check before any resend: once per kill, never behind what was acknowledged
    assert len(k["restore_checks"]) == kills and k["restored_behind"] == 0, k["restore_checks"]
    assert all(c["newest_acked"] is not None for c in k["restore_checks"])
    # and the end-of-run one
    assert k["acked_lost"] == 0
    assert k["scans_in_trajectory"] == u["scans_in_trajectory"] == res["scans"]
    assert k["keyframes_without_chain_factor"] == 0 and k["keyframes"] == u["keyframes"]
    assert res["trans_ratio"] <= 1.05


def test_kill_nine_three_times_loses_nothing(tmp_path, data_dir):
    res = bench_kill.run("intel", kills=3, seconds=120, seed=1, workdir=tmp_path, quiet=True)
    _check(res, 3)
    assert res["killed"]["acked"] > 500


def test_kill_nine_on_postgresql_loses_nothing(tmp_path, data_dir, pg_url):
    res = bench_kill.run("intel", kills=2, seconds=60, seed=2, workdir=tmp_path, quiet=True, store=pg_url)
    _check(res, 2)
    assert res["store"] == "postgresql" and res["killed"]["acked"] > 200
