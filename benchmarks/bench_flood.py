"""Does one robot's flood stall another? A service on loopback, a flooding robot in a process
of its own sending as fast as zenoh lets it, and robot ``good`` sending 50 Hz odometry: the
time from each odometry message to its published pose, quiet and under the flood.

    .venv/bin/python benchmarks/bench_flood.py [--flood small big] [--seconds 4] [--router-rate HZ]

small: small scans to a robot whose pipeline is slow (50 ms) with a queue of 4, so nearly
       every one is refused with backpressure (an error reply and an ack each);
big:   4 MB sweeps whose stamp lies before their last scanline, refused as invalid.

--router-rate HZ puts a ``zenloc router --max-rate HZ`` between the robots and the service
(all three as its clients), as a deployment would; --service-rate HZ sets ``zenloc serve
--max-rate HZ`` with the robots connected to the service directly.
"""

from __future__ import annotations

import argparse
import contextlib
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from proto import keys, wire  # noqa: E402
from proto.models import Pose3D, PoseEstimate2D, SpinningSweep  # noqa: E402
from client.robot import wait_for_service  # noqa: E402
from service.server import ZenlocService  # noqa: E402
from service.router import router_settings  # noqa: E402
from client.session import ZenohSettings, free_port, loopback_pair, open_session  # noqa: E402
from tests.test_service_support import BLOCK, T0, odom, scan, slow_for_some  # noqa: E402

FLOODER = "flooder"


def _flood_payloads(kind: str) -> tuple[str, list[bytes]]:
    if kind == "small":
        return keys.scan("slow1", "laser"), [wire.encode(scan(i)) for i in range(1, 2001)]
    lines, beams = 1000, 1040
    bad = SpinningSweep(stamp=T0 + 1.0, seq=1, mount=Pose3D(), angle_min=-1.5, angle_increment=3.0 / beams,
                        range_min=0.1, range_max=30.0, line_angles=np.linspace(0, 3, lines),
                        line_stamps=np.linspace(T0, T0 + 1.0, lines), ranges=np.full((lines, beams), 5.0, np.float32))
    data = wire.encode(bad)
    # the stamp before the last scanline: invalid, found only by decoding all 4 MB
    head = data.replace(b'"stamp":1000001.0', b'"stamp":1000000.5', 1)
    assert head != data
    return keys.scan("big", "spin"), [head]


def flooder(endpoint: str, kind: str, seconds: float) -> None:
    key, payloads = _flood_payloads(kind)
    with open_session(ZenohSettings(connect=[endpoint])) as s:
        # read what the service answers, as a well-behaved robot would
        subs = [s.declare_subscriber(keys.ack(key.split("/")[1]), lambda _: None),
                s.declare_subscriber(keys.errors(key.split("/")[1]), lambda _: None)]
        n, end = 0, time.perf_counter() + seconds
        while time.perf_counter() < end:
            s.put(key, payloads[n % len(payloads)], congestion_control=BLOCK)
            n += 1
        for sub in subs:
            sub.undeclare()
    print(f"{n} {len(payloads[0])}", flush=True)


def measure(flood: str | None, seconds: float, router_rate: float | None = None,
            service_rate: float | None = None) -> dict:
    with contextlib.ExitStack() as stack:
        if router_rate is None:
            ss, cs = loopback_pair()
            ss = ss.model_copy(update={"max_input_rate": service_rate})
        else:
            endpoint = f"tcp/127.0.0.1:{free_port()}"
            stack.enter_context(open_session(router_settings([endpoint], max_input_rate=router_rate)))
            ss = cs = ZenohSettings(mode="client", connect=[endpoint])
        return _measure(flood, seconds, ss, cs)


def _measure(flood: str | None, seconds: float, ss: ZenohSettings, cs: ZenohSettings) -> dict:
    busy: list[float] = []
    original = ZenlocService._on_input

    def timed(self, sample):
        t = time.perf_counter()
        original(self, sample)
        busy.append(time.perf_counter() - t)

    ZenlocService._on_input = timed
    try:
        with ZenlocService(ss, workers="thread", pipeline_factory=slow_for_some, max_queue=4), \
                open_session(cs) as robot:
            wait_for_service(robot, 10)
            sent: dict[float, float] = {}
            lat: list[float] = []

            def on_pose(sample):
                p = wire.decode(sample.payload.to_bytes(), expected=PoseEstimate2D)
                t = sent.pop(p.stamp, None)
                if t is not None:
                    lat.append((time.perf_counter() - t) * 1e3)

            sub = robot.declare_subscriber(keys.pose("good"), on_pose)
            robot.put(keys.odom("good"), wire.encode(odom(0)), congestion_control=BLOCK)
            time.sleep(1.0)
            proc = None
            if flood:
                proc = subprocess.Popen([sys.executable, __file__, FLOODER, cs.connect[0], flood, str(seconds + 1.5)],
                                        stdout=subprocess.PIPE, text=True)
                time.sleep(1.0)
            busy.clear()
            t0 = time.perf_counter()
            i = 0
            while time.perf_counter() - t0 < seconds:
                i += 1
                sent[odom(i).stamp] = time.perf_counter()
                robot.put(keys.odom("good"), wire.encode(odom(i)), congestion_control=BLOCK)
                time.sleep(0.02)
            window = time.perf_counter() - t0
            inputs, input_s = len(busy), sum(busy)
            out = {"sent": i}
            if proc is not None:
                n, size = proc.communicate(timeout=60)[0].split()
                out.update(flood_msgs=int(n), flood_bytes=int(size))
            time.sleep(0.3)
            sub.undeclare()
    finally:
        ZenlocService._on_input = original
    a = np.array(lat)
    out.update(poses=len(a), p50=float(np.percentile(a, 50)), p99=float(np.percentile(a, 99)), max=float(a.max()),
               inputs_per_s=inputs / window, input_us=input_s / max(inputs, 1) * 1e6, busy=input_s / window)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--flood", nargs="+", default=["small", "big"], choices=["small", "big"])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--router-rate", type=float, default=None, help="through a router with this --max-rate")
    ap.add_argument("--service-rate", type=float, default=None, help="direct, the service with this --max-rate")
    args = ap.parse_args()
    print("| flood | flood rate | input thread busy | good: poses | odom -> pose p50 / p99 / max (ms) |")
    print("|---|---|---|---|---|")
    for flood in [None, *args.flood]:
        r = measure(flood, args.seconds, args.router_rate, args.service_rate)
        rate = "-" if flood is None else (f"{r['flood_msgs'] / (args.seconds + 1.5):,.0f} msg/s of "
                                          f"{r['flood_bytes'] / 1e3:,.0f} kB")
        print(f"| {flood or 'none'} | {rate} | {r['busy'] * 100:.0f} % ({r['input_us']:.0f} us per input) | "
              f"{r['poses']} / {r['sent']} | {r['p50']:.2f} / {r['p99']:.2f} / {r['max']:.1f} |", flush=True)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == FLOODER:
        flooder(sys.argv[2], sys.argv[3], float(sys.argv[4]))
    else:
        main()
