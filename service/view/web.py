"""The page: Starlette on uvicorn, the HTML/JS shipped as package data (static/), and one
WebSocket per open page.

    GET /            static/index.html (plain HTML, no build step)
    GET /view.js     static/view.js
    GET /healthz     {"robots": N, "connected": bool}
    WS  /ws          JSON messages, each {"t": kind, ...}:
        hello    once: the service version, the frame rate, whether a service answered yet
        frame    every 1/rate s while something moved: the newest pose of each robot that moved
                 (x, y, theta, cov_xx, cov_xy, cov_yy, stamp, frame_id, source), and "sent" (time.time())
        trail    once per robot, on connect: its recent trajectory
        map      when a robot's map changed: PNG (base64), origin, resolution, size, kind
        loops    when its loop closures changed: flat [x0, y0, x1, y1, ...]
        status   when its counters changed: the status table's rows

Each page has its own cursor on the ViewState, so a slow page only delays itself, and what it
gets is coalesced: one pose per robot per frame, however fast robots publish. Pages send on
the frame clock's tick (``WebServer.notify``, from app.py's FrameLoop, right after it decoded
what arrived), so a pose waits for one frame, not for two unaligned clocks.
"""

from __future__ import annotations

import asyncio
import base64
import json
import logging
import socket
import threading
import time
from importlib import resources
from typing import Optional

from service.view.state import Changes, Cursor, RobotState, ViewState

__all__ = ["WebServer", "make_app", "encode_changes"]

log = logging.getLogger("zenloc.view")

_STATIC = ("index.html", "view.js")


def _static(name: str) -> bytes:
    return (resources.files("service.view") / "static" / name).read_bytes()


def _status_row(r: RobotState) -> dict:
    st = r.status
    row: dict = {"name": r.name, "scans_per_s": r.scans_per_s, "pose_query_ms": r.pose_query_ms,
                 "map_query_ms": r.map_query_ms}
    if st is not None:
        row.update(scans=st.scans_processed, refused=dict(st.errors_by_code), keyframes=st.keyframes,
                   queue=st.queue_depth, mode=st.mode, localized=st.localized,
                   loops={"accepted": st.loop_closures_accepted, "rejected": st.loop_closures_rejected,
                          "pending": st.loop_closures_pending, "precision": st.loop_precision})
    return row


def encode_changes(ch: Changes, state: ViewState, first: bool) -> list[str]:
    """The JSON messages for ``ch`` (maps first: a page draws a pose over its map)."""
    out = []
    for m in ch.maps:
        out.append(json.dumps({"t": "map", "robot": m.robot, "revision": m.revision, "kind": m.kind,
                               "origin": list(m.origin), "resolution": m.resolution, "width": m.width,
                               "height": m.height, "png": base64.b64encode(m.png).decode("ascii")}))
    for name, seg in ch.loops:
        out.append(json.dumps({"t": "loops", "robot": name, "segments": [round(float(v), 4) for v in seg.ravel()]}))
    if first:
        for name, _ in ch.poses:
            pts = state.trail_of(name)
            out.append(json.dumps({"t": "trail", "robot": name,
                                   "points": [round(v, 4) for p in pts for v in p]}))
    if ch.poses:
        poses = {name: [p.x, p.y, p.theta, p.covariance[0], p.covariance[1], p.covariance[4], p.stamp, p.frame_id,
                        p.source] for name, p in ch.poses}
        out.append(json.dumps({"t": "frame", "poses": poses, "sent": time.time()}, separators=(",", ":")))
    if ch.status:
        out.append(json.dumps({"t": "status", "rows": [_status_row(r) for r in ch.status],
                               "bad_messages": state.bad_messages, "bad_by_kind": state.bad_by_kind,
                               "unanswered": state.unanswered, "connected": state.connected}))
    return out


