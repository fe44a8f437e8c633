"""The view's zenoh side: it follows the service like any client and never feeds it.

    subscribers (callbacks, on zenoh's threads; each only decodes and stores):
        zenloc/*/pose       PoseEstimate2D  -> ViewState.offer_pose (the newest per robot, its bytes)
        zenloc/*/tf         Transform2D     -> ViewState.set_tf
        zenloc/*/revision   MapRevision     -> ViewState.announce (the map changed)
    one thread, one query at a time:
        every status_every s: zenloc/status (counters, loop closer) and zenloc/*/pose (its
            answer time per robot: the pose-query latency the status table shows)
        a robot whose map revision is newer than the map held, at most once per
            map_min_interval s, and at most maps_per_s maps a second in all (the longest
            waiting first): zenloc/<robot>/map (png, grid or ply by its kind) and
            zenloc/<robot>/loops

Publishers of the service use DROP congestion control for poses, tfs and revisions, so a
slow view loses samples rather than holding the service up. Bad payloads are counted
(ViewState.bad_messages) and ignored.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Optional

import zenoh

from client.session import make_config
from proto import keys, wire
from proto.errors import ProtoError, ServiceUnavailable, ZenlocError
from proto.models import ErrorReply, LoopClosures2D, MapRevision, ServiceStatus, Transform2D
from proto.models import TraversabilityMap
from service.view.config import SourceConfig
from service.view.layers import cloud_layer, occupancy_layer, traversability_layer
from service.view.state import ViewState

__all__ = ["ZenohSource"]

log = logging.getLogger("zenloc.view")

#: the share of a robot's worker time its map queries may take at most (a map that takes 0.2 s
#: to make is asked for every 4 s at most)
MAP_SHARE = 0.05
#: a PoseEstimate2D is ~300 bytes; anything far bigger is not one
MAX_POSE_BYTES = 16 << 10
#: the map query a robot's sensor kind is asked with (what its pipeline can make)
MAP_FORMAT = {"laser2d": "png", "turntable": "grid", "sweep": "ply"}


def _robot_of(key: str) -> Optional[str]:
    try:
        return keys.parse(key).robot
    except ZenlocError:
        return None


class ZenohSource:
    """Open with ``start()`` (ServiceUnavailable if the session cannot be opened: a wrong login),
    ``close()`` in a finally. ``session``: use an open one instead (not closed here)."""

    def __init__(self, config: SourceConfig, state: ViewState, session: Optional[zenoh.Session] = None):
        self.config = config
        self.state = state
        self._session = session
        self._owns = session is None
        self._subs: list = []
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._next_fetch: dict[str, float] = {}   # robot -> when its map may be asked for again
        self.queries = 0          # queries sent (status, latency, maps, loops)
        self.map_queries = 0

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise ServiceUnavailable("the view's session is not open")
        return self._session

    def start(self) -> "ZenohSource":
        if self._session is None:
            z = self.config.zenoh
            try:
                self._session = zenoh.open(make_config(z))
            except zenoh.ZError as exc:
                where = ", ".join(z.listen + z.connect) or "no endpoints"
                raise ServiceUnavailable(f"cannot open zenoh session ({z.mode}; {where}): {exc}") from None
        s = self._session
        try:
            for key, handler in ((keys.POSE_QUERY_ALL, self._on_pose), (keys.TF_QUERY_ALL, self._on_tf),
                                 (keys.REVISION_ALL, self._on_revision)):
                self._subs.append(s.declare_subscriber(key, handler))
            self._thread = threading.Thread(target=self._run, name="zenloc-view-source", daemon=True)
            self._thread.start()
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(self.config.query_timeout + 2)
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)
        self._subs.clear()
        if self._owns and self._session is not None:
            try:
                self._session.close()
            except Exception:
                log.debug("session close failed", exc_info=True)
            self._session = None

    # -- subscribers (zenoh's threads: decode, store, return) ----------------------------------
    def _decode(self, sample: zenoh.Sample, expected):
        try:
            return _robot_of(str(sample.key_expr)), wire.decode(sample.payload.to_bytes(), expected=expected)
        except (ProtoError, ZenlocError):
            self.state.note_bad(str(sample.key_expr).rpartition("/")[2])
        except Exception:
            log.exception("unexpected error decoding %s", sample.key_expr)
        return None, None

    def _on_pose(self, sample: zenoh.Sample) -> None:
        """Only filed here (bytes): decoded once per frame by whoever reads it (ViewState)."""
        try:
            name = _robot_of(str(sample.key_expr))
            if name is None or len(sample.payload) > MAX_POSE_BYTES:
                self.state.note_bad("pose")
                return
            self.state.offer_pose(name, sample.payload.to_bytes(), time.time())
        except Exception:
            log.exception("unexpected error filing a pose from %s", sample.key_expr)

    def _on_tf(self, sample: zenoh.Sample) -> None:
        name, tf = self._decode(sample, Transform2D)
        if name is not None and tf is not None:
            self.state.set_tf(name, tf)

    def _on_revision(self, sample: zenoh.Sample) -> None:
        name, rev = self._decode(sample, MapRevision)
        if name is not None and rev is not None and rev.robot == name:
            self.state.announce(name, rev.revision, rev.kind)

    # -- the query thread ----------------------------------------------------------------------
    def _run(self) -> None:
        next_status = 0.0
        tokens, last = 1.0, time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                if now >= next_status:
                    next_status = now + self.config.status_every
                    self.poll_status()
                # a token bucket: at most maps_per_s map queries a second, all robots together
                rate = self.config.maps_per_s
                tokens = min(max(1.0, rate), tokens + (now - last) * rate)
                last = now
                for name, revision, kind in self.state.wanted_maps(now, self._next_fetch, 0.0):
                    if self._stop.is_set() or tokens < 1.0:
                        break
                    tokens -= 1.0
                    t0 = time.monotonic()
                    self.fetch_map(name, revision, kind)
                    took = time.monotonic() - t0
                    self.state.set_map_latency(name, took * 1e3)
                    # the map is made on the robot's worker, between two of its scans: a big map
                    # is asked for less often, so the view takes at most MAP_SHARE of that worker
                    self._next_fetch[name] = t0 + max(self.config.map_min_interval, took / MAP_SHARE)
            except Exception:  # a bug: keep following
                log.exception("view: unexpected error in the query thread")
            self._stop.wait(0.05)

    def _get(self, selector: str) -> list:
        """[(key, ok, payload bytes)] of every reply; [] when nobody answered."""
        self.queries += 1
        out = []
        try:
            for reply in self.session.get(selector, timeout=self.config.query_timeout):
                if reply.ok is not None:
                    out.append((str(reply.ok.key_expr), True, reply.ok.payload.to_bytes()))
                else:
                    out.append(("", False, reply.err.payload.to_bytes()))
        except zenoh.ZError as exc:
            log.debug("query %s failed: %s", selector, exc)
        return out

    def poll_status(self) -> None:
        """zenloc/status (every robot's counters), then zenloc/*/pose timed per reply."""
        for _, ok, data in self._get(keys.status()):
            if not ok:
                continue
            try:
                st = wire.decode(data, expected=ServiceStatus)
            except (ProtoError, ZenlocError):
                self.state.note_bad("status")
                continue
            self.state.connected = True
            self.state.set_status(st.robots, version=st.version)
            for r in st.robots:
                if r.scans_processed:  # it has a map: asked for once even before a revision (a late view)
                    self.state.announce(r.name, 0, None)
        t0 = time.perf_counter()
        self.queries += 1
        try:
            for reply in self.session.get(keys.POSE_QUERY_ALL, timeout=self.config.query_timeout):
                ms = (time.perf_counter() - t0) * 1e3
                if reply.ok is None:
                    continue
                name = _robot_of(str(reply.ok.key_expr))
                if name is not None:
                    self.state.set_pose_latency(name, ms)
        except zenoh.ZError as exc:
            log.debug("pose query failed: %s", exc)

    def fetch_map(self, name: str, revision: int, kind: str) -> None:
        """The robot's map in the format its kind makes, and its loop closures."""
        fmt = MAP_FORMAT.get(kind, "png")
        self.map_queries += 1
        replies = self._get(f"{keys.map(name)}?format={fmt}")
        if not replies:
            self.state.note_unanswered()
            return
        for _, ok, data in replies[:1]:
            if not ok:
                try:
                    err = wire.decode(data, expected=ErrorReply)
                except (ProtoError, ZenlocError):  # zenoh's own error: no answer in time
                    self.state.note_unanswered()
                    log.info("robot %s: its map query got no answer in %.0f s (%s); asked again later",
                             name, self.config.query_timeout, bytes(data[:80]))
                    return   # not marked fetched: asked again once its next_fetch passed
                log.debug("robot %s: no map (%s: %s)", name, err.code, err.message)
                self.state.mark_fetched(name, revision)  # an answer: not asked again before a new revision
                continue
            self.state.mark_fetched(name, revision)
            try:
                if fmt == "png":
                    layer = occupancy_layer(name, revision, data)
                elif fmt == "grid":
                    layer = traversability_layer(name, revision, wire.decode(data, expected=TraversabilityMap))
                else:
                    layer = cloud_layer(name, revision, data)
            except (ProtoError, ZenlocError) as exc:
                log.info("robot %s: map not shown: %s", name, exc)
                self.state.note_bad("map")
                continue
            self.state.set_map(layer)
        for _, ok, data in self._get(keys.loops(name))[:1]:
            if ok:
                try:
                    self.state.set_loops(name, wire.decode(data, expected=LoopClosures2D).segments)
                except (ProtoError, ZenlocError):
                    self.state.note_bad("loops")
