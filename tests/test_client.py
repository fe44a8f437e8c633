"""The robot API (client/): a robot program needs only proto/ and zenoh.

The package's own requirements are the robot side's (numpy, pydantic, eclipse-zenoh; the
service's are the "service" extra), and a robot program runs in a process where gtsam,
scipy, open3d and every service package cannot be imported at all, against a real service.
"""

from __future__ import annotations

import inspect
import json
import math
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import numpy as np
import pytest

from client import RobotClient
from client.session import loopback_pair, open_session
from proto.errors import NotReady
from proto.models import LaserScan2D, Odometry2D, Pose2D
from service.server import ZenlocService

ROOT = Path(__file__).resolve().parents[1]
BLOCKED = ("gtsam", "scipy", "open3d", "filterpy", "matplotlib", "cv2", "typer", "rich", "rosbags",
           "frontends", "graph", "maps", "pipelines", "formats", "evaluation", "service")


def _name(req: str) -> str:
    for sep in "<>=!~[; ":
        req = req.split(sep)[0]
    return req.lower()


def test_the_package_requires_only_the_robot_side():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert sorted(_name(r) for r in project["dependencies"]) == ["eclipse-zenoh", "numpy", "pydantic"]
    service = {_name(r) for r in project["optional-dependencies"]["service"]}
    assert {"gtsam", "scipy", "open3d-cpu", "filterpy", "typer"} <= service


def _room_scan(seq: int, stamp: float) -> LaserScan2D:
    """A robot at the origin of a 6 x 4 m room: ranges by ray casting its four walls."""
    angles = np.radians(np.arange(-90.0, 90.0, 1.0))
    c, s = np.cos(angles), np.sin(angles)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, 3.0 / c, np.where(c < 0, -3.0 / c, np.inf))
        ty = np.where(s > 0, 2.0 / s, np.where(s < 0, -2.0 / s, np.inf))
    return LaserScan2D(stamp=stamp, seq=seq, frame_id="laser", mount=Pose2D(x=0.0, y=0.0, theta=0.0),
                       angle_min=float(angles[0]), angle_increment=math.radians(1.0), range_min=0.0,
                       range_max=30.0, ranges=np.minimum(tx, ty).astype(np.float32))


ROBOT_PROGRAM = """
import json, sys, time

class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{name} is not available to a robot program")
        return None

sys.meta_path.insert(0, Block())

from client import RobotClient, ZenohSettings
from proto.errors import UnknownRobot
import math
import numpy as np
from proto.models import LaserScan2D, Odometry2D, Pose2D

ROOM_SCAN

with RobotClient.connect(ZenohSettings(connect=[ENDPOINT]), "bot1") as robot:
    try:
        robot.pose()
        early = "answered"
    except UnknownRobot:
        early = "unknown_robot"
    for i in range(5):
        t = 1000.0 + 0.1 * i
        robot.send_odometry(Odometry2D(stamp=t, x=0.0, y=0.0, theta=0.0))
        robot.send_scan(_room_scan(i, t + 0.01))
    robot.send_odometry(Odometry2D(stamp=1000.6, x=0.0, y=0.0, theta=0.0))
    robot.wait_acked(timeout=60)
    # odometry is not acknowledged: the last one is in once the latest pose carries its stamp
    deadline = time.monotonic() + 30
    while (est := robot.pose()).stamp < 1000.6 and time.monotonic() < deadline:
        time.sleep(0.05)
    past = robot.pose(stamp=1000.55)
    loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
    print(json.dumps({"early": early, "acks": [a.accepted for a in robot.acks], "errors": len(robot.errors),
                      "pose": [est.x, est.y, est.theta], "frame": est.frame_id, "source": est.source,
                      "cov": est.covariance.tolist(), "past": past.stamp, "loaded": loaded,
                      "trajectory": len(robot.trajectory())}))
"""


@pytest.mark.integration
def test_a_robot_program_with_only_proto_and_zenoh_gets_its_pose():
    service_settings, robot_settings = loopback_pair()
    code = textwrap.dedent(ROBOT_PROGRAM).replace("BLOCKED", repr(BLOCKED)).replace(
        "ENDPOINT", repr(robot_settings.connect[0])).replace("ROOM_SCAN", inspect.getsource(_room_scan))
    with ZenlocService(service_settings, workers="thread"):
        done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["loaded"] == []                       # nothing of the service side was imported
    assert out["early"] == "unknown_robot"           # before its first message: raised as its class
    assert out["acks"] == [True] * 5 and out["errors"] == 0 and out["trajectory"] == 5
    assert out["frame"] == "map" and out["source"] == "fused"
    assert np.hypot(*out["pose"][:2]) < 0.05 and abs(out["pose"][2]) < 0.02   # it stands at the origin
    assert np.all(np.linalg.eigvalsh(np.array(out["cov"])) > 0) and out["past"] == pytest.approx(1000.55)


@pytest.mark.integration
def test_a_refused_scan_comes_back_with_its_seq():
    service_settings, robot_settings = loopback_pair()
    with ZenlocService(service_settings, workers="thread"), open_session(robot_settings) as session:
        robot = RobotClient(session, "bot2", max_in_flight=2, timeout=30)
        try:
            robot.wait_for_service(10)
            robot.send_odometry(Odometry2D(stamp=2000.0, x=0.0, y=0.0, theta=0.0))
            robot.send_scan(_room_scan(7, 2000.05))
            robot.send_scan(_room_scan(8, 1999.0))        # before the previous scan: time going back
            robot.wait_acked(30)
            with pytest.raises(NotReady):
                robot.pose(stamp=10.0)                   # long before anything the service holds
        finally:
            robot.close()
    assert [(a.seq, a.accepted) for a in robot.acks] == [(7, True), (8, False)]
    assert [(e.code, e.seq) for e in robot.errors] == [("time_backwards", 8)]
