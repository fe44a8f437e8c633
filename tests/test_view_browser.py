"""`zenloc view` in a real browser (headless Chromium through Selenium): 60 s of the real Intel
log replayed into a service on loopback; the page shows the pose the service answers and the
walls of its occupancy grid; behind access rules an operator sees the robot and a robot's
account sees nothing of another robot."""

from __future__ import annotations

import contextlib
import io
import json
import time

import numpy as np
import pytest

from client.access import AccessControl
from client.session import ZenohSettings, free_port, loopback_pair, open_session
from proto import keys, wire
from proto.models import PoseEstimate2D
from service.server import ZenlocService
from service.view.app import ViewProcess
from service.view.config import SourceConfig, ViewConfig
from tests.test_service_support import BLOCK, odom, scan
from tests.view_support import canvas_pixels, chrome, drawn_poses, wait_for  # noqa: F401

pytestmark = pytest.mark.integration


def _view_config(endpoint: str, **zenoh) -> ViewConfig:
    return ViewConfig(source=SourceConfig(zenoh=ZenohSettings(connect=[endpoint], **zenoh), map_min_interval=0.5,
                                          status_every=0.5), port=0, foxglove_port=None)


def _query_pose(session, robot: str) -> PoseEstimate2D:
    replies = [r for r in session.get(keys.pose(robot), timeout=5.0) if r.ok is not None]
    assert len(replies) == 1
    return wire.decode(replies[0].ok.payload.to_bytes(), expected=PoseEstimate2D)


def _occupancy(session, robot: str):
    from PIL import Image

    from maps.occupancy import PNG_KEY

    replies = [r for r in session.get(keys.map(robot) + "?format=png", timeout=30.0) if r.ok is not None]
    im = Image.open(io.BytesIO(replies[0].ok.payload.to_bytes()))
    ref = json.loads(im.text[PNG_KEY])
    return np.asarray(im.convert("L")), ref


def _cells_world(grey: np.ndarray, ref: dict, mask: np.ndarray) -> np.ndarray:
    """World xy of the centres of the cells where ``mask`` (image rows north up)."""
    rows, cols = np.nonzero(mask)
    h = grey.shape[0]
    res = ref["resolution"]
    x = ref["origin"][0] + (cols + 0.5) * res
    y = ref["origin"][1] + (h - rows - 0.5) * res
    return np.column_stack([x, y])


@pytest.mark.realdata
@pytest.mark.timeout(240)
def test_page_shows_the_queried_pose_and_the_walls_of_intel(chrome, data_dir):  # noqa: F811
    from formats.carmen import read_carmen
    from service.replay import replay_carmen

    log = read_carmen(data_dir / "carmen" / "intel.clf.bz2", max_seconds=60)
    service_settings, robot_settings = loopback_pair()
    endpoint = service_settings.listen[0]
    with contextlib.ExitStack() as stack:
        stack.enter_context(ZenlocService(service_settings, workers="thread"))
        session = stack.enter_context(open_session(robot_settings))
        view = stack.enter_context(ViewProcess(_view_config(endpoint)))
        chrome.get(view.url)
        result = replay_carmen(session, "intel", log, window=8, timeout=60)
        assert result.scans_acked == len(log.scans) > 100
        truth = _query_pose(session, "intel")
        assert truth.frame_id == "map"

        # the pose the page draws is the pose the service answers (same stamp, within 1 cm)
        def same_stamp():
            p = drawn_poses(chrome).get("intel")
            return p if p and abs(p["stamp"] - truth.stamp) < 1e-6 else None

        shown = wait_for(same_stamp, 20)
        assert shown, (drawn_poses(chrome), truth)
        assert shown["drawn"] == "true" and shown["frame"] == "map"
        assert np.hypot(shown["x"] - truth.x, shown["y"] - truth.y) < 0.01, (shown, truth)

        # the map canvas has the service's map, walls where the grid is occupied
        grey, ref = _occupancy(session, "intel")
        held = wait_for(lambda: view.state.robots["intel"].map, 20)
        assert held is not None
        assert wait_for(lambda: int(chrome.find_element("id", "map").get_attribute("data-map-revision"))
                        >= held.revision, 20)
        walls = _cells_world(grey, ref, grey <= 50)
        free = _cells_world(grey, ref, grey >= 250)
        assert len(walls) > 500, len(walls)
        rng = np.random.default_rng(0)
        on_walls = [p for p in canvas_pixels(chrome, walls[rng.choice(len(walls), 400, replace=False)]) if p]
        on_free = [p for p in canvas_pixels(chrome, free[rng.choice(len(free), 400, replace=False)]) if p]
        assert len(on_walls) > 300 and len(on_free) > 300  # the fitted map is on the canvas
        dark = np.mean([max(p) < 30 for p in on_walls])  # black; the canvas background is (42, 44, 46)
        light = np.mean([min(p) > 180 for p in on_free])
        print(f"\nwall cells drawn dark: {dark:.1%}; free cells drawn light: {light:.1%}")
        assert dark > 0.8 and light > 0.8, (dark, light)

        # the status table has the robot and its scans
        row = chrome.find_element("css selector", '#status tr[data-robot="intel"]')
        assert row.text.startswith("intel")


