"""Fleet benchmark (issue 16): N simulated robots replaying segments of the shared logs in
real time against one `zenloc serve`, with pose-query probers; how many robots it holds.

    .venv/bin/python benchmarks/bench_fleet.py --robots 10 --seconds 60 --json out.json
    .venv/bin/python benchmarks/bench_fleet.py --sweep [--levels 10 25 50 100] --seconds 60 --json sweep.json
    ... --serve-arg=--workers --serve-arg=thread       (any `zenloc serve` option, passed through)

Processes, so that each one's CPU and memory are measured apart (from /proc):

* the service: `python -m service serve` on a free loopback port, scouting off, with its
  child processes (pipeline workers, a pool, whatever `serve` starts): CPU (utime + stime)
  and RSS of the whole process tree;
* the load generator: one process (``--generators`` for more), one zenoh session, every
  robot of its share on it: one RobotClient each (client/robot.py: the keys, the wire, the
  ScanAck flow control), no thread per robot. One scheduler thread sends each robot's
  odometry and scans at their log times (a heap of due times); a robot whose ``--window``
  scans all wait for their ack is held back (its later messages go out late: it falls
  behind, as a robot blocked in RobotClient.send_scan would);
* this process: starts the others, samples /proc every 0.5 s, and runs the prober: a query
  on zenloc/<robot>/pose of a random robot at ``--probe-hz``, the latency of each reply.

Robot i replays a segment of Intel (i even) or FR079 (i odd), the segments of one log at
evenly spaced offsets (robots see different places), under its own name (zenloc/<robot>/...).
Before the clock starts each robot sends one odometry message (its first pose, 1 s before its
segment) and waits for its pose to answer: its pipeline is up, so start-up (imports, worker
processes) is not counted against the robots; that warm-up time is reported apart.

A robot is **held** when every scan of its segment was sent, acknowledged within 1 s of being
sent (ack arrival in the generator minus the send) and none refused. A robot that falls
behind is not held and does not hang the run: ``--grace`` s after the data ends the
generators stop sending and waiting, the trajectories are fetched (zenloc/<robot>/trajectory,
rows mapped to the log's written stamps as service/replay.py does) and scored on the
ground-truth relations within each robot's segment (evaluation/relations.py).

``--sweep`` runs the levels in turn (a fresh service each) and stops at the first level not
held by every robot; it prints the largest held. A run stops early (``aborted``) when the
machine's available memory falls under ``--min-free-mb``: process workers cost ~150 MB a robot.
"""

from __future__ import annotations

import argparse
import heapq
import json
import os
import queue
import random
import resource
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from datetime import date
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_load import _cpu_seconds, _latency, _segment, _status_kib, _tree  # noqa: E402  (beside this script)

DATA = ROOT.parent / "shared" / "data" / "carmen"
LOGS = {"intel": "intel.clf.bz2", "fr079": "fr079.clf.bz2"}
RELATIONS = {"intel": "intel.relations", "fr079": "fr079.relations"}
HOLD_S = 1.0          # a held robot's every scan is acked within this long of being sent
DEFAULT_LEVELS = (10, 25, 50, 100)
SERVICE_MAX_ROBOTS = 64  # service/server.py DEFAULT_MAX_ROBOTS: above it the benchmark raises the limit


# --------------------------------------------------------------------------- /proc


def _mem_available_mb() -> float:
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) / 1024
    return float("inf")


class CpuMeter:
    """CPU seconds of a set of processes over a window: each pid's last sample is kept, so a
    process that exits mid-window keeps (almost all of) what it used; a pid first seen inside
    the window counts from zero."""

    def __init__(self):
        self.start: dict[int, float] = {}
        self.last: dict[int, float] = {}
        self.open = False

    def sample(self, pids) -> None:
        for pid in pids:
            c = _cpu_seconds(pid)
            if c == 0.0 and pid in self.last:
                continue  # gone: keep its last reading
            if pid not in self.start:
                self.start[pid] = c if not self.open else 0.0
            self.last[pid] = c

    def begin(self, pids) -> None:
        self.start.clear()
        self.last.clear()
        self.sample(pids)
        self.open = True

    def seconds(self) -> float:
        return sum(self.last[p] - self.start[p] for p in self.last)


# --------------------------------------------------------------------------- the load generator (a child process)


class _TimedAcks(list):
    """AckTracker.acks with each ack's arrival time (time.monotonic()) beside it: the tracker
    appends every ack of this robot here, in zenoh's callback thread."""

    def __init__(self):
        super().__init__()
        self.times: list[float] = []

    def append(self, ack) -> None:
        self.times.append(time.monotonic())
        super().append(ack)


