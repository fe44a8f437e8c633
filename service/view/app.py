"""The view and the recorder, wired: a ZenohSource fills a ViewState; the web page, the Foxglove
WebSocket server and the MCAP recorder each read it at their frame rate.

    with ViewProcess(ViewConfig(...)) as view:      # zenloc view
        print(view.url, view.foxglove_port); view.wait(stop_event)
    with Recorder(RecordConfig(...), "out.mcap") as rec:   # zenloc record
        rec.wait(stop_event)
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Optional

from proto.errors import DataError
from service.view.config import RecordConfig, ViewConfig
from service.view.source import ZenohSource
from service.view.state import Cursor, ViewState

__all__ = ["FrameLoop", "ViewProcess", "Recorder"]

log = logging.getLogger("zenloc.view")


class FrameLoop:
    """Every 1/rate s, what changed in ``state`` since the last frame goes to ``publish`` (None:
    only decode what arrived, for the pages)."""

    def __init__(self, state: ViewState, publish, rate: float, name: str, after=None):
        self.state, self.publish, self.period = state, publish, 1.0 / rate
        self.after = after  # called after each frame (the pages' tick)
        self.cursor = Cursor()
        self.frames = 0
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> "FrameLoop":
        self.thread.start()
        return self

    def _run(self) -> None:
        next_at = time.monotonic()
        while not self._stop.is_set():
            try:
                self.flush()
            except Exception:
                log.exception("view: a frame failed")
            next_at += self.period
            delay = next_at - time.monotonic()
            if delay < -self.period:
                next_at, delay = time.monotonic(), 0.0
            self._stop.wait(max(0.0, delay))

    def flush(self) -> None:
        ch = self.state.changes(self.cursor)  # settles: decodes what arrived, for every consumer
        if ch and self.publish is not None:
            self.publish(ch)
        self.frames += 1
        if self.after is not None:
            self.after()

    def close(self) -> None:
        self._stop.set()
        if self.thread.is_alive():
            self.thread.join(5)


def _state(config) -> ViewState:
    s = config.source
    return ViewState(trail=s.trail, trail_step=s.trail_step, max_robots=s.max_robots)


class _Started:
    """A context manager over start() / close(): a start that fails half way is closed."""

    def start(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self):
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ViewProcess(_Started):
    """``zenloc view``: the page on ``url``, Foxglove on ``foxglove_port`` (None: off)."""

    def __init__(self, config: ViewConfig, session=None):
        self.config = config
        self.state = _state(config)
        self.source = ZenohSource(config.source, self.state, session=session)
        self.web = None
        self.foxglove_server = None
        self.channels = None
        self.loop: Optional[FrameLoop] = None

    @property
    def url(self) -> str:
        return self.web.url

    @property
    def foxglove_port(self) -> Optional[int]:
        return None if self.foxglove_server is None else self.foxglove_server.port

    def start(self) -> None:
        from service.view.web import WebServer  # noqa: PLC0415

        self.source.start()   # first: a wrong login fails here, before anything listens
        c = self.config
        if c.foxglove_port is not None:  # before the page: once the page answers, everything does
            import foxglove  # noqa: PLC0415

            from service.view.foxglove_bridge import FoxgloveChannels  # noqa: PLC0415

            ctx = foxglove.Context()
            self.foxglove_server = foxglove.start_server(name="zenloc", host=c.host, port=c.foxglove_port,
                                                         context=ctx)
            self.channels = FoxgloveChannels(ctx, self.state, skip_unwatched=True)
        self.web = WebServer(self.state, c.host, c.port, c.rate, c.max_clients)
        # the frame clock: decodes what arrived once per frame, feeds Foxglove, then tells the
        # pages to send what it decoded
        self.loop = FrameLoop(self.state, self.channels.publish if self.channels else None, c.rate,
                              "zenloc-view-frames", after=self.web.notify).start()
        self.web.start()
        log.info("zenloc view on %s%s", self.web.url,
                 f", Foxglove on ws://{c.host}:{self.foxglove_port}" if self.foxglove_server else "")

    def wait(self, stop: threading.Event) -> None:
        stop.wait()

    def close(self) -> None:
        for step in (lambda: self.loop and self.loop.close(), lambda: self.web and self.web.close(),
                     lambda: self.foxglove_server and self.foxglove_server.stop(),
                     lambda: self.channels and self.channels.close(), self.source.close):
            try:
                step()
            except Exception:
                log.debug("view: close step failed", exc_info=True)


class Recorder(_Started):
    """``zenloc record OUT.mcap``: the Foxglove channels (the same as the view's) into an MCAP
    file; ``counts`` the messages written per topic."""

    def __init__(self, config: RecordConfig, path: str | Path, session=None):
        self.config = config
        self.path = Path(path)
        self.state = _state(config)
        self.source = ZenohSource(config.source, self.state, session=session)
        self.writer = None
        self.channels = None
        self.loop: Optional[FrameLoop] = None

    @property
    def counts(self) -> dict[str, int]:
        return dict(self.channels.counts) if self.channels is not None else {}

    def start(self) -> None:
        import foxglove  # noqa: PLC0415

        from service.view.foxglove_bridge import FoxgloveChannels  # noqa: PLC0415

        self.source.start()
        ctx = foxglove.Context()
        try:
            self.writer = foxglove.open_mcap(str(self.path), allow_overwrite=True, context=ctx)
        except Exception as exc:
            raise DataError(f"cannot write {self.path}: {exc}") from None
        self.channels = FoxgloveChannels(ctx, self.state, skip_unwatched=False)
        self.loop = FrameLoop(self.state, self.channels.publish, self.config.rate, "zenloc-record").start()
        log.info("recording to %s", self.path)

    def wait(self, stop: threading.Event) -> None:
        stop.wait()

    def close(self) -> None:
        """Stop following, write the last frame, close the file."""
        if self.loop is not None:
            self.loop.close()
        self.source.close()
        if self.loop is not None:
            try:
                self.loop.flush()
            except Exception:
                log.exception("record: the last frame failed")
        if self.writer is not None:
            self.writer.close()
            self.writer = None
