"""The zenloc command line: eval, exit codes, and run/replay on a small synthetic log."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zenoh
from typer.testing import CliRunner

from proto.errors import DecodeError, ValidationFailed
from proto import errors as E
from frontends.laser2d import MATCHERS
from service.cli import app, exit_code, relations_within
from evaluation.relations import read_tum, write_tum
from client.session import free_port

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()
pytestmark = pytest.mark.timeout(60)


def invoke(*args: str):
    return runner.invoke(app, [str(a) for a in args])


# --------------------------------------------------------------------------- files


def straight_line(n: int = 20, step: float = 0.1, t0: float = 100.0):
    stamps = t0 + 0.5 * np.arange(n)
    poses = np.column_stack([step * np.arange(n), np.zeros(n), np.zeros(n)])
    return stamps, poses


def write_relations(path: Path, rows) -> None:
    """t1 t2 x y z roll pitch yaw, as in the published .relations files."""
    with open(path, "w") as f:
        for t1, t2, dx, dy, dyaw in rows:
            f.write(f"{t1:.6f} {t2:.6f} {dx:.6f} {dy:.6f} 0 0 0 {dyaw:.6f}\n")


def _front_ranges(x: float, half=(4.0, 3.0), n: int = 180) -> list[float]:
    """FLASER beams (-90..+89 deg, 1 deg apart) from (x, 0) facing +x in a rectangular room."""
    out = []
    for k in range(n):
        a = -math.pi / 2 + k * math.pi / n
        c, s = math.cos(a), math.sin(a)
        tx = (half[0] - x) / c if c > 1e-9 else math.inf
        ty = (half[1] / s) if s > 1e-9 else ((-half[1] / s) if s < -1e-9 else math.inf)
        out.append(min(tx, ty))
    return out


def write_carmen(path: Path, scans: int = 20, step: float = 0.05, odom_scale: float = 1.1) -> list[float]:
    """A CARMEN log of a robot driving along x in a room; odometry over-reads by ``odom_scale``.
    Returns the scan stamps."""
    stamps = []
    lines = []
    t = 1000.0
    for k in range(scans):
        x_true, x_odom = -1.0 + k * step, (-1.0 + k * step) * odom_scale
        lines.append(f"ODOM {x_odom:.6f} 0.000000 0.000000 0.5 0.0 0.0 {t:.6f} testhost {t:.6f}")
        t += 0.05
        r = " ".join(f"{v:.3f}" for v in _front_ranges(x_true))
        lines.append(f"FLASER 180 {r} {x_odom:.6f} 0 0 {x_odom:.6f} 0 0 {t:.6f} testhost {t:.6f}")
        stamps.append(t)
        t += 0.05
    path.write_text("\n".join(lines) + "\n")
    return stamps


# --------------------------------------------------------------------------- eval


def test_eval_prints_the_relation_metric(tmp_path):
    stamps, poses = straight_line()
    traj = tmp_path / "t.tum"
    write_tum(traj, stamps, poses)
    rel = tmp_path / "r.relations"
    write_relations(rel, [(stamps[0], stamps[5], 0.5, 0.0, 0.0), (stamps[3], stamps[4], 0.2, 0.0, 0.0)])
    res = invoke("eval", traj, "--relations", rel)
    assert res.exit_code == 0, res.stderr
    # errors 0 and 0.1 m: mean 0.05, std 0.05
    assert "0.0500 ± 0.0500 m" in res.stdout and "(2 relations)" in res.stdout


def test_eval_outside_the_trajectory_is_a_data_error_unless_clipped(tmp_path):
    stamps, poses = straight_line()
    traj = tmp_path / "t.tum"
    write_tum(traj, stamps, poses)
    rel = tmp_path / "r.relations"
    write_relations(rel, [(stamps[0], stamps[1], 0.1, 0.0, 0.0), (stamps[-1], stamps[-1] + 50, 1.0, 0.0, 0.0)])
    res = invoke("eval", traj, "--relations", rel)
    assert res.exit_code == E.DataError.exit_code
    assert res.stderr.startswith("zenloc: error: trajectory does not cover the relations")
    res = invoke("eval", traj, "--relations", rel, "--within-span")
    assert res.exit_code == 0 and "(1 relations)" in res.stdout


@pytest.mark.parametrize("which", ["trajectory", "relations"])
def test_missing_files_exit_with_the_data_code(tmp_path, which):
    stamps, poses = straight_line()
    traj, rel = tmp_path / "t.tum", tmp_path / "r.relations"
    write_tum(traj, stamps, poses)
    write_relations(rel, [(stamps[0], stamps[1], 0.1, 0.0, 0.0)])
    missing = tmp_path / "nope"
    res = invoke("eval", missing if which == "trajectory" else traj, "--relations",
                 missing if which == "relations" else rel)
    assert res.exit_code == 6
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("zenloc: error:") and "not found" in lines[0]


def test_unreadable_files_exit_with_the_data_code(tmp_path):
    bad = tmp_path / "bad.tum"
    bad.write_text("1 2 3\n")
    rel = tmp_path / "r.relations"
    write_relations(rel, [(1.0, 2.0, 0.1, 0.0, 0.0)])
    res = invoke("eval", bad, "--relations", rel)
    assert res.exit_code == 6 and "cannot read TUM trajectory" in res.stderr


@pytest.mark.parametrize("command", ["run", "replay"])
def test_run_and_replay_missing_log(tmp_path, command):
    res = invoke(command, tmp_path / "missing.clf")
    assert res.exit_code == 6 and "log not found" in res.stderr


def test_replay_without_a_service_is_unavailable(tmp_path):
    log = tmp_path / "tiny.clf"
    write_carmen(log, scans=3)
    res = invoke("replay", log, "--connect", f"tcp/127.0.0.1:{free_port()}", "--timeout", "1")
    assert res.exit_code == E.ServiceUnavailable.exit_code, res.stderr
    assert "zenloc: error: no zenloc service reachable" in res.stderr


def test_bad_options_are_usage_errors(tmp_path):
    assert invoke("serve", "--mode", "bogus").exit_code == 2
    assert invoke("serve", "--listen", "not-an-endpoint").exit_code == 2
    res = invoke("serve", "--config", tmp_path / "none.json")
    assert res.exit_code == 6 and "config file not found" in res.stderr
    cfg = tmp_path / "cfg.json"
    cfg.write_text('{"max_queue": 0}')
    res = invoke("serve", "--config", cfg)
    assert res.exit_code == 2 and "max_queue" in res.stderr


def test_exit_codes_come_from_one_table():
    for cls in (E.BadInput, E.TimeBackwards, E.UnknownRobot, E.Backpressure, E.NotReady,
                E.ServiceUnavailable, E.DataError):
        assert exit_code(cls("x")) == (cls.exit_code, "x")
    assert exit_code(ValidationFailed("bad"))[0] == 2
    assert exit_code(DecodeError("bad"))[1] == "[decode] bad"
    assert exit_code(zenoh.ZError("down"))[0] == 5
    assert exit_code(FileNotFoundError(2, "No such file", "/x"))[0] == 6
    assert exit_code(KeyboardInterrupt())[0] == 130
    assert exit_code(RuntimeError("bug")) == (1, "internal error: RuntimeError: bug")


def test_relations_within_keeps_pairs_inside_the_span():
    rel = np.array([[1.0, 2.0, 0, 0, 0], [2.0, 9.0, 0, 0, 0], [0.5, 1.5, 0, 0, 0]])
    np.testing.assert_array_equal(relations_within(rel, np.array([1.0, 3.0, 2.0])), rel[:1])


def test_python_dash_m_service_is_the_same_cli():
    done = subprocess.run([sys.executable, "-m", "service", "--help"], cwd=ROOT, capture_output=True,
                          text=True, timeout=30)
    assert done.returncode == 0
    for command in ("serve", "replay", "run", "eval", "status"):
        assert command in done.stdout


# --------------------------------------------------------------------------- run


def test_unknown_matcher_is_a_usage_error(tmp_path):
    res = invoke("serve", "--matcher", "bogus")
    assert res.exit_code == 2 and "unknown 2D matcher 'bogus'" in res.stderr
    cfg = tmp_path / "cfg.json"
    cfg.write_text('{"pipeline": {"laser": {"matcher": "bogus"}}}')
    res = invoke("serve", "--config", cfg)
    assert res.exit_code == 2 and "unknown 2D matcher" in res.stderr


@pytest.mark.parametrize("matcher", MATCHERS)
def test_run_with_each_matcher(tmp_path, matcher):
    log = tmp_path / "corridor.clf"
    stamps = write_carmen(log, scans=25)
    rel = tmp_path / "corridor.relations"
    write_relations(rel, [(stamps[k], stamps[k + 4], 0.2, 0.0, 0.0) for k in range(0, 20, 2)])
    out = tmp_path / "figures.json"
    res = invoke("run", log, "--relations", rel, "--json", out, "--no-progress", "--matcher", matcher)
    assert res.exit_code == 0, res.stderr + res.stdout
    figures = json.loads(out.read_text())
    assert figures["matcher"] == matcher and figures["scans_acked"] == 25
    assert figures["zenloc"]["trans_mean"] < 0.5 * figures["odometry"]["trans_mean"]


def test_run_on_a_synthetic_log(tmp_path):
    log = tmp_path / "corridor.clf"
    stamps = write_carmen(log, scans=25)
    # ground truth: 0.05 m between consecutive scans; odometry over-reads it by 10 %
    rel = tmp_path / "corridor.relations"
    write_relations(rel, [(stamps[k], stamps[k + 4], 0.2, 0.0, 0.0) for k in range(0, 20, 2)])
    out, traj = tmp_path / "figures.json", tmp_path / "traj.tum"
    res = invoke("run", log, "--relations", rel, "--trajectory-out", traj, "--json", out, "--probe-latency",
                 "--no-progress", "--map-out", tmp_path / "corridor.zlmap")
    assert res.exit_code == 0, res.stderr + res.stdout
    from service.store import read_map
    saved = read_map(tmp_path / "corridor.zlmap")
    assert len(saved.scans) == 25 and len(saved.keyframes) >= 2 and "saved corridor" in res.stdout
    assert invoke("map", "info", tmp_path / "corridor.zlmap").exit_code == 0
    figures = json.loads(out.read_text())
    assert (figures["scans_total"], figures["scans_acked"], figures["scans_refused"]) == (25, 25, 0)
    assert figures["odom_sent"] == 25 and figures["errors"] == {}
    m = figures
    assert m["odometry"]["trans_mean"] == pytest.approx(0.02, abs=1e-3)
    assert m["zenloc"]["trans_mean"] < 0.5 * m["odometry"]["trans_mean"]
    assert "cartographer_published" not in m
    assert figures["wall_s"] > 0 and figures["peak_rss_mb"] > figures["peak_rss_main_mb"] > 0
    assert figures["pose_latency_ms"]["count"] >= 0 and figures["duration_s"] > 0
    st, _ = read_tum(traj)
    np.testing.assert_allclose(st, stamps, atol=1e-6)  # one row per scan, stamps as written
    assert "zenloc" in res.stdout and "odometry alone" in res.stdout


# --------------------------------------------------------------------------- maps


def test_map_commands_refuse_what_is_not_a_map(tmp_path):
    bad = tmp_path / "bad.zlmap"
    bad.write_bytes(b"\0" * 4096)
    res = invoke("map", "info", bad)
    assert res.exit_code == 6 and "not a zenloc map" in res.output
    assert invoke("map", "info", tmp_path / "missing.zlmap").exit_code == 6
    assert invoke("serve", "--map", tmp_path / "missing.zlmap", "--listen", f"tcp/127.0.0.1:{free_port()}").exit_code == 6
    res = invoke("serve", "--map", bad, "--listen", f"tcp/127.0.0.1:{free_port()}", "--no-scouting")
    assert res.exit_code == 6


def test_map_and_data_dir_exclude_each_other(tmp_path):
    from service.store import SQLiteStore

    m = tmp_path / "m.zlmap"
    with SQLiteStore(m, "r"):
        pass
    res = invoke("serve", "--map", m, "--data-dir", tmp_path / "d", "--listen", f"tcp/127.0.0.1:{free_port()}",
                 "--no-scouting")
    assert res.exit_code == 2 and "exclude each other" in res.output


def test_map_save_and_relocalize_without_a_service_are_unavailable(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    assert invoke("map", "save", "r1", tmp_path / "m.zlmap", "--connect", ep, "--timeout", "1").exit_code == 5
    assert invoke("relocalize", "r1", "--connect", ep, "--timeout", "1").exit_code == 5
    assert not (tmp_path / "m.zlmap").exists()
    assert invoke("relocalize", "r1", "--x", "1", "--connect", ep).exit_code == 2  # x without y, theta
