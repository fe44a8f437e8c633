"""The fleet benchmark in its short form (the full one: benchmarks/bench_fleet.py --robots 10
--seconds 60, or --sweep): two robots, 5 s of Intel and FR079 each in real time, against a
`zenloc serve` of its own (thread workers here, to stay within ~15 s); its figures are there
and every scan was acknowledged."""

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_fleet  # noqa: E402

pytestmark = [pytest.mark.realdata, pytest.mark.integration, pytest.mark.timeout(120)]

KEYS = {"robots", "seconds", "robots_held", "pose_p50_ms", "pose_p99_ms", "service_rss_mb", "service_cpu_cores",
        "generator_cpu_cores", "scans_sent", "scans_acked", "scans_refused", "scan_latency_p50_ms",
        "scan_latency_p99_ms", "relation_error", "per_robot", "warmup_s", "wall_s"}


def test_robots_alternate_logs_and_spread_over_them():
    plan = bench_fleet.assignments(6, 60.0)
    assert [r["log"] for r in plan] == ["intel", "fr079"] * 3
    assert len({r["name"] for r in plan}) == 6
    for log in ("intel", "fr079"):
        offsets = [r["offset"] for r in plan if r["log"] == log]
        assert offsets == sorted(set(offsets)) and offsets[0] == 0.0


def test_two_robots_replay_and_every_scan_is_acked(data_dir):
    res = bench_fleet.run(2, 5.0, serve_args=("--workers", "thread"), grace=5.0, say=lambda *a: None)
    json.dumps(res)  # what --json writes
    assert KEYS <= set(res), KEYS - set(res)
    assert res["robots"] == 2 and res["aborted"] is None and res["robots_missing"] == 0
    assert res["scans_total"] > 40 and res["scans_sent"] == res["scans_acked"] == res["scans_total"], res
    assert res["scans_refused"] == 0
    assert [f["log"] for f in res["per_robot"]] == ["intel", "fr079"]
    for f in res["per_robot"]:
        assert f["scan_latency_ms"]["count"] == f["scans_sent"] and f["trajectory_rows"] == f["scans_sent"], f
    assert res["pose_queries"] > 50 and res["pose_p50_ms"] > 0 and res["pose_p99_ms"] >= res["pose_p50_ms"]
    assert res["service_rss_mb"] > 50 and res["service_cpu_cores"] > 0 and res["generator_cpu_cores"] > 0
    assert 0 <= res["robots_held"] <= 2
