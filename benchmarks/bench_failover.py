"""Failover across hosts: H `zenloc serve --fleet` hosts on one PostgreSQL store behind a zenoh
router, R robots replaying a log at once; K times a host is killed with SIGKILL, its robots must
resume on the survivors from the store, and it is restarted (same host id: it takes its share
back from the others, who flush and release).

    .venv/bin/python benchmarks/bench_failover.py --hosts 3 --robots 12 --kills 6 --json out.json
        [--log intel] [--seconds 90] [--workers process|thread] [--spares N] [--store postgresql://...]

Without --store a throwaway PostgreSQL cluster is started (tests/pg.py) and removed after.
The same fleet is run twice, uninterrupted and with the kills (a fresh database each). JSON:

    kills               hosts killed (SIGKILL)
    acked_lost          acked scans (every ack a robot received) missing from the final store
    max_writers_per_robot   from the fence audit table (every scan row the database let through,
                        with its writer and epoch): the most writers whose spans of writes to one
                        robot overlap in time (1: never two at once)
    resume_p99_s        per robot of a killed host: SIGKILL -> a survivor answers the robot's
                        status, restored (p50, max too)
    robot_resume_p99_s  the same to the robot's next accepted ack (includes its ack timeout)
    handback_p99_s      a restarted host: start -> each robot of its share answered by it, restored
    accuracy_ratio      mean relation error over the robots, killed run / uninterrupted run
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from client.robot import query_one  # noqa: E402
from client.session import ZenohSettings, free_port, open_session  # noqa: E402
from evaluation.relations import load_relations, relation_error  # noqa: E402
from formats.carmen import read_carmen  # noqa: E402
from proto import keys, wire  # noqa: E402
from proto.errors import ServiceUnavailable, UnknownRobot, ZenlocError  # noqa: E402
from proto.models import RobotStatus, ScanAck  # noqa: E402
from service.fleet import HOSTS_PREFIX, owner_of  # noqa: E402
from service.replay import replay_carmen  # noqa: E402
from service.store import open_store  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "carmen"
ZENLOC = [sys.executable, "-m", "service"]
ACK_TIMEOUT = 2.0


class Proc:
    def __init__(self, args: list[str], log: Path):
        self.args, self.log_path = args, log
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(ZENLOC + self.args, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()

    def stop(self, timeout: float = 30) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.kill()


def _live_hosts(session) -> set[str]:
    return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in session.liveliness().get(f"{HOSTS_PREFIX}/*", timeout=2.0)
            if r.ok is not None}


def _status(session, robot: str, timeout: float = 1.0):
    try:
        return query_one(session, keys.robot_status(robot), RobotStatus, timeout=timeout)
    except (ServiceUnavailable, UnknownRobot):
        return None


def _wait(pred, timeout: float, period: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(period)
    return False


def _until_served(session, robots: list[str], by, t0: float, timeout: float) -> dict[str, float]:
    """Seconds from ``t0`` until each robot's status is answered, restored, by a host ``by`` accepts
    (one polling thread per robot, so a silent key does not delay the others)."""
    out: dict[str, float] = {}

    def poll(n: str) -> None:
        while time.monotonic() - t0 < timeout:
            st = _status(session, n, 0.3)
            if st is not None and by(st) and not st.restoring:
                out[n] = time.monotonic() - t0
                return
            time.sleep(0.02)

    threads = [threading.Thread(target=poll, args=(n,), daemon=True) for n in robots]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


def _overlap(audit) -> int:
    """The most writers of one robot whose spans of writes overlap in time."""
    spans: dict[str, dict[tuple, list[float]]] = {}
    for robot, epoch, holder, _, at in audit:
        s = spans.setdefault(robot, {}).setdefault((holder, epoch), [at, at])
        s[1] = at
    worst = 0
    for per in spans.values():
        events = sorted([(a, 1) for a, _ in per.values()] + [(b, -1) for _, b in per.values()],
                        key=lambda e: (e[0], -e[1]))
        n = 0
        for _, d in events:
            n += d
            worst = max(worst, n)
    return worst


def run_fleet(url: str, hosts: int, robots: int, kills: int, data, rel, workdir: Path, workers: str,
              say=print, prefix: str = "robot", spares: int = 1) -> dict:
    from service.store_pg import fence_audit  # noqa: PLC0415

    port = free_port()
    workdir.mkdir(parents=True, exist_ok=True)
    router = Proc(["router", "--listen", f"tcp/127.0.0.1:{port}", "--log-level", "WARNING"], workdir / "router.log")
    ids = [f"h{i + 1}" for i in range(hosts)]
    host = {h: Proc(["serve", "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}", "--no-scouting",
                     "--store", url, "--fleet", "--host-id", h, "--lease", "1", "--workers", workers,
                     "--spares", str(spares),
                     "--log-level", "WARNING", "--status-every", "3600"], workdir / f"{h}.log") for h in ids}
    names = [f"{prefix}{i:02d}" for i in range(robots)]
    client = ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{port}"])
    acked: dict[str, dict[int, float]] = {n: {} for n in names}
    ack_at: dict[str, list[float]] = {n: [] for n in names}
    lock = threading.Lock()
    results: dict[str, object] = {}
    scans = len(data.scans)
    row: dict = {"hosts": hosts, "robots": robots, "kills": 0, "scans_per_robot": scans}
    router.start()
    import socket  # noqa: PLC0415

    if not _wait(lambda: socket.socket().connect_ex(("127.0.0.1", port)) == 0, 30, 0.1):
        raise RuntimeError("the router did not start (see router.log)")
    for h in ids:
        host[h].start()
    try:
        with open_session(client) as mon:
            if not _wait(lambda: _live_hosts(mon) == set(ids), 60, 0.2):
                raise RuntimeError(f"the hosts did not come up: {_live_hosts(mon)}")

            def replay(name: str) -> None:
                def on_ack(sample) -> None:
                    a = wire.decode(sample.payload.to_bytes(), expected=ScanAck)
                    if a.accepted:
                        with lock:
                            acked[name][a.seq] = a.stamp
                            ack_at[name].append(time.monotonic())

                failures = 0
                while failures < 5:
                    try:
                        with open_session(client) as s, s.declare_subscriber(keys.ack(name), on_ack):
                            results[name] = replay_carmen(s, name, data, resume=True, timeout=ACK_TIMEOUT,
                                                          connect_timeout=30.0)
                            return
                    except ServiceUnavailable:
                        time.sleep(0.2)
                    except ZenlocError as exc:  # anything else: recorded, tried again, given up after 5
                        failures += 1
                        say(f"{name}: {type(exc).__name__}: {exc}")
                        with lock:
                            row.setdefault("robot_errors", []).append(f"{name}: {exc}"[:300])
                        time.sleep(0.5)

            t0 = time.monotonic()
            threads = [threading.Thread(target=replay, args=(n,), daemon=True) for n in names]
            for t in threads:
                t.start()
            resume, robot_resume, handback = [], [], []
            for k in range(kills):
                target = (k + 1) / (kills + 1) * robots * scans
                while sum(len(a) for a in acked.values()) < target and any(t.is_alive() for t in threads):
                    time.sleep(0.1)
                victim = ids[k % hosts]
                live = [h for h in ids]
                mine = [n for n in names if owner_of(n, live) == victim and n not in results]
                host[victim].kill()
                t_kill = time.monotonic()
                row["kills"] += 1
                survivors = [h for h in ids if h != victim]
                got = _until_served(mon, mine, lambda st: st.host in survivors, t_kill, 60)
                resume += list(got.values())
                for n in mine:  # the robot's own view: its next accepted ack after the kill
                    if _wait(lambda: any(t > t_kill for t in ack_at[n]) or n in results, 60):
                        later = [t for t in ack_at[n] if t > t_kill]
                        if later:
                            robot_resume.append(later[0] - t_kill)
                say(f"kill {k + 1}: {victim} ({len(mine)} robots): resumed {len(got)} "
                    f"in {max(got.values(), default=0):.2f} s max")
                row["unresumed"] = row.get("unresumed", 0) + len(mine) - len(got)
                t_start = time.monotonic()  # the host comes back and takes its share back
                host[victim].start()
                back = [n for n in names if owner_of(n, ids) == victim and n not in results]
                got = _until_served(mon, back, lambda st: st.host == victim, t_start, 90)
                handback += list(got.values())
                pending = set(back) - set(got)
                row.setdefault("not_handed_back", 0)
                row["not_handed_back"] += len(pending)
            for t in threads:
                t.join(1800)
            row["wall_s"] = time.monotonic() - t0
    finally:
        for h in ids:
            host[h].stop()
        router.stop()
    lost = 0
    errors = []
    for n in names:
        with open_store(url, n, holder="bench") as st:
            held = {round(s.stamp, 6) for s in st.load().scans}
        lost += sum(round(s, 6) not in held for s in acked[n].values())
        r = results.get(n)
        if r is not None:
            e = relation_error(r.stamps, r.poses, rel[_inside(rel, r.stamps)])
            errors.append(float(e.trans.mean()))
    audit = [a for a in fence_audit(url) if a[2] != "bench"]
    row.update(acked=sum(len(a) for a in acked.values()), acked_lost=lost, completed=len(results),
               max_writers_per_robot=_overlap(audit), audit_rows=len(audit),
               writers_per_robot_max=max((len({a[2] for a in audit if a[0] == n}) for n in names), default=0),
               trans_m=float(np.mean(errors)) if errors else None)
    for label, xs in (("resume", resume), ("robot_resume", robot_resume), ("handback", handback)):
        if xs:
            row[f"{label}_p50_s"] = float(np.percentile(xs, 50))
            row[f"{label}_p99_s"] = float(np.percentile(xs, 99))
            row[f"{label}_max_s"] = float(max(xs))
            row[f"{label}_n"] = len(xs)
    return row


def _inside(rel: np.ndarray, stamps: np.ndarray) -> np.ndarray:
    s = np.round(stamps, 6)
    return np.isin(np.round(rel[:, 0], 6), s) & np.isin(np.round(rel[:, 1], 6), s)


def run(hosts: int = 3, robots: int = 12, kills: int = 6, log: str = "intel", seconds: float = 90.0,
        workers: str = "process", store: str | None = None, workdir: Path | None = None, quiet: bool = False,
        baseline: bool = True, cluster=None, spares: int | None = None) -> dict:
    """``baseline=False``: the killed run only (no accuracy_ratio); ``cluster``: a ThrowawayPostgres
    to use (tests/pg.py), kept running."""
    def say(msg: str) -> None:
        if not quiet:
            print(msg, flush=True)

    data = read_carmen(DATA / f"{log}.clf.bz2", max_seconds=seconds)
    rel = load_relations(DATA / f"{log}.relations")
    workdir = Path(workdir or tempfile.mkdtemp(prefix="zenloc-failover-"))
    own = store is None and cluster is None
    if own:
        sys.path.insert(0, str(ROOT))
        from tests.pg import ThrowawayPostgres, pg_bin  # noqa: PLC0415

        cluster = ThrowawayPostgres(pg_bin())
    # a host taking its share back (or over) wants a warm pipeline process per robot it gets
    spares = -(-robots // hosts) if spares is None else spares
    out: dict = {"log": log, "seconds": seconds, "workers": workers, "spares": spares}
    try:
        for label, k in (("uninterrupted", 0), ("killed", kills)) if baseline else (("killed", kills),):
            url = cluster.database() if cluster is not None else store
            out[label] = run_fleet(url, hosts, robots, k, data, rel, workdir / label, workers, say, f"{label[0]}robot",
                                   spares)
            say(f"{label}: {json.dumps(out[label])}")
    finally:
        if own:
            cluster.stop()
    k = out["killed"]
    u = out.get("uninterrupted", {"acked_lost": 0, "max_writers_per_robot": 0, "trans_m": None})
    out.update(kills=k["kills"], acked_lost=k["acked_lost"] + u["acked_lost"],
               max_writers_per_robot=max(k["max_writers_per_robot"], u["max_writers_per_robot"]),
               resume_p99_s=k.get("resume_p99_s"),
               accuracy_ratio=(k["trans_m"] / u["trans_m"]) if k["trans_m"] and u["trans_m"] else None)
    say(json.dumps({x: out[x] for x in ("kills", "acked_lost", "max_writers_per_robot", "resume_p99_s",
                                        "accuracy_ratio")}))
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--hosts", type=int, default=3)
    ap.add_argument("--robots", type=int, default=12)
    ap.add_argument("--kills", type=int, default=6)
    ap.add_argument("--log", default="intel")
    ap.add_argument("--seconds", type=float, default=90.0)
    ap.add_argument("--workers", choices=("process", "thread"), default="process")
    ap.add_argument("--store", help="postgresql://... (default: a throwaway cluster)")
    ap.add_argument("--spares", type=int, help="idle pipeline processes per host (default: robots / hosts)")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    res = run(a.hosts, a.robots, a.kills, a.log, a.seconds, a.workers, a.store, spares=a.spares)
    if a.json:
        a.json.write_text(json.dumps(res, indent=2))
    ok = (res["acked_lost"] == 0 and res["max_writers_per_robot"] <= 1 and res["kills"] == a.kills
          and (a.kills == 0 or (res["resume_p99_s"] is not None and res["resume_p99_s"] <= 5.0))
          and res["accuracy_ratio"] is not None and res["accuracy_ratio"] <= 1.05)
    sys.exit(0 if ok else 1)
