"""Imports by need: the service process (server, robot, queries, replay, cli, workers, store,
fleet) imports no pipeline package (gtsam, scipy, filterpy, open3d, matplotlib) when the
pipelines run in worker processes, not even while it serves a 2D robot; the 2D worker imports
the 2D pipeline (gtsam, scipy) but neither open3d nor matplotlib. Each in a fresh interpreter."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SERVICE_SIDE = ("service.server", "service.robot", "service.queries", "service.replay", "service.cli",
                "service.workers", "service.store", "service.fleet", "service.launch", "service.router")
HEAVY = ("gtsam", "scipy", "filterpy", "open3d", "matplotlib")

pytestmark = pytest.mark.timeout(120)


def _python(code: str) -> str:
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT, capture_output=True, text=True,
                          timeout=110)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def test_the_service_modules_import_no_pipeline_package():
    out = _python("import sys\n" + "".join(f"import {m}\n" for m in SERVICE_SIDE)
                  + f"print([m for m in {HEAVY!r} if m in sys.modules])\n")
    assert out.strip() == "[]", f"the service process imports {out.strip()}"


def test_serving_a_2d_robot_keeps_them_in_the_worker():
    """A service with one worker process maps a 2D robot (its scans acked); the service process
    still holds none of the heavy packages, its worker gtsam and scipy but not open3d or
    matplotlib."""
    out = _python(f"""
        import json, math, sys, threading
        import numpy as np
        from client.robot import wait_for_service
        from client.session import loopback_pair, open_session
        from proto import keys, wire
        from proto.models import LaserScan2D, Odometry2D, Pose2D, ScanAck
        from service.server import ZenlocService

        def room(x):  # ranges from (x, 0) in a 8 m x 6 m room
            a = -math.pi + 2 * math.pi / 360 * np.arange(360)
            c, s = np.cos(a), np.sin(a)
            with np.errstate(divide="ignore"):
                tx = np.where(c > 0, (4 - x) / c, np.where(c < 0, (-4 - x) / c, np.inf))
                ty = np.where(s != 0, 3 / np.abs(s), np.inf)
            return np.minimum(tx, ty).astype(np.float32)

        a, b = loopback_pair()
        with ZenlocService(a, pool=1) as service, open_session(b) as client:
            wait_for_service(client)
            acked = threading.Semaphore(0)
            sub = client.declare_subscriber(keys.ack("r"), lambda s: acked.release())
            for i in range(5):
                x = 0.05 * i
                client.put(keys.odom("r"), wire.encode(Odometry2D(stamp=1e6 + i, x=x, y=0.0, theta=0.0)))
                client.put(keys.scan("r", "laser"), wire.encode(LaserScan2D(
                    stamp=1e6 + i + 0.5, seq=i, angle_min=-math.pi, angle_increment=2 * math.pi / 360,
                    range_min=0.05, range_max=30.0, ranges=room(x), odom=Pose2D(x=x))))
                assert acked.acquire(timeout=60), "no ack"
            assert service.robot_status("r").scans_processed == 5
            worker = service.pool.info()[0]
            sub.undeclare()
        print(json.dumps({{"service": [m for m in {HEAVY!r} if m in sys.modules], "worker": worker["modules"]}}))
    """)
    got = json.loads(out.strip().splitlines()[-1])
    assert got["service"] == [], f"the service process imported {got['service']}"
    assert {"gtsam", "scipy"} <= set(got["worker"]), got["worker"]
    assert not {"open3d", "matplotlib"} & set(got["worker"]), f"the 2D worker imported {got['worker']}"
