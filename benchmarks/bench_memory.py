"""Memory benchmark: what the service (its process and its pool of worker processes) takes
with 1, 10 and 50 robots, each sent the same few hundred real Intel scans, and what one robot
through ``zenloc run`` peaks at.

    .venv/bin/python benchmarks/bench_memory.py [--robots 1,10,50] [--scans 300] [--pool N]
        [--parallel 4] [--run-seconds 120] [--json FILE]

The service is ``zenloc serve --pool N`` (default: one worker per core) in a process of its
own; its RSS and that of its children (the workers) are read from /proc/<pid>/status
(VmRSS now, VmHWM the peak) after each step, with every robot's replay finished and the
service idle. Robots are added in steps (first up to 1, then 10, then 50), ``--parallel`` of
them replaying at once (window 8, as fast as the acks come), each the first ``--scans`` scans
of intel.clf.bz2 (and its odometry) as robot rN (beyond 64 robots the service is given a
config with that ``max_robots``). Meanwhile robot r0's pose is queried every 20 ms by a
process of its own (PoseProber): the query latency while the others' pipelines are busy;
and, as the control, the same prober in another process against a bare zenoh queryable
(benchmarks/bench_load.py --null-service): what the loaded machine costs by itself.
Reported: RSS per step, MB per extra robot between steps. Targets (issue 16): 100 robots
<= 4 GB in total, each further 2D robot <= 30 MB, pose query p99 <= 5 ms.

Then ``zenloc run`` on the first ``--run-seconds`` s of Intel (its own peak RSS figure:
service process plus its one worker process, ``--pool 1``). Target: <= 300 MB.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data" / "carmen"
INTEL = DATA / "intel.clf.bz2"
PYTHON = sys.executable
ENV = dict(os.environ, PYTHONPATH=str(ROOT))

from bench_load import _cpu_seconds, _status_kib, _tree  # noqa: E402  (beside this script)

#: a robot-side process of its own querying a robot's pose every 20 ms (as PoseProber does) until
#: its stdin closes, then printing the latencies: not slowed by this process's replays' GIL
PROBER = """
import json, sys
from client.replay import PoseProber
from client.session import ZenohSettings, open_session
with open_session(ZenohSettings(connect=[sys.argv[1]])) as session:
    with PoseProber(session, sys.argv[2], 0.02) as prober:
        sys.stdin.read()
print(json.dumps(prober.latencies_ms))
"""


def _children(pid: int) -> list[int]:
    """The service's descendants (its worker processes)."""
    return sorted(set(_tree(pid)[1:]))


def memory(pid: int) -> dict:
    """MB now and at peak of the service process and of each of its children (the workers)."""
    own = {f: _status_kib(pid, f) for f in ("VmRSS", "VmHWM")}
    kids = {c: {f: _status_kib(c, f) for f in ("VmRSS", "VmHWM")} for c in _children(pid)}
    kids = {c: {f: v for f, v in m.items() if v} for c, m in kids.items()}
    kids = {c: m for c, m in kids.items() if m}
    mb = 1 / 1024
    return {"service_mb": own.get("VmRSS", 0) * mb, "service_peak_mb": own.get("VmHWM", 0) * mb,
            "workers_mb": [m.get("VmRSS", 0) * mb for m in kids.values()],
            "workers_peak_mb": [m.get("VmHWM", 0) * mb for m in kids.values()],
            "total_mb": (own.get("VmRSS", 0) + sum(m.get("VmRSS", 0) for m in kids.values())) * mb,
            "total_peak_mb": (own.get("VmHWM", 0) + sum(m.get("VmHWM", 0) for m in kids.values())) * mb}


def segment(scans: int):
    """The first ``scans`` scans of Intel, with the odometry among them."""
    from formats.carmen import CarmenLog, ScanRecord, read_carmen

    log = read_carmen(INTEL, max_seconds=max(60.0, scans * 0.5))
    out, n = [], 0
    for r in log.records:
        if isinstance(r, ScanRecord):
            if n == scans:
                break
            n += 1
        out.append(r)
    return CarmenLog(log.path, out, log.repaired_stamps, log.odom_from_laser)