def _load_segments(robots: list[dict], seconds: float) -> dict[str, tuple]:
    """robot -> (log name, offset in its log (s), proto messages, scan records)."""
    from formats.carmen import ScanRecord, read_carmen
    from service.replay import _messages  # the log's records as the messages a replay sends

    logs = {name: read_carmen(DATA / LOGS[name]) for name in sorted({r["log"] for r in robots})}
    out = {}
    for r in robots:
        full = logs[r["log"]]
        seg = _segment(full, r["offset"], seconds)
        messages, unusable = _messages(seg.records, "laser")
        bad = {id(u) for u in unusable}
        scans = [rec for rec in seg.records if isinstance(rec, ScanRecord) and id(rec) not in bad]
        t0 = min(rec.stamp for rec in full.records)
        out[r["name"]] = (r["log"], min(rec.stamp for rec in seg.records) - t0, messages, scans)
    return out


class _Robot:
    def __init__(self, name, log, offset, messages, scans, client):
        self.name, self.log, self.offset = name, log, offset
        self.messages, self.scans, self.client = messages, scans, client
        self.idx = 0
        self.sent_at: dict[int, float] = {}  # scan seq -> monotonic send time
        self.lag: list[float] = []           # send time - due time, s
        self.stalled = 0                     # times a due message waited for the ack window
        self.held_back: float | None = None  # when the scan now waiting for the window was due
        self.first_stamp = messages[0].stamp


def _scheduler(robots: list[_Robot], t0: float, send_until: float, window: int, stop: threading.Event) -> float:
    """Send every robot's messages at t0 + (stamp - its first stamp), in one thread; a scan
    waits while ``window`` of its robot's scans wait for their ack. Returns the last send time.
    Each message's lag (sent - due) is kept: the generator's own delay, and a robot's falling
    behind while its window is full."""
    from proto.models import Odometry2D

    heap = [(t0 + r.messages[0].stamp - r.first_stamp, i) for i, r in enumerate(robots) if r.messages]
    heapq.heapify(heap)
    last = t0
    while heap and not stop.is_set():
        due, i = heap[0]
        now = time.monotonic()
        if now >= send_until:
            break
        if due > now:
            time.sleep(min(due - now, 0.05))
            continue
        heapq.heappop(heap)
        r = robots[i]
        msg = r.messages[r.idx]
        if isinstance(msg, Odometry2D):
            r.client.send_odometry(msg)  # max_backlog is unbounded here: never blocks
        else:
            tracker = r.client.tracker
            with tracker.cond:
                full = len(tracker.pending) >= window
            if full:
                r.stalled += 1
                r.held_back = r.held_back if r.held_back is not None else due
                heapq.heappush(heap, (now + 0.002, i))
                continue
            if r.held_back is not None:  # the lag of a held-back scan counts from when it was due
                due, r.held_back = r.held_back, None
            r.sent_at[msg.seq] = time.monotonic()
            r.client.send_scan(msg)  # the window has room: returns at once
        last = time.monotonic()
        r.lag.append(last - due)
        r.idx += 1
        if r.idx < len(r.messages):
            # file order is kept: a line stamped before the one sent last (FR079's scans and
            # odometry interleave so) is due at once, and its lag counts from then
            nxt = t0 + r.messages[r.idx].stamp - r.first_stamp
            heapq.heappush(heap, (max(nxt, due), i))
    return last


def _wait_poses(session, names: list[str], timeout: float) -> None:
    """Until every robot's zenloc/<robot>/pose answers (its warm-up odometry processed)."""
    from client.robot import query_one
    from proto import keys
    from proto.errors import NotReady, ServiceUnavailable, UnknownRobot
    from proto.models import PoseEstimate2D

    deadline = time.monotonic() + timeout
    todo = list(names)
    while todo:
        still = []
        for name in todo:
            try:
                query_one(session, keys.pose(name), PoseEstimate2D, 5.0)
            except (NotReady, UnknownRobot, ServiceUnavailable):
                still.append(name)
        todo = still
        if todo:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{len(todo)} robots' poses not answered within {timeout:g} s: {todo[:5]}")
            time.sleep(0.2)


