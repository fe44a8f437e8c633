"""The view's cost and latency: `zenloc view` (a process of its own) following N simulated
robots in real time, with one page WebSocket and one Foxglove client subscribed to everything.

    .venv/bin/python benchmarks/bench_view.py [--robots 8 100] [--seconds 20] [--hz 20] [--rate 12] [--json FILE]

The simulated service (this process, one zenoh session listening on loopback) publishes what
the real one does, at the real rates: each robot's PoseEstimate2D on zenloc/<robot>/pose at
--hz (odometry rate), its map -> odom on zenloc/<robot>/tf once a second, a MapRevision every
5 s; it answers zenloc/status, zenloc/*/pose, zenloc/*/map (a 400 x 400 occupancy PNG) and
zenloc/*/loops (50 segments). Each pose's stamp is its publication time (time.time()), so the
page and Foxglove clients here measure published -> received for every pose they get.

Figures: the view process's CPU (user + sys from /proc, % of one core) over the window after
a warm-up; frames per second to the page; poses per second published vs delivered (coalesced:
at most one per robot per frame); latency p50 / p99 / max, page and Foxglove. Targets: with 8
robots at most 10 % of one core; the page keeps up with 100 robots (every robot in every
frame it moved in, no growing latency).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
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
sys.path.insert(0, str(ROOT / "benchmarks"))
from report import print_table  # noqa: E402

_TICK = os.sysconf("SC_CLK_TCK")
CPU_TARGET = 10.0


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICK


class SimService:
    """What the service publishes and answers, for N robots, without pipelines."""

    def __init__(self, endpoint: str, robots: int, hz: float):
        import zenoh

        from client.session import ZenohSettings, make_config
        from maps.occupancy import OccupancyConfig, occupancy_grid
        from proto import keys, wire
        from proto.models import LoopClosures2D

        self.keys, self.wire, self.zenoh = keys, wire, zenoh
        self.names = [f"robot{i:03d}" for i in range(robots)]
        self.hz = hz
        self.session = zenoh.open(make_config(ZenohSettings(listen=[endpoint])))
        self.pubs = {n: (self.session.declare_publisher(keys.pose(n)), self.session.declare_publisher(keys.tf(n)),
                         self.session.declare_publisher(keys.revision(n))) for n in self.names}
        rng = np.random.default_rng(0)
        walls = [np.column_stack([rng.uniform(-10, 10, 2000), np.full(2000, s * 9.5)]) for s in (-1, 1)]
        self.png = occupancy_grid(np.zeros((2, 3)), walls, OccupancyConfig(resolution=0.05)).to_png()
        self.loops = wire.encode(LoopClosures2D(robot=self.names[0], stamp=1.0, segments=rng.uniform(-9, 9, (50, 4))))
        self.latest: dict[str, bytes] = {}
        self.published = 0
        self.queries = {"status": 0, "pose": 0, "map": 0, "loops": 0}
        self._stop = threading.Event()
        self._qs = [self.session.declare_queryable(k, h) for k, h in (
            (keys.POSE_QUERY_ALL, self._on_pose), (keys.MAP_QUERY_ALL, self._on_map),
            (keys.LOOPS_QUERY_ALL, self._on_loops), (keys.status(), self._on_status))]
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _robot(self, query) -> str:
        return str(query.key_expr).split("/")[1]

    def _on_pose(self, query) -> None:
        self.queries["pose"] += 1
        try:
            for n, data in list(self.latest.items()):
                query.reply(self.keys.pose(n), data)
        finally:
            query.drop()

    def _on_map(self, query) -> None:
        self.queries["map"] += 1
        try:
            query.reply(str(query.key_expr), self.png)
        finally:
            query.drop()

    def _on_loops(self, query) -> None:
        self.queries["loops"] += 1
        try:
            query.reply(str(query.key_expr), self.loops)
        finally:
            query.drop()

    def _on_status(self, query) -> None:
        from proto.models import RobotStatus, ServiceStatus

        self.queries["status"] += 1
        try:
            st = ServiceStatus(version="sim", uptime_s=1.0, robots=[
                RobotStatus(name=n, scans_processed=int(time.time() * 10) % 100000, keyframes=10) for n in self.names])
            query.reply(self.keys.status(), self.wire.encode(st))
        finally:
            query.drop()

    def _run(self) -> None:
        """Each robot on its own phase of the period (robots' clocks are not the view's)."""
        from proto.models import MapRevision, PoseEstimate2D, Transform2D

        period = 1.0 / self.hz
        cov = np.diag([0.01, 0.02, 0.001])
        rng = np.random.default_rng(1)
        start = time.monotonic()
        due = start + rng.uniform(0, period, len(self.names))
        ticks = np.zeros(len(self.names), int)
        while not self._stop.is_set():
            now_m = time.monotonic()
            for i in np.nonzero(due <= now_m)[0]:
                n = self.names[i]
                now = time.time()
                a = 0.2 * now + i
                data = self.wire.encode(PoseEstimate2D(stamp=now, x=5 * math.cos(a), y=5 * math.sin(a),
                                                       theta=a + math.pi / 2, covariance=cov, source="fused"))
                self.latest[n] = data
                pose_pub, tf_pub, rev_pub = self.pubs[n]
                pose_pub.put(data)
                self.published += 1
                if ticks[i] % int(self.hz) == 0:
                    tf_pub.put(self.wire.encode(Transform2D(stamp=now, x=0.1, y=0.0, theta=0.01)))
                if ticks[i] % int(5 * self.hz) == 0:
                    rev_pub.put(self.wire.encode(MapRevision(robot=n, stamp=now, revision=ticks[i] // int(5 * self.hz) + 1)))
                ticks[i] += 1
                due[i] += period
            self._stop.wait(max(0.0, float(due.min()) - time.monotonic()))

    def start(self) -> None:
        self.thread.start()

    def close(self) -> None:
        self._stop.set()
        self.thread.join(5)
        for q in self._qs:
            q.undeclare()
        for pubs in self.pubs.values():
            for p in pubs:
                p.undeclare()
        self.session.close()


def _page_client(url: str, stop: threading.Event, out: dict) -> None:
    import websockets

    async def run():
        async with websockets.connect(url, max_size=None) as ws:
            while not stop.is_set():
                try:
                    text = await asyncio.wait_for(ws.recv(), 0.5)
                except asyncio.TimeoutError:
                    continue
                now = time.time()
                msg = json.loads(text)
                if msg["t"] == "frame" and out["measure"]:
                    out["frames"] += 1
                    for p in msg["poses"].values():
                        out["lat"].append(now - p[6])
                    out["poses"] += len(msg["poses"])

    asyncio.run(run())


def _foxglove_client(port: int, stop: threading.Event, out: dict) -> None:
    sys.path.insert(0, str(ROOT))
    from tests.view_support import FoxgloveClient

    client = FoxgloveClient(port, decode=lambda topic: topic.endswith("/pose"))  # the rest counted only
    try:
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline:
            client.pump(0.3)
            client.subscribe_all()
        client.messages.clear()
        while not stop.is_set():
            client.pump(0.2)
            client.subscribe_all()
            for topic, msgs in client.messages.items():
                if topic.endswith("/pose") and out["measure"]:
                    for m, at in zip(msgs, client.received[topic]):
                        out["lat"].append(at - (m.timestamp.seconds + 1e-9 * m.timestamp.nanos))
                    out["poses"] += len(msgs)
            client.messages.clear()
            client.received.clear()
    finally:
        client.close()


def run_one(robots: int, seconds: float, hz: float, warmup: float = 4.0, foxglove: bool = True,
            page: bool = True, rate: float = 12.0) -> dict:
    from client.session import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sim = SimService(endpoint, robots, hz)
    port, fox = free_port(), free_port()
    errors = tempfile.TemporaryFile()  # a file, not a pipe: an unread pipe would stall the view
    view = subprocess.Popen([sys.executable, "-m", "service", "view", "--connect", endpoint, "--port", str(port),
                             "--foxglove-port", str(fox), "--rate", str(rate), "--log-level", "WARNING"]
                            + ([] if foxglove else ["--no-foxglove"]), cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=errors)
    stop = threading.Event()
    want_page = page
    page = {"frames": 0, "poses": 0, "lat": [], "measure": False}
    foxo = {"poses": 0, "lat": [], "measure": False}
    threads = []
    try:
        sim.start()
        import urllib.request

        deadline = time.monotonic() + 120  # a loaded machine: its imports alone can take tens of seconds
        while True:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=2).read()
                break
            except OSError:
                pass
            if time.monotonic() > deadline or view.poll() is not None:
                errors.seek(0)
                raise RuntimeError(f"the view did not start: {errors.read().decode()[-2000:]}")
            time.sleep(0.2)
        threads = ([threading.Thread(target=_page_client, args=(f"ws://127.0.0.1:{port}/ws", stop, page), daemon=True)]
                   if want_page else []) + \
            ([threading.Thread(target=_foxglove_client, args=(fox, stop, foxo), daemon=True)] if foxglove else [])
        for t in threads:
            t.start()
        time.sleep(warmup)
        published0, cpu0, t0 = sim.published, _cpu_seconds(view.pid), time.monotonic()
        page["measure"] = foxo["measure"] = True
        time.sleep(seconds)
        page["measure"] = foxo["measure"] = False
        cpu1, t1, published1 = _cpu_seconds(view.pid), time.monotonic(), sim.published
    finally:
        stop.set()
        for t in threads:
            t.join(5)
        view.terminate()
        try:
            view.wait(10)
        except subprocess.TimeoutExpired:
            view.kill()
        sim.close()
        errors.close()
    wall = t1 - t0

    def pct(lat):
        a = np.asarray(lat) * 1e3
        return [float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max())] if len(a) else [None] * 3

    return {"robots": robots, "hz": hz, "rate": rate, "seconds": wall, "cpu_percent": 100 * (cpu1 - cpu0) / wall,
            "published_per_s": (published1 - published0) / wall, "page_frames_per_s": page["frames"] / wall,
            "page_poses_per_s": page["poses"] / wall, "page_latency_ms": pct(page["lat"]),
            "foxglove_poses_per_s": foxo["poses"] / wall, "foxglove_latency_ms": pct(foxo["lat"]),
            "service_queries": dict(sim.queries)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, nargs="+", default=[8, 100])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--hz", type=float, default=20.0, help="pose messages per robot per second")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--no-foxglove", action="store_true", help="the view without its Foxglove server")
    ap.add_argument("--no-page", action="store_true", help="no page client connected")
    ap.add_argument("--rate", type=float, default=12.0, help="the view's frames per second (zenloc view --rate)")
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args()
    results = [run_one(n, args.seconds, args.hz, foxglove=not args.no_foxglove, page=not args.no_page, rate=args.rate)
               for n in args.robots]

    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")

    def f(v, d=1):
        return "-" if v is None else f"{v:.{d}f}"

    rows = [[str(r["robots"]), f(r["rate"], 0), f(r["cpu_percent"]), f(r["published_per_s"], 0), f(r["page_frames_per_s"]),
             f(r["page_poses_per_s"], 0), " / ".join(f(v) for v in r["page_latency_ms"]),
             f(r["foxglove_poses_per_s"], 0), " / ".join(f(v) for v in r["foxglove_latency_ms"])] for r in results]
    print_table(["robots", "view frames/s (--rate)", "view CPU (% of a core)", "poses published/s", "page frames/s", "page poses/s",
                 "page latency p50 / p99 / max (ms)", "Foxglove poses/s", "Foxglove latency p50 / p99 / max (ms)"],
                rows, args.markdown)
    for r in results:
        print(f"robots {r['robots']}: service queries in {r['seconds']:.0f} s + warm-up: {r['service_queries']}")
        if r["robots"] <= 8 and r["cpu_percent"] > CPU_TARGET:
            print(f"  over the target: {r['cpu_percent']:.1f} % > {CPU_TARGET} % of one core")


if __name__ == "__main__":
    main()
