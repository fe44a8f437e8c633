"""Failover in its short form (the full one: benchmarks/bench_failover.py --hosts 3 --robots 12
--kills 6): two `zenloc serve --fleet` hosts behind a router on one PostgreSQL store, three
robots replaying the first 30 s of Intel; one host killed with SIGKILL: its robots resume on the
other from the store within seconds, and it takes its share back when restarted; no
acknowledged scan lost, never two writers of one robot (the database's fence audit)."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_failover  # noqa: E402

pytestmark = [pytest.mark.realdata, pytest.mark.integration, pytest.mark.timeout(300)]


def test_a_killed_host_s_robots_resume_on_the_other_and_come_back(tmp_path, data_dir, pg_cluster):
    # acks a robot never saw (its session closed while they were on the way) are resent and
    # acked again as already stored, or not: "acked" is what the robots received
    res = bench_failover.run(hosts=2, robots=3, kills=1, seconds=30, workers="thread", workdir=tmp_path,
                             quiet=True, baseline=False, cluster=pg_cluster)
    k = res["killed"]
    print(k)
    assert res["kills"] == 1 and k["completed"] == 3, k
    assert res["acked_lost"] == 0 and k["audit_rows"] == 3 * k["scans_per_robot"], k   # every scan stored once
    assert res["max_writers_per_robot"] == 1 and k["acked"] >= 0.9 * k["audit_rows"], k
    assert k["unresumed"] == 0 and k["not_handed_back"] == 0 and k.get("resume_n", 0) >= 1, k
    assert res["resume_p99_s"] <= 5.0, k