def _robot_figures(r: _Robot, traj, status, relations: dict) -> dict:
    """One robot's counts, ack latencies, held or not, and relation error."""
    from evaluation.relations import MissingPoseError, relation_error, relations_within
    from proto.models import Odometry2D
    from service.replay import _in_log_order

    tracker = r.client.tracker
    with tracker.cond:
        acks = list(zip(tracker.acks, tracker.acks.times))
        errors = list(tracker.errors)
        pending = len(tracker.pending)
    lat = [t - r.sent_at[a.seq] for a, t in acks if a.seq in r.sent_at]
    refused = sum(not a.accepted for a, _ in acks)
    n_scans = sum(not isinstance(m, Odometry2D) for m in r.messages)
    n_odom = len(r.messages) - n_scans
    sent = r.client.scans_sent
    held = (sent == n_scans and len(acks) == sent and refused == 0 and bool(lat) and max(lat) <= HOLD_S)
    by_kind = {"odom": Counter(), "scan": Counter()}
    for e in errors:
        by_kind["odom" if e.key.endswith("/odom") else "scan"][e.code] += 1
    out = {
        "robot": r.name, "log": r.log, "offset_s": round(r.offset, 1), "held": held,
        "scans_total": n_scans, "scans_sent": sent, "scans_acked": len(acks), "scans_refused": refused,
        "scans_unacked": pending, "odom_total": n_odom + 1, "odom_sent": r.client.odom_sent,  # + the warm-up one
        "scan_errors": dict(by_kind["scan"]), "odom_errors": dict(by_kind["odom"]),
        "scan_latency_ms": _latency(np.asarray(lat) * 1e3),
        "acks_over_1s": int(sum(v > HOLD_S for v in lat)),
        "send_lag_ms": _latency(np.asarray(r.lag) * 1e3), "stalled": r.stalled,
        "scan_latencies_ms": [round(v * 1e3, 3) for v in lat],
    }
    if status is not None:
        out["service"] = {k: getattr(status, k) for k in ("odom_received", "odom_rejected", "odom_coalesced",
                                                           "scans_received", "scans_processed", "scans_rejected",
                                                           "keyframes", "loop_closures_accepted", "queue_depth")}
    if traj is None:
        out["relation"] = {"problem": "no trajectory"}
        return out
    records = _in_log_order(r.scans, traj.stamps)
    if records is None:
        out["relation"] = {"problem": "trajectory stamps not in the segment"}
        return out
    out["trajectory_rows"] = len(records)
    if r.log not in relations or not records:
        return out
    stamps = np.array([rec.stamp_written for rec in records])
    rel = relations_within(relations[r.log], stamps)
    if not len(rel):
        out["relation"] = {"count": 0}
        return out
    try:
        e = relation_error(stamps, np.asarray(traj.poses, float).reshape(-1, 3), rel)
        o = relation_error(stamps, np.array([rec.odom for rec in records]), rel)
    except MissingPoseError as exc:  # a scan a relation needs was refused or not processed
        out["relation"] = {"problem": str(exc)}
        return out
    out["relation"] = {"count": e.count, "trans_mean": e.trans_mean, "rot_mean_deg": e.rot_mean_deg,
                       "odom_trans_mean": o.trans_mean, "trans": e.trans.tolist(), "rot_deg": e.rot_deg.tolist()}
    return out


