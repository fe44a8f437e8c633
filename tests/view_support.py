"""Helpers for the view's tests (no tests here): a headless Chromium through Selenium, a
Foxglove WebSocket client, protobuf decoding from the schemas a channel carries."""

from __future__ import annotations

import json
import os
import struct
import time
from pathlib import Path

import pytest

CHROMEDRIVER = Path("/usr/bin/chromedriver")
FOXGLOVE_SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def _in_ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


@pytest.fixture
def chrome():
    """Headless Chromium (Debian's chromium + chromium-driver, setup.sh); never downloads a driver."""
    if not CHROMEDRIVER.exists():
        if _in_ci():
            pytest.fail(f"{CHROMEDRIVER} missing (setup.sh installs chromium-driver)", pytrace=False)
        pytest.skip(f"{CHROMEDRIVER} missing: apt-get install chromium chromium-driver")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1280,800"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=opts)
    try:
        yield driver
    finally:
        driver.quit()


def wait_for(pred, timeout: float = 20.0, period: float = 0.1):
    deadline = time.monotonic() + timeout
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() > deadline:
            return value
        time.sleep(period)


def drawn_poses(driver) -> dict:
    """{robot: {x, y, theta, stamp, frame, drawn}} as the page's <ul id="drawn"> has them."""
    return driver.execute_script("""
        const out = {};
        for (const li of document.querySelectorAll('#drawn li')) {
          const d = li.dataset;
          if (d.x === undefined) continue;
          out[d.robot] = {x: +d.x, y: +d.y, theta: +d.theta, stamp: +d.stamp, frame: d.frame, drawn: d.drawn};
        }
        return out;""")


def canvas_pixels(driver, points) -> list:
    """[[r, g, b] or null] of the map canvas at each world point of the focused robot's map."""
    return driver.execute_script("""
        const c = document.getElementById('map'), g = c.getContext('2d');
        const img = g.getImageData(0, 0, c.width, c.height).data;
        return arguments[0].map(([x, y]) => {
          const [px, py] = window.zenlocView.worldToCanvas(x, y);
          const i = Math.floor(px), j = Math.floor(py);
          if (i < 0 || j < 0 || i >= c.width || j >= c.height) return null;
          const k = 4 * (j * c.width + i);
          return [img[k], img[k + 1], img[k + 2]];
        });""", [list(map(float, p)) for p in points])


# --------------------------------------------------------------------------- Foxglove


def message_class(schema_name: str, schema: bytes):
    """A protobuf message class from a channel's FileDescriptorSet."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(schema)
    pool = descriptor_pool.DescriptorPool()
    pending = list(fds.file)
    while pending:  # dependencies first, whatever order the set lists them in
        progress = False
        for f in list(pending):
            try:
                pool.Add(f)
            except TypeError:
                continue
            pending.remove(f)
            progress = True
        if not progress:
            raise ValueError(f"cannot resolve {[f.name for f in pending]}")
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


class FoxgloveClient:
    """The Foxglove WebSocket protocol's client side, as far as subscribing and decoding go."""

    def __init__(self, port: int, decode=None):
        from websockets.sync.client import connect

        self._connection = connect(f"ws://127.0.0.1:{port}", subprotocols=FOXGLOVE_SUBPROTOCOLS, open_timeout=10,
                                   max_size=None)
        self.ws = self._connection.__enter__()
        self.channels: dict[int, dict] = {}     # channel id -> advertisement
        self.classes: dict[int, type] = {}
        self.subscribed: dict[int, int] = {}    # subscription id -> channel id
        self.messages: dict[str, list] = {}     # topic -> decoded messages
        self.received: dict[str, list] = {}     # topic -> time.time() each arrived
        self.server_info = None
        self.decode = decode                     # topic -> bool: decode it (None: every topic)
        self.counts: dict[str, int] = {}         # topic -> messages received

    def _handle(self, frame) -> None:
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg.get("op") == "serverInfo":
                self.server_info = msg
            elif msg.get("op") == "advertise":
                import base64

                for ch in msg["channels"]:
                    self.channels[ch["id"]] = ch
                    self.classes[ch["id"]] = message_class(ch["schemaName"], base64.b64decode(ch["schema"]))
            return
        if frame[0] == 0x01:  # message data: subscription id u32, log time u64, payload
            sub, _log_time = struct.unpack_from("<IQ", frame, 1)
            channel = self.subscribed[sub]
            topic = self.channels[channel]["topic"]
            self.counts[topic] = self.counts.get(topic, 0) + 1
            if self.decode is None or self.decode(topic):
                self.messages.setdefault(topic, []).append(self.classes[channel].FromString(bytes(frame[13:])))
                self.received.setdefault(topic, []).append(time.time())

    def pump(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            try:
                frame = self.ws.recv(timeout=left)
            except TimeoutError:
                return
            self._handle(frame)

    def subscribe_all(self) -> None:
        new = [c for c in self.channels if c not in self.subscribed.values()]
        subs = []
        for c in new:
            sid = len(self.subscribed) + 1
            self.subscribed[sid] = c
            subs.append({"id": sid, "channelId": c})
        if subs:
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def close(self) -> None:
        self._connection.__exit__(None, None, None)