@pytest.mark.timeout(120)
def test_behind_access_rules_an_operator_sees_the_robot_and_another_robot_sees_nothing(chrome, tmp_path):  # noqa: F811
    users = tmp_path / "users.txt"
    users.write_text("zenloc:s\nr1:p1\nr2:p2\nops:o\n")
    for name, pw in (("r1", "p1"), ("r2", "p2"), ("ops", "o"), ("bad", "wrong")):
        (tmp_path / f"{name}.pw").write_text(pw + "\n")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    served = ZenohSettings(listen=[endpoint], users_file=users,
                           access=AccessControl.from_users(users, operators=["ops"]))
    r1_login = ZenohSettings(mode="client", connect=[endpoint], user="r1", password_file=tmp_path / "r1.pw")
    with contextlib.ExitStack() as stack:
        stack.enter_context(ZenlocService(served, workers="thread"))
        r1 = stack.enter_context(open_session(r1_login))
        ops = stack.enter_context(ViewProcess(_view_config(endpoint, user="ops", password_file=tmp_path / "ops.pw")))
        other = stack.enter_context(ViewProcess(_view_config(endpoint, user="r2", password_file=tmp_path / "r2.pw")))
        wrong = stack.enter_context(ViewProcess(_view_config(endpoint, user="ops", password_file=tmp_path / "bad.pw")))
        # the operator's status query answered: its subscribers (declared before) are known to the
        # service; a robot account may not read the fleet's status, so r2's view never is
        # "connected": give its subscribers (declared at the same time) a moment more
        assert wait_for(lambda: ops.state.connected, 15)
        time.sleep(1.0)
        for i in range(6):
            x = 0.3 * i
            r1.put(keys.odom("r1"), wire.encode(odom(i, x=x)), congestion_control=BLOCK)
            r1.put(keys.scan("r1", "laser"), wire.encode(scan(i, x=x)), congestion_control=BLOCK)
        truth = wait_for(lambda: ops.state.robots.get("r1") and ops.state.robots["r1"].pose, 10)
        assert truth, "the operator's view got no pose"
        chrome.get(ops.url)
        assert wait_for(lambda: "r1" in drawn_poses(chrome), 10), "the operator's page shows no robot"
        time.sleep(1.0)
        for v, who in ((other, "robot r2"), (wrong, "a wrong password")):
            poses = {n: r.pose for n, r in v.state.robots.items() if r.pose is not None}
            assert not poses, f"{who} got poses: {poses}"
            assert all(r.map is None for r in v.state.robots.values()), f"{who} got a map"
            chrome.get(v.url)
            time.sleep(1.0)
            assert drawn_poses(chrome) == {}, who
        assert not wrong.state.connected  # no service answered the wrong login at all
        assert not other.state.connected  # nor robot r2's query for the fleet's status
