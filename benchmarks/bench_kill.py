"""Kill test: kill -9 the service during a replay, restart it on the same --data-dir, resume.

    .venv/bin/python benchmarks/bench_kill.py [--log intel] [--kills 20] [--seconds N] [--seed 0]
                                              [--store postgresql://...]

A `zenloc serve --data-dir DIR` subprocess is killed with SIGKILL at ``--kills`` random
moments (random scans of the log: the kill lands as soon as the service has processed
that scan, in the middle of whatever it is doing then) and restarted. The robot
side replays with resume: after each restart it asks the robot's status for its last
stored scan and sends what comes after. Every ack received is recorded on a separate
subscriber. Two checks that nothing acknowledged was lost:

* after each kill, BEFORE anything is resent: the replay's session is closed (it noticed
  the service gone) before the service is restarted, and is held back until the restarted
  service has restored the robot; its restored last scan stamp must be >= the newest
  stamp acknowledged before the kill (``restored_behind`` counts the kills where it is not);
* at the end, each acknowledged scan must be in the final store (``acked_lost``), the store
  must hold a chain factor into every keyframe, and the relation error is compared with an
  uninterrupted run of the same service.

``--store postgresql://...``: the service keeps the robot in that database (each run's robot
gets its own name there) instead of a --data-dir.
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

from proto import keys, wire  # noqa: E402
from proto.models import RobotStatus, ScanAck  # noqa: E402
from formats.carmen import read_carmen  # noqa: E402
from proto.errors import ServiceUnavailable, UnknownRobot  # noqa: E402
from evaluation.relations import load_relations, relation_error  # noqa: E402
from client.robot import query_one  # noqa: E402
from service.replay import replay_carmen
from client.session import ZenohSettings, free_port, open_session  # noqa: E402
from service.store import open_store, read_map, robot_store_path  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "carmen"
ZENLOC = [sys.executable, "-m", "service"]


class Service:
    """`zenloc serve` as a subprocess that can be killed and restarted on the same port and dir."""

    def __init__(self, port: int, data_dir: Path, store: str | None = None):
        self.port, self.data_dir = port, data_dir
        self.store = store or str(data_dir)
        self.proc: subprocess.Popen | None = None
        self.log = open(data_dir / "service.log", "ab")

    def start(self) -> None:
        self.proc = subprocess.Popen(
            ZENLOC + ["serve", "--listen", f"tcp/127.0.0.1:{self.port}", "--no-scouting",
                      "--store", self.store, "--log-level", "WARNING", "--status-every", "3600"],
            cwd=ROOT, stdout=self.log, stderr=subprocess.STDOUT)

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.kill()
        self.log.close()


class Gate:
    """Holds the replay back after an interruption until the killer has checked the restore."""

    def __init__(self):
        self.resend = threading.Event()   # set: the replay may (re)connect and resend
        self.resend.set()
        self.down = threading.Event()     # set by the replay once its session is closed

    def close(self) -> None:
        self.down.clear()
        self.resend.clear()


def _replay_until_done(settings, robot, data, on_ack, stop_after: float, gate: Gate | None = None) -> tuple:
    """replay_carmen(resume=True) again after every interruption, until it completes; each
    attempt on a new session, as a robot reconnecting would (a zenoh session that lived
    through many peer restarts was seen to stop matching its publishers)."""
    gate = gate or Gate()
    restarts = 0
    deadline = time.monotonic() + stop_after
    while True:
        try:
            with open_session(settings) as session, session.declare_subscriber(keys.ack(robot), on_ack):
                return replay_carmen(session, robot, data, resume=True, timeout=4.0, connect_timeout=30.0), restarts
        except ServiceUnavailable:
            restarts += 1
            gate.down.set()   # the session is closed: nothing more of this attempt reaches a service
            if time.monotonic() > deadline:
                raise
            while not gate.resend.wait(0.2):
                if time.monotonic() > deadline:
                    raise
            time.sleep(0.2)


def run(log: str = "intel", kills: int = 20, seconds: float | None = None, seed: int = 0,
        workdir: Path | None = None, quiet: bool = False, store: str | None = None) -> dict:
    data = read_carmen(DATA / f"{log}.clf.bz2", max_seconds=seconds)
    rel = load_relations(DATA / f"{log}.relations")
    scans = data.scans
    rng = np.random.default_rng(seed)
    # kill moments: after random scans (not the first few, not the last)
    at = np.sort(rng.choice(np.arange(20, len(scans) - 5), size=kills, replace=False)) if kills else []
    kill_stamps = [scans[i].stamp for i in at]
    workdir = Path(workdir or tempfile.mkdtemp(prefix="zenloc-kill-"))
    out: dict = {"log": log, "scans": len(scans), "kills_planned": kills, "seconds": seconds,
                 "store": "sqlite" if store is None else "postgresql"}

    def say(msg: str) -> None:
        if not quiet:
            print(msg, flush=True)

    for label, planned in (("uninterrupted", []), ("killed", kill_stamps)):
        ddir = workdir / label
        ddir.mkdir(parents=True, exist_ok=True)
        port = free_port()
        robot = log if store is None else f"{log}_{label}_{int(time.time() * 1e3) % 10**9}"  # one database
        svc = Service(port, ddir, store)
        svc.start()
        gate = Gate()
        checks: list[dict] = []
        acked: dict[int, float] = {}
        ack_lock = threading.Lock()

        def on_ack(sample) -> None:
            ack = wire.decode(sample.payload.to_bytes(), expected=ScanAck)
            if ack.accepted:
                with ack_lock:
                    acked[ack.seq] = ack.stamp

        done = threading.Event()
        kills_done = [0]
        restore_s: list[float] = []

        def killer() -> None:
            for stamp in planned:
                with open_session(settings) as session:  # fresh each time, as the replay's
                    if not _kill_at(session, stamp):
                        return

        def _kill_at(session, stamp) -> bool:
            """Kill once the service has processed ``stamp``; restart; wait until restored."""
            while not done.is_set():
                try:
                    st = query_one(session, keys.robot_status(robot), RobotStatus, timeout=2.0)
                    if st.last_scan_stamp is not None and st.last_scan_stamp >= stamp:
                        break
                except (ServiceUnavailable, UnknownRobot):
                    pass
                time.sleep(0.03)
            if done.is_set():
                return False
            gate.close()
            svc.kill()
            kills_done[0] += 1
            # nothing is resent before the check: the replay's session must be gone first (it
            # notices within its ack timeout), so the restarted service cannot hear it
            if not gate.down.wait(60):
                raise RuntimeError("the replay did not notice the kill within 60 s")
            with ack_lock:
                newest = max(acked.values(), default=None)   # every ack the robot ever received
            t = time.monotonic()
            svc.start()
            # time until the restarted service answers for the robot again, restored
            try:
                while not done.is_set():
                    try:
                        st = query_one(session, keys.robot_status(robot), RobotStatus, timeout=1.0)
                        if not st.restoring:
                            restore_s.append(time.monotonic() - t)
                            checks.append({"newest_acked": newest, "restored_last_scan": st.last_scan_stamp,
                                           "ok": newest is None or (st.last_scan_stamp is not None
                                                                    and st.last_scan_stamp >= newest)})
                            break
                    except (ServiceUnavailable, UnknownRobot):
                        pass
                    time.sleep(0.05)
            finally:
                gate.resend.set()
            return True

        settings = ZenohSettings(mode="peer", connect=[f"tcp/127.0.0.1:{port}"])
        t0 = time.perf_counter()
        try:
            kt = threading.Thread(target=killer, daemon=True)
            kt.start()
            result, retries = _replay_until_done(settings, robot, data, on_ack, stop_after=3600, gate=gate)
            done.set()
            kt.join(10)
        finally:
            svc.stop()
        wall = time.perf_counter() - t0
        e = relation_error(result.stamps, result.poses, rel[_inside(rel, result.stamps)])
        if store is None:
            stored = read_map(robot_store_path(ddir, log))
        else:
            with open_store(store, robot) as st_:
                stored = st_.load()
        held = {round(s.stamp, 6) for s in stored.scans}
        lost = [seq for seq, stamp in acked.items() if round(stamp, 6) not in held]
        chained = {f.to_key for f in stored.factors if f.kind != "loop" and f.to_key == f.from_key + 1}
        keys_ = [k.key for k in stored.keyframes]
        unchained = [k for k in keys_[1:] if k not in chained]
        stamps = [s.stamp for s in stored.scans]
        row = {"wall_s": wall, "kills": kills_done[0], "replay_retries": retries, "acked": len(acked),
               "acked_lost": len(lost), "scans_in_trajectory": len(result.stamps),
               "repeated_stamps": len(stamps) - len(set(stamps)), "keyframes": len(keys_),
               "factors": len(stored.factors), "keyframes_without_chain_factor": len(unchained),
               "trans_m": float(e.trans.mean()), "rot_deg": float(e.rot_deg.mean()),
               "relations": int(len(e.trans)), "restore_checks": checks,
               "restored_behind": sum(not c["ok"] for c in checks),
               "restart_to_restored_s": (float(np.median(restore_s)), float(np.max(restore_s))) if restore_s else None}
        out[label] = row
        say(f"{label}: {json.dumps(row)}")
    base, killed = out["uninterrupted"]["trans_m"], out["killed"]["trans_m"]
    out["trans_ratio"] = killed / base
    say(f"relation error killed / uninterrupted: {out['trans_ratio']:.3f} (target <= 1.05)")
    return out


def _inside(rel: np.ndarray, stamps: np.ndarray) -> np.ndarray:
    s = np.round(stamps, 6)
    return np.isin(np.round(rel[:, 0], 6), s) & np.isin(np.round(rel[:, 1], 6), s)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--log", default="intel")
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--store", help="postgresql://... (default: a --data-dir per run)")
    a = ap.parse_args()
    res = run(a.log, a.kills, a.seconds, a.seed, store=a.store)
    if a.json:
        a.json.write_text(json.dumps(res, indent=2))
    ok = (res["killed"]["acked_lost"] == 0 and res["killed"]["restored_behind"] == 0 and res["killed"]["keyframes_without_chain_factor"] == 0
          and res["trans_ratio"] <= 1.05)
    sys.exit(0 if ok else 1)