def _latency(lat) -> dict:
    lat = np.asarray(lat, float)
    if not len(lat):
        return {"count": 0}
    return {"count": int(len(lat)), "p50_ms": float(np.percentile(lat, 50)),
            "p99_ms": float(np.percentile(lat, 99)), "max_ms": float(lat.max())}


def fleet(robots: list[int], scans: int, pool: int | None, parallel: int, say=print) -> dict:
    from client.robot import wait_for_service
    from client.session import ZenohSettings, free_port, open_session
    from service.replay import replay_carmen

    seg = segment(scans)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    null_endpoint = f"tcp/127.0.0.1:{free_port()}"
    null = subprocess.Popen([PYTHON, str(ROOT / "benchmarks" / "bench_load.py"), "--null-service", null_endpoint],
                            cwd=ROOT, env=ENV, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    if null.stdout.readline().strip() != "READY":
        raise RuntimeError("the control queryable did not start")
    args = [PYTHON, "-m", "service", "serve", "--listen", endpoint, "--status-every", "3600",
            "--log-level", "WARNING"] + ([] if pool is None else ["--pool", str(pool)])
    if max(robots) > 64:  # the default max_robots
        config = tempfile.NamedTemporaryFile("w", prefix="bench-memory-", suffix=".json", delete=False)
        config.write(json.dumps({"max_robots": max(robots)}))
        config.close()
        args += ["--config", config.name]
    log = tempfile.NamedTemporaryFile("w+", prefix="bench-memory-", suffix=".log", delete=False)
    proc = subprocess.Popen(args, cwd=ROOT, env=ENV, stdout=log, stderr=subprocess.STDOUT)
    steps = []
    try:
        with open_session(ZenohSettings(connect=[endpoint])) as session:
            wait_for_service(session, 60.0)
            time.sleep(3.0)  # every worker imported (the first is, once the service answers)
            idle = memory(proc.pid)
            say(f"no robot: service {idle['service_mb']:.0f} MB, {len(idle['workers_mb'])} workers "
                f"{', '.join(f'{m:.0f}' for m in idle['workers_mb'])} MB, total {idle['total_mb']:.0f} MB")
            done = 0
            for target in robots:
                names = [f"r{i}" for i in range(done, target)]
                lock = threading.Lock()
                failed: list[str] = []
                t0 = time.perf_counter()
                cpu0 = _cpu_seconds(proc.pid), sum(_cpu_seconds(c) for c in _children(proc.pid))

                def work() -> None:
                    while True:
                        with lock:
                            if not names:
                                return
                            name = names.pop(0)
                        try:
                            res = replay_carmen(session, name, seg, window=8, timeout=120.0)
                            accepted = res.scans_acked - res.scans_refused
                            if accepted != scans:
                                failed.append(f"{name}: {accepted} of {scans} accepted")
                        except Exception as exc:  # noqa: BLE001 (reported)
                            failed.append(f"{name}: {type(exc).__name__}: {exc}")

                threads = [threading.Thread(target=work) for _ in range(min(parallel, target - done))]
                probers = [] if done == 0 else [subprocess.Popen(   # r0 exists from the first step on
                    [PYTHON, "-c", PROBER, where, robot], cwd=ROOT, env=ENV, stdin=subprocess.PIPE,
                    stdout=subprocess.PIPE, text=True) for where, robot in ((endpoint, "r0"), (null_endpoint, "null"))]
                for t in threads:
                    t.start()
                for t in threads:
                    t.join()
                wall = time.perf_counter() - t0
                cpu = (_cpu_seconds(proc.pid) - cpu0[0], sum(_cpu_seconds(c) for c in _children(proc.pid)) - cpu0[1])
                lat, control = [_latency(json.loads(p.communicate("", 60)[0])) for p in probers] or \
                    [{"count": 0}, {"count": 0}]
                time.sleep(2.0)
                m = memory(proc.pid)
                step = {"robots": target, "added": target - done, "wall_s": wall, "failed": failed,
                        "pose_query_while_replaying": lat, "control_query": control,
                        "service_cpu_s": cpu[0], "workers_cpu_s": cpu[1], **m}
                steps.append(step)
                say(f"{target} robots ({target - done} added in {wall:.0f} s, CPU: service {cpu[0]:.0f} s, workers "
                    f"{cpu[1]:.0f} s{', FAILED ' + str(failed) if failed else ''}): "
                    f"service {m['service_mb']:.0f} MB (peak {m['service_peak_mb']:.0f}), workers "
                    f"{', '.join(f'{x:.0f}' for x in m['workers_mb'])} MB (peak "
                    f"{', '.join(f'{x:.0f}' for x in m['workers_peak_mb'])}), total {m['total_mb']:.0f} MB "
                    f"(peak {m['total_peak_mb']:.0f})"
                    + (f"; r0 pose query p50 {lat['p50_ms']:.2f} ms, p99 {lat['p99_ms']:.2f} ms, "
                       f"max {lat['max_ms']:.1f} ms ({lat['count']}); control p50 {control['p50_ms']:.2f}, "
                       f"p99 {control['p99_ms']:.2f} ms" if lat.get("count") and control.get("count") else ""))
                done = target
    finally:
        proc.terminate()
        null.stdin.close()
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
        null.wait(10)
    per = []
    prev = {"robots": 0, **idle}
    for s in steps:
        per.append({"from": prev["robots"], "to": s["robots"],
                    "mb_per_robot": (s["total_mb"] - prev["total_mb"]) / max(1, s["robots"] - prev["robots"]),
                    "service_mb_per_robot": (s["service_mb"] - prev["service_mb"]) / max(1, s["robots"] - prev["robots"])})
        prev = s
    for p in per:
        say(f"robots {p['from']} -> {p['to']}: {p['mb_per_robot']:.1f} MB per robot in total "
            f"({p['service_mb_per_robot']:.1f} MB of it in the service process)")
    return {"scans_per_robot": scans, "pool": pool, "idle": idle, "steps": steps, "per_robot": per,
            "service_log": log.name}


def zenloc_run(seconds: float, say=print) -> dict:
    """``zenloc run``'s own peak figure (the sum of its process's and its worker's peaks: an
    upper bound, they need not peak together) and the largest sum of their VmRSS sampled
    every 0.1 s meanwhile (what they did take together)."""
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "figures.json"
        t0 = time.perf_counter()
        proc = subprocess.Popen([PYTHON, "-m", "service", "run", str(INTEL), "--seconds", str(seconds), "--json",
                                 str(out), "--no-progress"], cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True)
        together = 0.0
        while proc.poll() is None:
            m = memory(proc.pid)
            together = max(together, m["total_mb"])
            time.sleep(0.1)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"zenloc run failed: {proc.stderr.read()[-2000:]}")
        fig = json.loads(out.read_text())
    res = {"seconds": seconds, "wall_s": wall, **{k: fig[k] for k in fig if k.startswith("peak_rss")},
           "sampled_total_mb": together, "scans": fig["scans_acked"] - fig["scans_refused"]}
    say(f"zenloc run, first {seconds:g} s of Intel: peak RSS {res['peak_rss_mb']:.0f} MB (service process "
        f"{res['peak_rss_main_mb']:.0f} MB + its worker {res['peak_rss_pipeline_mb']:.0f} MB); together at most "
        f"{together:.0f} MB at any one time (sampled); {res['scans']} scans in {wall:.0f} s")
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", default="1,10,50", help="robot counts to measure at, ascending")
    ap.add_argument("--scans", type=int, default=300, help="Intel scans each robot is sent")
    ap.add_argument("--pool", type=int, help="the service's worker processes (default: one per core)")
    ap.add_argument("--parallel", type=int, default=4, help="robots replaying at once")
    ap.add_argument("--run-seconds", type=float, default=120.0, help="zenloc run on this much of Intel (0: skip)")
    ap.add_argument("--json", type=Path, help="write the figures here")
    a = ap.parse_args()
    out = {"fleet": fleet(sorted(int(x) for x in a.robots.split(",")), a.scans, a.pool, a.parallel)}
    if a.run_seconds > 0:
        out["run"] = zenloc_run(a.run_seconds)
    if a.json is not None:
        a.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