def make_app(state: ViewState, rate: float = 12.0, max_clients: int = 32,
             stopping: Optional[threading.Event] = None):
    from starlette.applications import Starlette  # noqa: PLC0415
    from starlette.responses import JSONResponse, Response  # noqa: PLC0415
    from starlette.routing import Route, WebSocketRoute  # noqa: PLC0415
    from starlette.websockets import WebSocket, WebSocketDisconnect  # noqa: PLC0415

    stopping = stopping or threading.Event()
    pages = {name: _static(name) for name in _STATIC}
    clients: set = set()
    period = 1.0 / rate
    # the frame clock's ticks (FrameLoop, another thread): each page sends right after one
    ticker: dict = {"loop": None, "event": asyncio.Event()}

    def tick() -> None:  # on the event loop
        event, ticker["event"] = ticker["event"], asyncio.Event()
        event.set()

    def notify() -> None:  # from any thread
        loop = ticker["loop"]
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(tick)

    async def index(request):
        return Response(pages["index.html"], media_type="text/html; charset=utf-8")

    async def script(request):
        return Response(pages["view.js"], media_type="text/javascript; charset=utf-8")

    async def health(request):
        return JSONResponse({"robots": len(state.names()), "connected": state.connected,
                             "clients": len(clients), "bad_messages": state.bad_messages})

    async def ws(websocket: WebSocket):
        if len(clients) >= max_clients:
            await websocket.close(code=1013)
            return
        await websocket.accept()
        ticker["loop"] = asyncio.get_running_loop()
        clients.add(websocket)
        cursor = Cursor()
        first = True
        try:
            await websocket.send_text(json.dumps({"t": "hello", "version": state.service_version, "rate": rate,
                                                  "connected": state.connected}))
            while not stopping.is_set():
                for text in encode_changes(state.changes(cursor, settle=False), state, first):
                    await websocket.send_text(text)
                first = False
                # the next frame clock's tick (a slow page misses ticks: it skips frames, never
                # queues them); without a clock (tests), every period
                try:
                    await asyncio.wait_for(ticker["event"].wait(), 2 * period if app.state.clocked else period)
                except asyncio.TimeoutError:
                    pass
            await websocket.close(code=1001)  # going away: the view stops
        except (WebSocketDisconnect, ConnectionError, RuntimeError, asyncio.CancelledError):
            pass
        finally:
            clients.discard(websocket)

    app = Starlette(routes=[Route("/", index), Route("/view.js", script), Route("/healthz", health),
                            WebSocketRoute("/ws", ws)])
    app.state.clients = clients
    app.state.notify = notify
    app.state.clocked = False   # set once a frame clock calls notify
    return app


class WebServer:
    """uvicorn on its own thread, on a socket bound here (port 0: a free one; ``port`` tells)."""

    def __init__(self, state: ViewState, host: str = "127.0.0.1", port: int = 8080, rate: float = 12.0,
                 max_clients: int = 32):
        import uvicorn  # noqa: PLC0415

        self.sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.sock.bind((host, port))
        except OSError:
            self.sock.close()
            raise
        self.host, self.port = host, self.sock.getsockname()[1]
        self.stopping = threading.Event()
        self.app = make_app(state, rate, max_clients, self.stopping)
        self.server = uvicorn.Server(uvicorn.Config(self.app, log_level="warning", lifespan="off",
                                                    timeout_graceful_shutdown=1, ws_ping_interval=20,
                                                    # small JSON frames 20 times a second: compressing
                                                    # them costs more CPU than the bytes are worth
                                                    ws_per_message_deflate=False))
        self.thread: Optional[threading.Thread] = None

    def notify(self) -> None:
        """A frame is ready (the frame clock, after it decoded what arrived): pages send it now."""
        self.app.state.clocked = True
        self.app.state.notify()

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def start(self) -> "WebServer":
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]},
                                       name="zenloc-view-web", daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 10
        while not self.server.started and time.monotonic() < deadline and self.thread.is_alive():
            time.sleep(0.02)
        if not self.server.started:
            raise RuntimeError("the view's web server did not start")
        return self

    def close(self) -> None:
        self.stopping.set()
        if self.app.state.clients:
            time.sleep(0.2)  # the pages' loops see it and close their sockets
        self.server.should_exit = True
        if self.thread is not None:
            self.thread.join(5)
        self.sock.close()
