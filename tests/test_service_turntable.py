"""The turntable scanner robot through the service over zenoh: frames in; grid, PNG,
exploration target and plans out."""

from __future__ import annotations

import numpy as np
import pytest

from proto import keys, wire
from proto.models import ExploreTarget, Path2D, TraversabilityMap, Trajectory2D
from proto.errors import BadInput
from client.robot import query_one
from service.server import ZenlocService
from client.session import loopback_pair, open_session
from tests.explore_sim import SimRobot, Wheels, coverage, explore
from tests.render_tri import flat_scene, room_scene

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]


@pytest.fixture(scope="module")
def room_run():
    scene = room_scene()
    service_settings, robot_settings = loopback_pair()
    with ZenlocService(service_settings) as service, open_session(robot_settings) as session:
        # a slipping wheel (5 % / 7 %, ten times the seed's drift): odometry is centimetres off
        with SimRobot(session, "p88", scene, (-0.5, -0.5, 0.0), steps=90, seed=1,
                      wheels=Wheels(linear_drift=0.05, rotational_drift=0.07)) as robot:
            robot.scan()
            robot.move(0.45, 0.4)
            robot.scan()
            truth = robot.truth.copy()
            out = {
                "truth": truth,
                "odom": robot.odom.copy(),
                "traj": query_one(session, keys.trajectory("p88"), Trajectory2D),
                "grid": query_one(session, keys.map("p88"), TraversabilityMap),
                "png": session.get(keys.map("p88") + "?format=png", timeout=10),
                "explore": query_one(session, keys.explore("p88"), ExploreTarget),
                "plan": query_one(session, keys.plan("p88") + "?x=-0.6&y=-0.4", Path2D),
                "wall": query_one(session, keys.plan("p88") + "?x=1.6&y=0.0", Path2D),
                "status": service.robot_status("p88"),
            }
            out["png"] = [r.ok.payload.to_bytes() for r in out["png"] if r.ok is not None]
    return scene, out


def test_scans_are_registered_into_a_consistent_trajectory(room_run):
    _, out = room_run
    traj = out["traj"]
    assert len(traj) == 2 and out["status"].keyframes == 2 and out["status"].scans_processed == 180
    est = np.asarray(traj.poses)[-1]
    odo_err = np.hypot(*(out["odom"][:2] - out["truth"][:2]))
    assert np.hypot(*(est[:2] - out["truth"][:2])) < 0.01 < odo_err
    assert abs(est[2] - out["truth"][2]) < np.radians(0.3)


def test_grid_png_explore_and_plans(room_run):
    scene, out = room_run
    g = out["grid"]
    assert g.scans == 2 and g.resolution == pytest.approx(0.05)
    cov = coverage(scene, g, (-0.5, -0.5))
    assert cov["unsafe_cells"] == 0 and cov["reachable_m2"] > 1.0
    assert out["png"] and out["png"][0][:8] == b"\x89PNG\r\n\x1a\n"
    ex = out["explore"]
    assert ex.done or (ex.target is not None and ex.path is not None and ex.path.success)
    plan = out["plan"]
    assert plan.success and plan.length > 0 and plan.points.shape[1] == 2
    assert np.hypot(plan.points[-1, 0] + 0.6, plan.points[-1, 1] + 0.4) < 0.05
    assert not out["wall"].success and out["wall"].reason    # inside the wall: a reason, no path


def test_a_2d_robot_has_no_grid():
    from tests.test_service_support import odom, scan, wait_until

    service_settings, robot_settings = loopback_pair()
    with ZenlocService(service_settings) as service, open_session(robot_settings) as session:
        session.put(keys.odom("flat2d"), wire.encode(odom(0)))
        session.put(keys.scan("flat2d", "laser"), wire.encode(scan(0)))
        assert wait_until(lambda: "flat2d" in service.robots and service.robot_status("flat2d").scans_processed)
        with pytest.raises(BadInput, match="turntable"):
            query_one(session, keys.explore("flat2d"), ExploreTarget)
        with pytest.raises(BadInput):
            query_one(session, keys.map("flat2d") + "?format=grid", TraversabilityMap)


def test_exploration_makes_progress_through_queries_alone():
    scene = flat_scene(0)
    service_settings, robot_settings = loopback_pair()
    with ZenlocService(service_settings) as service, open_session(robot_settings) as session:
        run = explore(session, "explorer", scene, (1.2, 1.0, 0.0), max_scans=4, steps=120, seed=2)
    cov = coverage(scene, run.grid, (1.2, 1.0))
    assert run.scans == 4 and run.driven > 1.0
    assert cov["coverage"] > 0.15 and run.pose_errors().max() < 0.05