def generator_main(spec_path: Path) -> None:
    """One load-generator process: its robots on one session; talks to the parent over stdin/stdout."""
    from concurrent.futures import ThreadPoolExecutor

    from client.robot import RobotClient, query_one, query_trajectory
    from evaluation.relations import load_relations
    from proto import keys
    from proto.models import Odometry2D, RobotStatus
    from client.session import ZenohSettings, open_session

    spec = json.loads(spec_path.read_text())
    segments = _load_segments(spec["robots"], spec["seconds"])
    relations = {name: load_relations(DATA / f) for name, f in RELATIONS.items()
                 if any(r["log"] == name for r in spec["robots"])}
    stop = threading.Event()
    go: "queue.Queue[float]" = queue.Queue()

    def read_stdin() -> None:
        for line in sys.stdin:
            word, *rest = line.split()
            if word == "GO":
                go.put(float(rest[0]))
            elif word == "STOP":
                stop.set()
        stop.set()  # the parent is gone

    threading.Thread(target=read_stdin, daemon=True).start()
    robots: list[_Robot] = []
    with open_session(ZenohSettings(mode="client", connect=[spec["endpoint"]])) as session:
        try:
            t_warm = time.monotonic()
            for r in spec["robots"]:
                log, offset, messages, scans = segments[r["name"]]
                client = RobotClient(session, r["name"], "laser", max_in_flight=spec["window"],
                                     max_backlog=1 << 30, timeout=spec["grace"] + spec["seconds"])
                client.tracker.acks = _TimedAcks()  # before any scan: every ack with its arrival time
                robots.append(_Robot(r["name"], log, offset, messages, scans, client))
            robots[0].client.wait_for_service(60.0)
            for r in robots:  # the warm-up: one odometry message 1 s before the segment
                first = next(m for m in r.messages if isinstance(m, Odometry2D))
                r.client.send_odometry(first.model_copy(update={"stamp": r.first_stamp - 1.0}))
            _wait_poses(session, [r.name for r in robots], spec["warmup_timeout"])
            print(f"READY {time.monotonic() - t_warm:.3f}", flush=True)
            while True:
                try:
                    t0 = go.get(timeout=0.5)
                    break
                except queue.Empty:
                    if stop.is_set():
                        return
            cpu0 = resource.getrusage(resource.RUSAGE_SELF)
            end = t0 + spec["seconds"] + spec["grace"]
            _scheduler(robots, t0, end, spec["window"], stop)
            for r in robots:  # the last acks, until the same deadline
                remaining = end - time.monotonic()
                if remaining <= 0 or stop.is_set():
                    break
                try:
                    r.client.wait_acked(remaining)
                except Exception:  # ServiceUnavailable: not all acked in time (counted below)
                    pass
            cpu1 = resource.getrusage(resource.RUSAGE_SELF)
            print("STREAMED", flush=True)

            def fetch(r: _Robot):
                try:
                    traj = query_trajectory(session, r.name, 30.0)
                except Exception as exc:  # noqa: BLE001 (reported, not raised: one robot's)
                    traj, r.fetch_error = None, str(exc)
                try:
                    status = query_one(session, keys.robot_status(r.name), RobotStatus, 10.0)
                except Exception:  # noqa: BLE001
                    status = None
                return traj, status

            with ThreadPoolExecutor(4) as pool:
                fetched = list(pool.map(fetch, robots))
            figures = [_robot_figures(r, traj, status, relations) for r, (traj, status) in zip(robots, fetched)]
            for r, f in zip(robots, figures):
                if getattr(r, "fetch_error", None):
                    f["fetch_error"] = r.fetch_error
            lag = np.concatenate([np.asarray(r.lag) for r in robots]) * 1e3
            out = {"robots": figures, "send_lag_ms": _latency(lag),
                   "cpu_s_self": (cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime),
                   "messages_sent": int(sum(r.idx for r in robots))}
            Path(spec["out"]).write_text(json.dumps(out))
            print("DONE", flush=True)
        finally:
            for r in robots:
                r.client.close()


# --------------------------------------------------------------------------- the prober (this process)


class Prober:
    """zenloc/<robot>/pose of a random robot every 1/hz s (absolute schedule), one thread."""

    def __init__(self, session, names: list[str], hz: float, seed: int = 1):
        self.session, self.names, self.period = session, names, 1.0 / hz
        self.rng = random.Random(seed)
        self.latencies_ms: list[float] = []
        self.errors = 0
        self.timeouts = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="zenloc-fleet-prober", daemon=True)

    def start(self) -> "Prober":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def _run(self) -> None:
        import zenoh

        from proto import keys

        nxt = time.monotonic()
        while not self._stop.is_set():
            nxt += self.period
            delay = nxt - time.monotonic()
            if delay > 0:
                if self._stop.wait(delay):
                    break
            else:
                nxt = time.monotonic()  # behind: no catching up in a burst
            key = keys.pose(self.rng.choice(self.names))
            t = time.perf_counter()
            ok = err = False
            try:
                for reply in self.session.get(key, timeout=2.0):
                    if reply.ok is not None and not ok:
                        self.latencies_ms.append((time.perf_counter() - t) * 1e3)
                        ok = True
                    elif reply.ok is None:
                        err = True
            except zenoh.ZError:
                pass
            if not ok:
                if err:
                    self.errors += 1
                else:
                    self.timeouts += 1


# --------------------------------------------------------------------------- the run


def assignments(n: int, seconds: float) -> list[dict]:
    """Robot i: Intel when i is even, FR079 when odd; each log's robots at evenly spaced offsets."""
    durations = {"intel": 2691.0, "fr079": 1061.0}  # the logs' lengths (shared/data README)
    order = ["intel" if i % 2 == 0 else "fr079" for i in range(n)]
    count = Counter(order)
    seen: Counter = Counter()
    out = []
    for i, log in enumerate(order):
        span = max(durations[log] - seconds - 5.0, 0.0)
        out.append({"name": f"f{i + 1:03d}-{log}", "log": log, "offset": span * seen[log] / count[log]})
        seen[log] += 1
    return out


