"""The kill test in its short form: kill -9 the service three times during a replay of the
first 120 s of Intel; nothing acknowledged is lost and the result matches an uninterrupted
run (the full form, 20 kills over the whole log, is benchmarks/bench_kill.py)."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_kill  # noqa: E402

pytestmark = pytest.mark.realdata


def test_kill_nine_three_times_loses_nothing(tmp_path, data_dir):
    res = bench_kill.run("intel", kills=3, seconds=120, seed=1, workdir=tmp_path, quiet=True)
    k, u = res["killed"], res["uninterrupted"]
    assert k["kills"] == 3 and k["replay_retries"] >= 1
    assert k["acked"] > 500 and k["acked_lost"] == 0
    assert k["scans_in_trajectory"] == u["scans_in_trajectory"] == res["scans"]
    assert k["keyframes_without_chain_factor"] == 0 and k["keyframes"] == u["keyframes"]
    assert res["trans_ratio"] <= 1.05
