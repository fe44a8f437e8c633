"""Load benchmark: one service, 8 robots replaying different segments of the shared logs at
real-time rate, each in its own process with its own zenoh session and a pose-query prober.

    .venv/bin/python benchmarks/bench_load.py [--robots 8] [--seconds 120] [--markdown] [--json FILE]

The service is `zenloc serve` (process workers, the defaults) in a process of its own, so
its CPU (user + sys, with its pipeline processes) and RSS are measured from /proc apart
from the robots'. Segments: Intel, FR079 and the Freiburg clinic log, each cut into
evenly spaced starts (robots 1..N take intel, fr079, clinic in turn).

Before the clock starts each robot announces itself with one odometry message (its first
pose, 1 s earlier) and waits for its pose: the service then has every robot's pipeline
process up (~1.5 s of imports each), so the figures are the steady state, not 8
interpreters importing at once. Then all robots start together; per robot it reports
scans sent / processed / refused (by code), odometry sent / refused, pose-query latency
(a query on zenloc/<robot>/pose every 20 ms, as PoseProber does) and the relation error
where the log has relations; for the service CPU, peak RSS and wall time vs data time.
Target: pose-query p99 <= 5 ms, every scan processed or explicitly refused.

A control runs meanwhile: the same prober, alone in a process of its own, against a bare
zenoh queryable in another process. Its latency is what zenoh and the machine's
scheduling cost by themselves under the same load (on a shared machine, mostly the
other load); the robots' figures beyond it are the service's (and the robot process's).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from report import print_table  # noqa: E402  (benchmarks/report.py, beside this script)

DATA = ROOT.parent / "shared" / "data" / "carmen"
ZENLOC = ROOT / ".venv" / "bin" / "zenloc"
LOGS = {"intel": "intel.clf.bz2", "fr079": "fr079.clf.bz2", "clinic": "fr-clinic_robotlaser.clf.bz2"}
RELATIONS = {"intel": "intel.relations", "fr079": "fr079.relations"}
P99_TARGET_MS = 5.0
_TICK = os.sysconf("SC_CLK_TCK")


# --------------------------------------------------------------------------- /proc


def _cpu_seconds(pid: int) -> float:
    """user + sys of one live process (0 when it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / _TICK  # utime, stime (fields 14, 15)


def _status_kib(pid: int, field: str) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _tree(pid: int) -> list[int]:
    """The process and all of its descendants (the service's worker processes)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for task in Path(f"/proc/{p}/task").iterdir():
                todo += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _segment(log, offset: float, seconds: float, max_gap: float = 5.0):
    """``seconds`` of the log from ``offset`` s after its start, moved past any silence longer
    than ``max_gap`` (the clinic log has 163 s and 198 s gaps: a robot replaying one would be idle)."""
    from formats.carmen import CarmenLog

    t = np.array([r.stamp for r in log.records])
    gaps = np.flatnonzero(np.diff(t) > max_gap)  # a gap after record g
    i = int(np.searchsorted(t, t.min() + offset))
    while True:
        inside = gaps[(gaps >= i) & (t[gaps] < t[min(i, len(t) - 1)] + seconds)]
        if not len(inside):
            break
        i = int(inside[-1]) + 1
    if i >= len(t):
        raise ValueError(f"{log.path.name}: no {seconds:g} s without a gap after {offset:.0f} s")
    keep = (t >= t[i]) & (t < t[i] + seconds)
    return CarmenLog(log.path, [r for r, k in zip(log.records, keep) if k], log.repaired_stamps,
                     log.odom_from_laser)


def _latency(lat) -> dict:
    lat = np.asarray(lat, float)
    if not len(lat):
        return {"count": 0}
    return {"count": int(len(lat)), "p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
            "max": float(lat.max())}


def robot_main(name: str, log_name: str, part: int, parts: int, seconds: float, endpoint: str, mode: str,
               out: Path, probe_period: float) -> None:
    from proto import keys, wire
    from proto.models import Odometry2D, PoseEstimate2D, RobotStatus
    from formats.carmen import OdomRecord, read_carmen
    from service.cli import relations_within
    import zenoh

    from proto.errors import NotReady, UnknownRobot
    from evaluation.relations import MissingPoseError, load_relations, relation_error
    from client.robot import query_one, wait_for_service
    from service.replay import replay_carmen
    from client.session import ZenohSettings, open_session

    full = read_carmen(DATA / LOGS[log_name])
    seg = _segment(full, full.duration * part / parts, seconds)
    offset = min(r.stamp for r in seg.records) - min(r.stamp for r in full.records)
    first = next(r for r in seg.records if isinstance(r, OdomRecord))
    with open_session(ZenohSettings(mode=mode, connect=[endpoint])) as session:
        wait_for_service(session, 30.0)
        # the warm-up: one odometry message 1 s before the segment, then wait for its pose
        hello = Odometry2D(stamp=first.stamp - 1.0, x=first.x, y=first.y, theta=first.theta)
        session.put(keys.odom(name), wire.encode(hello), congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 120
        while True:
            try:
                query_one(session, keys.pose(name), PoseEstimate2D, 5.0)
                break
            except (NotReady, UnknownRobot):  # not there yet, or its odometry not processed yet
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        print("READY", flush=True)
        sys.stdin.readline()  # GO
        cpu0 = resource.getrusage(resource.RUSAGE_SELF)
        # resume=True: the robot already sent its warm-up odometry (a fresh replay refuses that)
        result = replay_carmen(session, name, seg, realtime=True, window=8, timeout=60.0, probe_latency=True,
                               probe_period=probe_period, resume=True)
        cpu1 = resource.getrusage(resource.RUSAGE_SELF)
        status = query_one(session, keys.robot_status(name), RobotStatus, 10.0)
    by_kind = {"odom": Counter(), "scan": Counter()}
    for e in result.errors:
        by_kind["odom" if e.key.endswith("/odom") else "scan"][e.code] += 1
    figures = {
        "robot": name, "log": log_name, "offset_s": offset, "data_s": result.data_s, "wall_s": result.wall_s,
        "scans_sent": result.scans_sent, "scans_processed": result.scans_acked - result.scans_refused,
        "scans_refused": result.scans_refused, "scans_acked": result.scans_acked,
        "scan_errors": dict(by_kind["scan"]), "odom_sent": result.odom_sent, "odom_errors": dict(by_kind["odom"]),
        "errors_dropped": result.errors_dropped,
        "service": {k: getattr(status, k) for k in ("odom_received", "odom_rejected", "scans_received",
                                                     "scans_processed", "scans_rejected", "keyframes",
                                                     "loop_closures_accepted")}
        | {"errors_by_code": dict(status.errors_by_code)},
        "latency_ms": _latency(result.pose_latency_ms), "latencies": [float(v) for v in result.pose_latency_ms],
        "probe_errors": result.pose_probe_errors, "probe_timeouts": result.pose_probe_timeouts,
        "cpu_s": (cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime),
        "processing_ms_p50": float(np.median(result.processing_ms)) if len(result.processing_ms) else None,
    }
    if log_name in RELATIONS and len(result.stamps):
        rel = relations_within(load_relations(DATA / RELATIONS[log_name]), result.stamps)
        try:
            e = relation_error(result.stamps, result.poses, rel) if len(rel) else None
            o = relation_error(result.stamps, result.odom_poses, rel) if len(rel) else None
        except MissingPoseError as exc:  # a refused scan a relation needs
            e = o = None
            figures["relations_missing"] = str(exc)
        if e is not None:
            figures["relation"] = {"count": e.count, "trans_mean": e.trans_mean, "trans_std": e.trans_std,
                                   "rot_mean_deg": e.rot_mean_deg, "rot_std_deg": e.rot_std_deg,
                                   "odom_trans_mean": o.trans_mean, "odom_rot_mean_deg": o.rot_mean_deg}
    out.write_text(json.dumps(figures))


# --------------------------------------------------------------------------- the control


NULL_ROBOT = "null"


def null_service_main(endpoint: str) -> None:
    """A bare zenoh queryable on zenloc/null/pose in a process of its own, answering a fixed
    PoseEstimate2D: what a pose query costs with zenoh and this machine's scheduling alone."""
    from proto import keys, wire
    from proto.models import PoseEstimate2D
    from client.session import ZenohSettings, open_session

    payload = wire.encode(PoseEstimate2D(stamp=1.0, x=0.0, y=0.0, theta=0.0, covariance=np.eye(3),
                                                source="fused"))

    def answer(query) -> None:
        query.reply(keys.pose(NULL_ROBOT), payload)
        query.drop()

    with open_session(ZenohSettings(listen=[endpoint])) as session:
        q = session.declare_queryable(keys.pose(NULL_ROBOT), answer)
        print("READY", flush=True)
        sys.stdin.read()  # until the benchmark closes our stdin
        q.undeclare()


def control_main(endpoint: str, mode: str, seconds: float, out: Path, probe_period: float) -> None:
    """The robots' prober, alone in its process, against the bare queryable, for as long as they replay."""
    from proto import keys
    from proto.models import PoseEstimate2D
    from client.replay import PoseProber
    from client.robot import query_one
    from client.session import ZenohSettings, open_session

    with open_session(ZenohSettings(mode=mode, connect=[endpoint])) as session:
        deadline = time.monotonic() + 30
        while True:
            try:
                query_one(session, keys.pose(NULL_ROBOT), PoseEstimate2D, 1.0)
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        print("READY", flush=True)
        sys.stdin.readline()  # GO
        with PoseProber(session, NULL_ROBOT, probe_period) as prober:
            time.sleep(seconds)
    out.write_text(json.dumps({"latencies": prober.latencies_ms, "timeouts": prober.timeouts}))


# --------------------------------------------------------------------------- the benchmark


def _assignments(n: int) -> list[tuple[str, str, int, int]]:
    """(robot, log, part, parts): robots take the logs in turn, each log cut in evenly spaced starts."""
    order = [list(LOGS)[i % len(LOGS)] for i in range(n)]
    parts = Counter(order)
    seen: Counter = Counter()
    out = []
    for i, log in enumerate(order):
        out.append((f"r{i + 1}-{log}", log, seen[log], parts[log]))
        seen[log] += 1
    return out


def run(robots: int = 8, seconds: float = 120.0, mode: str = "client", probe_period: float = 0.02,
        quiet: bool = False) -> dict:
    from client.robot import wait_for_service
    from client.session import ZenohSettings, free_port, open_session

    say = (lambda *a: None) if quiet else (lambda *a: print(*a, file=sys.stderr, flush=True))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    service = subprocess.Popen([str(ZENLOC), "serve", "--listen", endpoint, "--log-level", "WARNING",
                                "--status-every", "3600"], stdin=subprocess.DEVNULL)
    procs: list[subprocess.Popen] = []  # the robots, then the control prober
    helpers: list[subprocess.Popen] = []
    try:
        with open_session(ZenohSettings(connect=[endpoint])) as s:
            wait_for_service(s, 60.0)
        with tempfile.TemporaryDirectory(prefix="bench-load-") as tmp:
            outs = []
            for name, log, part, parts in _assignments(robots):
                out = Path(tmp) / f"{name}.json"
                outs.append(out)
                procs.append(subprocess.Popen(
                    [sys.executable, __file__, "--robot-worker", name, log, str(part), str(parts), str(seconds),
                     endpoint, mode, str(out), str(probe_period)],
                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True))
            null_endpoint = f"tcp/127.0.0.1:{free_port()}"
            null = subprocess.Popen([sys.executable, __file__, "--null-service", null_endpoint],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            helpers.append(null)
            if null.stdout.readline().strip() != "READY":
                raise RuntimeError("the control queryable did not start")
            control_out = Path(tmp) / "control.json"
            procs.append(subprocess.Popen(
                [sys.executable, __file__, "--control-prober", null_endpoint, mode, str(seconds), str(control_out),
                 str(probe_period)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True))
            t_warm = time.perf_counter()
            for p in procs:
                line = p.stdout.readline()
                if line.strip() != "READY":
                    raise RuntimeError(f"a robot process did not get ready (exit code {p.poll()})")
            warmup_s = time.perf_counter() - t_warm
            say(f"{robots} robots ready after {warmup_s:.1f} s (log reading, pipeline processes up); "
                f"replaying {seconds:.0f} s each in real time")
            tree0 = _tree(service.pid)
            cpu0 = {pid: _cpu_seconds(pid) for pid in tree0}
            load0 = os.getloadavg()
            t0 = time.perf_counter()
            for p in procs:
                p.stdin.write("GO\n")
                p.stdin.flush()
            rss_peak = 0
            while any(p.poll() is None for p in procs):
                tree = _tree(service.pid)
                rss_peak = max(rss_peak, sum(_status_kib(pid, "VmRSS") for pid in tree))
                for pid in tree:
                    cpu0.setdefault(pid, 0.0)  # a process that started during the run: all of its time
                time.sleep(0.5)
            wall = time.perf_counter() - t0
            tree = _tree(service.pid)
            cpu = sum(_cpu_seconds(pid) - cpu0.get(pid, 0.0) for pid in tree)
            cpu_main = _cpu_seconds(service.pid) - cpu0[service.pid]
            hwm = sum(_status_kib(pid, "VmHWM") for pid in tree)
            load1 = os.getloadavg()
            failed = [p.returncode for p in procs if p.returncode != 0]
            if failed:
                raise RuntimeError(f"{len(failed)} robot processes failed (exit codes {failed})")
            results = [json.loads(o.read_text()) for o in outs]
            control = json.loads(control_out.read_text())
    finally:
        for p in helpers:
            p.stdin.close()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
        for p in procs:
            if p.poll() is None:
                p.kill()
        service.terminate()
        try:
            service.wait(30)
        except subprocess.TimeoutExpired:
            service.kill()
    cores = os.cpu_count() or 1
    lat_all = np.concatenate([np.asarray(r["latencies"], float) for r in results])
    for r in results:
        del r["latencies"]
    return {
        "robots": results, "seconds": seconds, "mode": mode, "warmup_s": warmup_s, "wall_s": wall,
        "data_s": sum(r["data_s"] for r in results),
        "service_cpu_s": cpu, "service_main_cpu_s": cpu_main, "service_processes": len(tree),
        "service_cpu_pct_core": 100 * cpu / wall, "service_cpu_pct_machine": 100 * cpu / wall / cores,
        "service_main_cpu_pct_core": 100 * cpu_main / wall,
        "robots_cpu_pct_core": 100 * sum(r["cpu_s"] for r in results) / wall,
        "peak_rss_mb_sampled": rss_peak / 1024, "peak_rss_mb_sum_of_peaks": hwm / 1024,
        "latency_ms_all": _latency(lat_all),
        "control_latency_ms": _latency(control["latencies"]) | {"timeouts": control["timeouts"]}, "loadavg_before": load0, "loadavg_after": load1, "cores": cores,
        "all_accounted": all(_accounted(r) for r in results),
    }


def _accounted(r: dict) -> bool:
    """sent == processed + refused, on the robot's side and in the service's counters."""
    s = r["service"]
    return (r["scans_sent"] == r["scans_processed"] + r["scans_refused"] == s["scans_received"]
            and r["scans_processed"] == s["scans_processed"] and r["scans_refused"] == s["scans_rejected"]
            and sum(r["scan_errors"].values()) == r["scans_refused"] and r["errors_dropped"] == 0
            and s["odom_received"] == r["odom_sent"] + 1  # + the warm-up message
            and s["odom_rejected"] == sum(r["odom_errors"].values()))


def _codes(errors: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(errors.items())) or "-"


def print_report(res: dict, markdown: bool) -> None:
    head = ("robot", "segment", "scans sent / processed / refused", "refused by code", "odometry sent / refused",
            "pose query p50 / p99 / max (ms)", "queries", "relation error (trans m, rot deg)",
            "wall / data (s)", f"p99 <= {P99_TARGET_MS:g} ms", "all accounted")
    rows = []
    for r in res["robots"]:
        lat = r["latency_ms"]
        rel = r.get("relation")
        rows.append((
            r["robot"], f"{r['log']} {r['offset_s']:.0f}-{r['offset_s'] + r['data_s']:.0f} s",
            f"{r['scans_sent']} / {r['scans_processed']} / {r['scans_refused']}", _codes(r["scan_errors"]),
            f"{r['odom_sent']} / {sum(r['odom_errors'].values())}",
            f"{lat['p50']:.2f} / {lat['p99']:.2f} / {lat['max']:.1f}" if lat["count"] else "n/a",
            f"{lat['count']}" + (f" ({r['probe_timeouts']} timed out)" if r["probe_timeouts"] else ""),
            (f"{rel['trans_mean']:.4f}, {rel['rot_mean_deg']:.3f} ({rel['count']} relations)" if rel
             else ("poses missing" if "relations_missing" in r else "no relations")),
            f"{r['wall_s']:.0f} / {r['data_s']:.0f}",
            "yes" if lat["count"] and lat["p99"] <= P99_TARGET_MS else "NO",
            "yes" if _accounted(r) else "NO",
        ))
    print_table(head, rows, markdown)
    a = res["latency_ms_all"]
    print(f"\nall robots: pose query p50 {a['p50']:.2f} ms, p99 {a['p99']:.2f} ms, max {a['max']:.1f} ms "
          f"({a['count']} queries); every scan processed or explicitly refused: "
          f"{'yes' if res['all_accounted'] else 'NO'}")
    c = res["control_latency_ms"]
    print(f"control (the same prober alone in its process, against a bare zenoh queryable in another, "
          f"meanwhile): p50 {c['p50']:.2f} ms, p99 {c['p99']:.2f} ms, max {c['max']:.1f} ms ({c['count']} queries)")
    print(f"service ({res['service_processes']} processes: zenloc serve + its pipeline processes): CPU "
          f"{res['service_cpu_pct_core']:.0f} % of one core ({res['service_cpu_pct_machine']:.0f} % of the "
          f"{res['cores']}-core machine; the serve process alone {res['service_main_cpu_pct_core']:.0f} %), "
          f"peak RSS {res['peak_rss_mb_sampled']:.0f} MB (sampled every 0.5 s; sum of the processes' own peaks "
          f"{res['peak_rss_mb_sum_of_peaks']:.0f} MB); the {len(res['robots'])} robot processes "
          f"{res['robots_cpu_pct_core']:.0f} % of one core")
    print(f"wall {res['wall_s']:.0f} s for {res['data_s']:.0f} s of data in all ({len(res['robots'])} x "
          f"{res['seconds']:.0f} s in real time); warm-up {res['warmup_s']:.0f} s; load average "
          f"{res['loadavg_before'][0]:.1f} before, {res['loadavg_after'][0]:.1f} after")


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--robot-worker":
        name, log, part, parts, seconds, endpoint, mode, out, period = sys.argv[2:11]
        robot_main(name, log, int(part), int(parts), float(seconds), endpoint, mode, Path(out), float(period))
        return
    if len(sys.argv) > 1 and sys.argv[1] == "--null-service":
        return null_service_main(sys.argv[2])
    if len(sys.argv) > 1 and sys.argv[1] == "--control-prober":
        endpoint, mode, seconds, out, period = sys.argv[2:7]
        return control_main(endpoint, mode, float(seconds), Path(out), float(period))
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=120.0, help="data seconds each robot replays")
    ap.add_argument("--mode", choices=("client", "peer"), default="client", help="the robots' zenoh mode")
    ap.add_argument("--probe-period", type=float, default=0.02)
    ap.add_argument("--markdown", action="store_true", help="print the README table")
    ap.add_argument("--json", type=Path, help="write every figure as JSON")
    args = ap.parse_args()
    res = run(args.robots, args.seconds, args.mode, args.probe_period)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    print_report(res, args.markdown)


if __name__ == "__main__":
    main()