class _Lines:
    """A child's stdout lines, read by a thread (a pipe left unread could stall the child)."""

    def __init__(self, proc: subprocess.Popen):
        self.q: "queue.Queue[str | None]" = queue.Queue()
        threading.Thread(target=self._read, args=(proc,), daemon=True).start()

    def _read(self, proc) -> None:
        for line in proc.stdout:
            self.q.put(line.strip())
        self.q.put(None)

    def expect(self, word: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self.q.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise TimeoutError(f"no {word} within {timeout:g} s") from None
            if line is None:
                raise RuntimeError(f"the process ended before {word}")
            if line.split()[0:1] == [word]:
                return line


def _git_commit(root: Path = ROOT) -> str:
    """The checkout's commit, "-dirty" when it has changes not committed."""
    try:
        return subprocess.run(["git", "describe", "--always", "--dirty"], cwd=root, capture_output=True, text=True,
                              timeout=10).stdout.strip()
    except Exception:  # noqa: BLE001
        return ""


def _wait_listening(service: subprocess.Popen, port: int, timeout: float, log: Path) -> None:
    """Until the service accepts TCP connections on ``port`` (a zenoh client session refuses
    to open before that)."""
    deadline = time.monotonic() + timeout
    while True:
        if service.poll() is not None:
            raise RuntimeError(f"the service exited ({service.returncode}) before listening:\n{_tail(log)}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1.0):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"the service did not listen on {port} within {timeout:g} s") from None
            time.sleep(0.2)


def _tail(path: Path, n: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


def run(robots: int, seconds: float, *, serve_args: tuple[str, ...] = (), generators: int = 1,
        probe_hz: float = 50.0, window: int = 8, grace: float = 10.0, min_free_mb: float = 2000.0,
        serve_root: Path = ROOT, keep_dir: Path | None = None, say=print) -> dict:
    """One level: a fresh service, ``robots`` robots for ``seconds`` s. The figures as a dict.
    ``serve_root``: the checkout whose service runs (its cwd and PYTHONPATH); the robots are
    this checkout's."""
    from client.robot import wait_for_service
    from client.session import ZenohSettings, free_port, open_session

    tmp_ctx = tempfile.TemporaryDirectory(prefix="bench-fleet-")
    tmp = Path(keep_dir) if keep_dir else Path(tmp_ctx.name)
    tmp.mkdir(parents=True, exist_ok=True)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cmd = [sys.executable, "-m", "service", "serve", "--listen", endpoint, "--no-scouting",
           "--log-level", "WARNING", "--status-every", "3600"]
    if robots + 2 > SERVICE_MAX_ROBOTS and "--config" not in serve_args:
        conf = tmp / "serve-config.json"
        conf.write_text(json.dumps({"max_robots": robots + 8}))
        cmd += ["--config", str(conf)]
    cmd += list(serve_args)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    serve_env = dict(env, PYTHONPATH=str(Path(serve_root).resolve()))
    plan = assignments(robots, seconds)
    shares = [plan[g::generators] for g in range(generators)]
    shares = [s for s in shares if s]
    service_log = tmp / "service.log"
    gens: list[subprocess.Popen] = []
    lines: list[_Lines] = []
    prober = None
    aborted = None
    service = None
    res: dict = {}
    t_setup = time.monotonic()
    try:
        with open(service_log, "w") as slog:
            service = subprocess.Popen(cmd, cwd=serve_root, env=serve_env, stdin=subprocess.DEVNULL, stdout=slog,
                                       stderr=subprocess.STDOUT)
        _wait_listening(service, port, 120.0, service_log)
        with open_session(ZenohSettings(mode="client", connect=[endpoint])) as session:
            wait_for_service(session, 120.0)
            service_up_s = time.monotonic() - t_setup
            outs = []
            for g, share in enumerate(shares):
                spec = {"robots": share, "seconds": seconds, "endpoint": endpoint, "window": window,
                        "grace": grace, "warmup_timeout": 60.0 + 3.0 * robots, "out": str(tmp / f"gen{g}.json")}
                (tmp / f"gen{g}-spec.json").write_text(json.dumps(spec))
                outs.append(Path(spec["out"]))
                with open(tmp / f"gen{g}.log", "w") as glog:
                    gens.append(subprocess.Popen([sys.executable, __file__, "--generator", str(tmp / f"gen{g}-spec.json")],
                                                 cwd=ROOT, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                                 stderr=glog, text=True))
                lines.append(_Lines(gens[-1]))
            warm = []
            for ln in lines:  # the warm-up starts every robot's pipeline: watch the memory meanwhile
                deadline = time.monotonic() + 120.0 + 3.0 * robots
                while True:
                    try:
                        warm.append(float(ln.expect("READY", 1.0).split()[1]))
                        break
                    except TimeoutError:
                        if _mem_available_mb() < min_free_mb:
                            raise MemoryError(f"{_mem_available_mb():.0f} MB available during the warm-up "
                                              f"(< --min-free-mb {min_free_mb:g}); {robots} robots not started")
                        if time.monotonic() > deadline:
                            raise
            say(f"{robots} robots ready (service up in {service_up_s:.1f} s, warm-up {max(warm):.1f} s); "
                f"replaying {seconds:g} s each in real time")
            svc_cpu, gen_cpu = CpuMeter(), CpuMeter()
            own0 = resource.getrusage(resource.RUSAGE_SELF)
            svc_cpu.begin(_tree(service.pid))
            gen_cpu.begin([p.pid for p in gens])
            load0 = os.getloadavg()
            free0 = _mem_available_mb()
            t0 = time.monotonic() + 0.3
            for p in gens:
                p.stdin.write(f"GO {t0!r}\n")
                p.stdin.flush()
            time.sleep(max(0.0, t0 - time.monotonic()))
            prober = Prober(session, [r["name"] for r in plan], probe_hz).start()
            rss_peak = 0
            free_min = free0
            streamed = [False] * len(gens)
            hard_end = t0 + seconds + grace + 60.0
            while not all(streamed):
                for i, ln in enumerate(lines):
                    while not streamed[i]:
                        try:
                            line = ln.q.get_nowait()
                        except queue.Empty:
                            break
                        if line is None:
                            raise RuntimeError(f"generator {i} ended during the run (see {tmp / f'gen{i}.log'}):\n"
                                               + _tail(tmp / f"gen{i}.log"))
                        streamed[i] = line == "STREAMED"
                tree = _tree(service.pid)
                svc_cpu.sample(tree)
                gen_cpu.sample([p.pid for p in gens])
                rss_peak = max(rss_peak, sum(_status_kib(pid, "VmRSS") for pid in tree))
                free_min = min(free_min, _mem_available_mb())
                if service.poll() is not None:
                    aborted = aborted or f"the service exited ({service.returncode}) during the run"
                if free_min < min_free_mb and aborted is None:
                    aborted = f"memory: {free_min:.0f} MB available (< --min-free-mb {min_free_mb:g})"
                if aborted or time.monotonic() > hard_end:
                    aborted = aborted or "generators did not finish in time"
                    for p in gens:
                        if p.poll() is None:
                            p.stdin.write("STOP\n")
                            p.stdin.flush()
                    break
                time.sleep(0.5)
            wall = max(time.monotonic() - t0, 1e-3)
            prober.stop()
            tree = _tree(service.pid)
            svc_cpu.sample(tree)
            gen_cpu.sample([p.pid for p in gens])
            own1 = resource.getrusage(resource.RUSAGE_SELF)
            hwm = sum(_status_kib(pid, "VmHWM") for pid in tree)
            load1 = os.getloadavg()
            parts = []
            for i, (ln, out) in enumerate(zip(lines, outs)):
                try:
                    ln.expect("DONE", 120.0 + robots)
                    parts.append(json.loads(out.read_text()))
                except (TimeoutError, RuntimeError, OSError) as exc:
                    say(f"generator {i}: no figures ({exc})")
                    parts.append(None)
            probe = prober
        res = _summary(plan, parts, probe, seconds=seconds, wall=wall, svc_cpu=svc_cpu.seconds(),
                       gen_cpu_proc=gen_cpu.seconds(), own_cpu=(own1.ru_utime + own1.ru_stime) - (own0.ru_utime + own0.ru_stime),
                       rss_peak_kib=rss_peak, hwm_kib=hwm, processes=len(tree), warmup=max(warm),
                       service_up=service_up_s)
        res.update({"aborted": aborted, "serve_cmd": " ".join(cmd[1:]), "generators": len(gens), "window": window,
                    "probe_hz": probe_hz, "grace_s": grace, "loadavg_before": load0, "loadavg_after": load1,
                    "mem_available_mb_before": round(free0), "mem_available_mb_min": round(free_min),
                    "cores": os.cpu_count(), "date": date.today().isoformat(), "commit": _git_commit(),
                    "serve_root": str(Path(serve_root).resolve()), "serve_commit": _git_commit(Path(serve_root))})
        return res
    finally:
        if prober is not None:
            prober.stop()
        for p in gens:
            try:
                p.stdin.close()
            except OSError:
                pass
        for p in gens:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)
        if service is not None:
            survivors = _tree(service.pid)
            if service.poll() is None:
                service.send_signal(signal.SIGTERM)
            try:
                service.wait(60)
            except subprocess.TimeoutExpired:
                service.kill()
                service.wait(10)
            for pid in survivors[1:]:  # its workers, should one outlive it
                try:
                    os.kill(pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
            if service.returncode not in (0, -signal.SIGTERM) and res:
                res["service_exit"] = service.returncode
                res["service_log_tail"] = _tail(service_log)
        tmp_ctx.cleanup()


def _summary(plan, parts, probe, *, seconds, wall, svc_cpu, gen_cpu_proc, own_cpu, rss_peak_kib, hwm_kib, processes,
             warmup, service_up) -> dict:
    per_robot = [f for part in parts if part for f in part["robots"]]
    missing = len(plan) - len(per_robot)
    lat = np.concatenate([np.asarray(f.pop("scan_latencies_ms"), float) for f in per_robot]) if per_robot else []
    pose = np.asarray(probe.latencies_ms, float)
    rel: dict = {}
    for log in LOGS:
        rows = [f["relation"] for f in per_robot if f["log"] == log and "trans" in f.get("relation", {})]
        trans = np.concatenate([r.pop("trans") for r in rows]) if rows else np.zeros(0)
        rot = np.concatenate([r.pop("rot_deg") for r in rows]) if rows else np.zeros(0)
        probs = sum("problem" in f.get("relation", {}) for f in per_robot if f["log"] == log)
        if len(trans):
            rel[log] = {"robots": len(rows), "relations": int(len(trans)), "trans_mean": float(trans.mean()),
                        "trans_std": float(trans.std()), "rot_mean_deg": float(rot.mean()),
                        "rot_std_deg": float(rot.std()), "robots_not_scored": probs}
        elif any(f["log"] == log for f in per_robot):
            rel[log] = {"robots": 0, "relations": 0, "robots_not_scored": probs}
    total = lambda k: int(sum(f[k] for f in per_robot))  # noqa: E731
    gl = [part["send_lag_ms"] for part in parts if part]
    return {
        "robots": len(plan), "seconds": seconds, "robots_held": int(sum(f["held"] for f in per_robot)),
        "robots_missing": missing,
        "pose_p50_ms": float(np.percentile(pose, 50)) if len(pose) else None,
        "pose_p99_ms": float(np.percentile(pose, 99)) if len(pose) else None,
        "pose_max_ms": float(pose.max()) if len(pose) else None,
        "pose_queries": int(len(pose)), "pose_errors": probe.errors, "pose_timeouts": probe.timeouts,
        "service_rss_mb": round(rss_peak_kib / 1024, 1), "service_rss_hwm_sum_mb": round(hwm_kib / 1024, 1),
        "service_processes": processes,
        "service_cpu_cores": svc_cpu / wall,
        # the generators' own getrusage from GO to STREAMED (every thread: the scheduler, zenoh's);
        # _proc: the same from /proc, sampled every 0.5 s (may take in up to 0.5 s of the fetches after)
        "generator_cpu_cores": sum(part["cpu_s_self"] for part in parts if part) / wall,
        "generator_cpu_cores_proc": gen_cpu_proc / wall,
        "parent_cpu_cores": own_cpu / wall,  # this process: the prober, /proc sampling, reading the children
        "wall_s": wall, "warmup_s": warmup, "service_up_s": service_up,
        "scans_total": total("scans_total"), "scans_sent": total("scans_sent"), "scans_acked": total("scans_acked"),
        "scans_refused": total("scans_refused"), "scans_unacked": total("scans_unacked"),
        "odom_sent": total("odom_sent"),
        "scan_latency_p50_ms": float(np.percentile(lat, 50)) if len(lat) else None,
        "scan_latency_p99_ms": float(np.percentile(lat, 99)) if len(lat) else None,
        "scan_latency_max_ms": float(np.max(lat)) if len(lat) else None,
        "generator_send_lag_ms": gl[0] if len(gl) == 1 else gl,
        "relation_error": rel, "per_robot": per_robot,
    }


def print_summary(res: dict) -> None:
    n, held = res["robots"], res["robots_held"]
    where = res["commit"] if res["serve_commit"] == res["commit"] else f"service {res['serve_root']} at {res['serve_commit']}"
    print(f"\n{n} robots x {res['seconds']:g} s in real time ({res['date']}, {where}; load average "
          f"{res['loadavg_before'][0]:.1f} before, {res['loadavg_after'][0]:.1f} after): "
          f"{held} of {n} held (every scan acked within {HOLD_S:g} s, none refused)"
          + (f"; ABORTED: {res['aborted']}" if res.get("aborted") else ""))
    print(f"  scans {res['scans_sent']} sent of {res['scans_total']}, {res['scans_acked']} acked, "
          f"{res['scans_refused']} refused, {res['scans_unacked']} unacked; ack latency p50 "
          f"{_ms(res['scan_latency_p50_ms'])} / p99 {_ms(res['scan_latency_p99_ms'])} / max "
          f"{_ms(res['scan_latency_max_ms'])} ms")
    print(f"  pose queries: p50 {_ms(res['pose_p50_ms'])} / p99 {_ms(res['pose_p99_ms'])} / max "
          f"{_ms(res['pose_max_ms'])} ms ({res['pose_queries']} answered, {res['pose_errors']} errors, "
          f"{res['pose_timeouts']} timeouts, {res['probe_hz']:g} Hz)")
    print(f"  service ({res['service_processes']} processes): {res['service_cpu_cores']:.2f} cores, peak RSS "
          f"{res['service_rss_mb']:.0f} MB (sum of the processes' own peaks {res['service_rss_hwm_sum_mb']:.0f} MB); "
          f"generator {res['generator_cpu_cores']:.2f} cores ({res['generators']} process), prober "
          f"(this process) {res['parent_cpu_cores']:.2f}; warm-up {res['warmup_s']:.1f} s, wall {res['wall_s']:.1f} s")
    lag = res["generator_send_lag_ms"]
    for g in (lag if isinstance(lag, list) else [lag]):
        if g.get("count"):
            print(f"  generator send lag (sent - due): p50 {g['p50']:.2f} / p99 {g['p99']:.2f} / max {g['max']:.1f} ms")
    for log, e in res["relation_error"].items():
        if e.get("relations"):
            print(f"  {log}: relation error {e['trans_mean']:.4f} m, {e['rot_mean_deg']:.3f} deg "
                  f"({e['relations']} relations over {e['robots']} robots' segments)")
        else:
            print(f"  {log}: no relation within its robots' segments ({e.get('robots_not_scored', 0)} robots not scored)")
    not_held = [f for f in res["per_robot"] if not f["held"]]
    for f in not_held[:10]:
        lat = f["scan_latency_ms"]
        print(f"  not held: {f['robot']} sent {f['scans_sent']}/{f['scans_total']}, acked {f['scans_acked']}, "
              f"refused {f['scans_refused']}, {f['acks_over_1s']} acks over {HOLD_S:g} s"
              + (f", ack p99 {lat['p99']:.0f} ms" if lat.get("count") else "")
              + (f", errors {f['scan_errors']}" if f["scan_errors"] else ""))
    if len(not_held) > 10:
        print(f"  ... {len(not_held) - 10} more not held")


def _ms(v) -> str:
    return "n/a" if v is None else f"{v:.2f}"


def main() -> None:
    if len(sys.argv) > 2 and sys.argv[1] == "--generator":
        generator_main(Path(sys.argv[2]))
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=60.0, help="data seconds each robot replays")
    ap.add_argument("--sweep", action="store_true", help="try --levels in turn; print the largest held")
    ap.add_argument("--levels", type=int, nargs="+", default=list(DEFAULT_LEVELS))
    ap.add_argument("--serve-arg", action="append", default=[], metavar="ARG",
                    help="an argument for `zenloc serve` (repeatable; --serve-arg=--workers --serve-arg=thread)")
    ap.add_argument("--serve-root", type=Path, default=ROOT, help="run the service of this checkout (default: "
                    "this one); the robots are always this checkout's")
    ap.add_argument("--generators", type=int, default=1, help="load-generator processes (robots shared out)")
    ap.add_argument("--probe-hz", type=float, default=50.0, help="pose queries per second, all robots together")
    ap.add_argument("--window", type=int, default=8, help="scans a robot may have waiting for their ack")
    ap.add_argument("--grace", type=float, default=10.0, help="seconds after the data for the last sends and acks")
    ap.add_argument("--min-free-mb", type=float, default=2000.0, help="abort a run below this available memory")
    ap.add_argument("--json", type=Path, help="write every figure as JSON")
    args = ap.parse_args()
    kw = dict(serve_args=tuple(args.serve_arg), generators=args.generators, probe_hz=args.probe_hz,
              window=args.window, grace=args.grace, min_free_mb=args.min_free_mb, serve_root=args.serve_root)
    say = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731
    if not args.sweep:
        try:
            res = run(args.robots, args.seconds, say=say, **kw)
        except MemoryError as exc:
            sys.exit(f"bench_fleet: stopped: {exc}")
        if args.json:
            args.json.write_text(json.dumps(res, indent=1))
        print_summary(res)
        return
    runs, largest = [], 0
    for n in args.levels:
        try:
            res = run(n, args.seconds, say=say, **kw)
        except MemoryError as exc:
            print(f"\n{n} robots: stopped: {exc}")
            runs.append({"robots": n, "aborted": str(exc)})
            break
        runs.append(res)
        print_summary(res)
        if args.json:
            args.json.write_text(json.dumps({"levels": args.levels, "largest_held": largest, "runs": runs}, indent=1))
        if res["robots_held"] < n or res.get("aborted"):
            break
        largest = n
    if args.json:
        args.json.write_text(json.dumps({"levels": args.levels, "largest_held": largest, "runs": runs}, indent=1))
    print(f"\nlargest N held (every robot): {largest or 'none'} of levels {args.levels}")


if __name__ == "__main__":
    main()
