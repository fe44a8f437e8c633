"""2D laser mapping: the path of one scan from frontend to graph to fuser.

    odometry ──────────────────────────────────────────────────► fuser.predict ──► published pose
    scan ─► frontend (local match, keyframes) ─► graph: chain factor, Lu-Milios neighbours,
            loop closer (graph/loop_closer.py) ─► iSAM2 ─► fuser.correct

Transport-free on purpose: the service hands it validated messages (``add``), the offline
benchmarks call ``add_scan`` with points directly, and both see the same behaviour. Durable
through ``snapshot`` / ``restore`` / ``changes`` (what each scan added, for the store).
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, replace

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from frontends.laser2d import FrontendResult, Laser2DConfig, Laser2DFrontend, odometry_covariance
from frontends.loop_closure import LoopConfig, LoopVerifier, NeighbourConfig, NeighbourMatcher, relative_submap
from frontends.place import PlaceConfig, PlaceRecognizer
from frontends.scan2d import ScanPoints, make_scan_points, scan_message_points
from graph.fuser import FuserConfig
from graph.loop_closer import LoopCloser
from graph.loops import ConsistencyConfig, LoopSearchConfig
from graph.pose_graph import GraphConfig, PoseGraph2D
from maps.occupancy import OccupancyGrid
from pipelines.contract import Capability, Counters, Outcome
from pipelines.fusion import OdometryFusion
from pipelines.records import KeyframeRow, ScanBatch, ScanRow, StoredMap, map_occupancy
from proto.errors import GraphFailed, NotReady, ZenlocError
from proto.factors import RelativePoseFactor
from proto.models import LaserScan2D
from proto.se2 import between, compose

__all__ = ["PipelineConfig", "LaserMapping"]

log = logging.getLogger("zenloc.pipeline")


class PipelineConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    laser: Laser2DConfig = Laser2DConfig()
    graph: GraphConfig = GraphConfig()
    loop_search: LoopSearchConfig = LoopSearchConfig()
    loop: LoopConfig = LoopConfig()
    consistency: ConsistencyConfig = ConsistencyConfig()
    # Lu-Milios: each new keyframe also matched against the overlapping earlier ones
    neighbours: NeighbourConfig = NeighbourConfig()
    # Place recognition: a descriptor per keyframe, older keyframes anywhere in the map that
    # look alike handed to the loop closer with a heading hypothesis (loop_search.place*).
    place: PlaceConfig = PlaceConfig()
    fuser: FuserConfig = FuserConfig()
    odometry_sigma: tuple[float, float] = Field((0.1, 0.1), description="odometry factor noise per m / per rad")
    # The local matcher already uses odometry as its prior, so a second odometry
    # factor beside each scan factor counts it twice, and a biased odometry (Intel's
    # rotation) then bends the graph: on Intel's first 400 s the relation error was
    # 0.143 m with both, 0.014 m without. Unmatched scans still get odometry factors.
    odometry_factors: bool = False
    # A wider submap gives the correlative search more to hold on to (full Intel:
    # 0.0188 ± 0.0438 m with 4 each side, 0.0145 ± 0.0123 m with 8; FR079 unchanged).
    loop_submap_half: int = Field(8, ge=0, description="keyframes each side of a loop candidate in its submap")
    loop_every: int = Field(1, ge=1, description="search loops at every n-th keyframe")
    # A keyframe whose search just closed a loop has its place in the map fixed: the next one
    # (a chain link away, 0.25 m or 0.17 rad) learns little more from a search of its own, which
    # costs as much as the rest of its scan's processing. While no loop is found, every keyframe
    # searches (a return to a known place is caught at its first keyframe). Full logs, offline:
    # Intel 0.0141 m with 0, 0.0140 m with 1; FR079 0.0299 m with 0, 0.0298 m with 1
    # (docs/benchmarks.md, "Where the time goes").
    loop_rest: int = Field(1, ge=0, description="keyframes without a search after one that closed a loop")
    loop_batch: int = Field(5, ge=1, description="loops found go into the graph every n-th keyframe")
    # The loop search can run off the scan path (``LaserMapping.background``, set by a service
    # worker): a keyframe's scan is then answered once its chain link (and the Lu-Milios links)
    # are in the graph, and its search waits in a queue the worker works off when no message
    # waits (run_deferred). Its loops join the graph with the next batch, as they do otherwise.
    # When the searches fall more than loop_lag keyframes behind, the scan that makes the next
    # keyframe does the oldest on its own path: the queue never grows without bound. Without
    # ``background`` (offline drivers, tests) each search runs right after its keyframe's update.
    loop_lag: int = Field(8, ge=0, description="keyframes the loop search may fall behind in the background")
    anchor_sigma: tuple[float, float, float] = Field((0.01, 0.01, 0.005), description="keyframe noise in the fuser's corrections")


@dataclass
class _KeyframeRecord:
    key: int
    scan: ScanPoints
    odom: np.ndarray


@dataclass
class _Written:
    """How much of the pipeline a store holds already (``changes`` writes the rest)."""

    keyframes: int = 0
    factors: int = 0
    removed: int = 0
    queued: tuple = ()


class LaserMapping(OdometryFusion):
    """A robot mapping with one 2D laser (and odometry)."""

    kind = "laser2d"
    capabilities = frozenset({Capability.MAP_FILE, Capability.OCCUPANCY, Capability.DURABLE})

    def __init__(self, name: str, config: PipelineConfig | None = None):
        self.name = name
        self.config = config or PipelineConfig()
        self.frontend = Laser2DFrontend(self.config.laser)
        self.graph = PoseGraph2D(self.config.graph)
        self.verifier = LoopVerifier(self.config.loop)
        self.neighbours = NeighbourMatcher(self.config.neighbours)
        self.places = PlaceRecognizer(self.config.place, self.config.laser.max_range)
        self.loops = LoopCloser(self.config.loop_search, self.config.consistency, batch=self.config.loop_batch,
                                extra_updates=self.config.graph.loop_extra_updates)
        self._init_fusion(self.config.fuser)
        self.keyframes: list[_KeyframeRecord] = []
        self._anchor_cov = np.zeros((3, 3))
        self._loop_row = -(1 << 30)    # keyframe row whose search last closed a loop (loop_rest)
        #: keyframes whose loop search is still to do: (row, stamp, place descriptor or None)
        self._deferred: deque = deque()
        self.failed_searches = 0       # deferred searches that raised (rolled back, logged)
        #: True: loop searches wait for run_deferred (up to loop_lag keyframes); False: each runs
        #: in the scan that made its keyframe, right after the keyframe's graph update
        self.background = False
        self.scans_processed = 0
        self._written = _Written()
        self.failed_scans = 0          # scans refused because a step failed (rolled back)
        self._report_key: tuple | None = None
        self._report: dict = {}

    @property
    def loops_accepted(self) -> int:
        return self.loops.accepted

    @property
    def loops_rejected(self) -> int:
        return self.loops.rejected

    # -- scans: the local match, the graph, the loops, the correction ------------------------
    def add(self, msg: LaserScan2D) -> Outcome:
        """One LaserScan2D: its ranges as points in base_link (through its mount), then add_scan."""
        if not len(self.places):
            # the place descriptor's outer ring: what this sensor can see (set before the first keyframe)
            self.places.max_range = min(float(msg.range_max), self.config.laser.max_range)
        points, odom = scan_message_points(msg, self.config.laser.max_range)
        return replace(self.add_scan(msg.stamp, points, odom), fused=self.fused_pose())

    def add_scan(self, stamp: float, points: np.ndarray, odom_pose=None) -> Outcome:
        """One scan, as one transaction: if any step fails (a graph update iSAM2 cannot solve),
        the pipeline is put back as it was before the scan, the scan is refused (GraphFailed)
        and the robot goes on with the next one."""
        mark = self._checkpoint()
        try:
            return self._add_scan(stamp, points, odom_pose)
        except BaseException as exc:
            rebuilt = self._rollback(mark)
            if isinstance(exc, ZenlocError) or not isinstance(exc, Exception):
                raise
            self.failed_scans += 1
            log.error("robot %s: scan %.6f could not be added (%s: %s); the robot is as it was before it%s",
                      self.name, stamp, type(exc).__name__, exc, " (graph rebuilt)" if rebuilt else "")
            raise GraphFailed(f"scan {stamp:.6f} could not be added to the map ({type(exc).__name__}: {exc}); "
                              "the robot is as it was before this scan") from exc

    def _checkpoint(self) -> tuple:
        return (self.frontend.checkpoint(), self.graph.checkpoint(), self.loops.checkpoint(),
                len(self.keyframes), self.neighbours.tried, self.neighbours.accepted, self._anchor_cov,
                self._global_cov, self._last_scan_stamp, self.scans_processed, self.fuser.state(), self._loop_row, tuple(self._deferred))

    def _rollback(self, mark: tuple) -> bool:
        """Back to ``mark``; True if the graph had to be rebuilt."""
        fe, graph, loops, n_kf, self.neighbours.tried, self.neighbours.accepted, self._anchor_cov, \
            self._global_cov, self._last_scan_stamp, self.scans_processed, fuser, self._loop_row, deferred = mark
        self._deferred = deque(deferred)
        self.fuser.set_state(fuser)
        self.frontend.rollback(fe)
        self.loops.rollback(loops)
        del self.keyframes[n_kf:]
        self.places.truncate(n_kf)
        return self.graph.rollback(graph)

    def _add_scan(self, stamp: float, points: np.ndarray, odom_pose=None) -> Outcome:
        t0 = time.perf_counter()
        odom_pose = self._scan_odometry(stamp, odom_pose)
        result = self.frontend.process(points, odom_pose, stamp)
        self._last_scan_stamp = stamp
        accepted = rejected = 0
        if result.new_keyframe is not None:
            self._insert_keyframe(result, odom_pose, stamp)
            over = len(self._deferred) - (self.config.loop_lag if self.background else 0)
            if over > 0:
                accepted, rejected = self.run_deferred(over)
        self.graph.add_scan(stamp, result.anchor, result.relative)
        pose, world_cov = self._place(self.graph.pose(result.anchor), self._anchor_cov, result, odom_pose, stamp)
        self.scans_processed += 1
        return Outcome(stamp, pose, world_cov, result.new_keyframe.key if result.new_keyframe else None,
                       accepted, rejected, result.match is not None, (time.perf_counter() - t0) * 1e3)

    def _insert_keyframe(self, result: FrontendResult, odom_pose, stamp: float) -> None:
        book = self.loops.book
        kf = result.new_keyframe
        factors: list[RelativePoseFactor] = []
        if result.factor is not None:
            prev = self.keyframes[-1]
            initial = compose(self.graph.pose(prev.key), result.factor.delta)
            factors.append(result.factor)
            if self.config.odometry_factors:
                delta = between(prev.odom, odom_pose)
                factors.append(RelativePoseFactor(prev.key, kf.key, delta,
                                                  odometry_covariance(delta, *self.config.odometry_sigma),
                                                  "odometry", source="odometry"))
            step = float(np.hypot(*result.factor.delta[:2]))
        else:
            initial = kf.local_pose
            step = 0.0
        t0 = time.perf_counter()
        poses = np.vstack([self.graph.poses(fresh=False), initial])   # row len(keyframes): the new one
        if self.config.neighbours.enabled and result.factor is not None:
            # Lu-Milios: the new keyframe against the earlier ones its scan overlaps (the
            # anchor is linked by the chain factor already).
            for j in self.neighbours.candidates(poses, initial, len(self.keyframes)):
                rec = self.keyframes[j]
                f = self.neighbours.match(rec.key, rec.scan, kf.key, kf.scan, between(poses[j], initial))
                if f is not None:
                    # to an older keyframe, so for iSAM2 like a loop: batched with the loops
                    self.loops.queue(f, neighbour=True)
        t1 = time.perf_counter()
        self.keyframes.append(_KeyframeRecord(kf.key, kf.scan, odom_pose.copy()))
        self.loops.add_keyframe_path(step)
        n = len(self.keyframes)
        d = None
        if self.config.place.enabled:
            # the descriptor, once per keyframe (its row is the keyframe's); the search asks for
            # the places it looks like when it runs
            d = self.places.describe(kf.scan.points)
            self.places.add(d)
        t1b, c2 = time.perf_counter(), time.thread_time()
        factors.extend(self.loops.take_batch(n))
        self.graph.add_keyframe(kf.key, stamp, initial, factors)
        self._anchor_cov = self.loops.after_update(self.graph, kf.key, n)
        t3, c3 = time.perf_counter(), time.thread_time()
        if n % self.config.loop_every == 0 and result.factor is not None:
            self._deferred.append((n - 1, stamp, d))
        book.neighbour_ms.append((t1 - t0) * 1e3)
        book.place_ms.append((t1b - t1) * 1e3)
        book.backend_ms.append((t3 - t1b) * 1e3)
        book.backend_cpu_ms.append((c3 - c2) * 1e3)   # the same, in this thread's CPU time

    # -- the loop search, off the scan path ----------------------------------------------------
    @property
    def deferred(self) -> int:
        """Keyframes whose loop search is still to do."""
        return len(self._deferred)

    def run_deferred(self, limit: int | None = None) -> tuple[int, int]:
        """Do up to ``limit`` (all: None) waiting loop searches, oldest first; returns the loops
        (accepted, rejected). A search that raises is undone, logged and dropped: the map is as
        it was, only that keyframe's loop chance is lost."""
        accepted = rejected = 0
        done = 0
        while self._deferred and (limit is None or done < limit):
            a, r = self._search(self._deferred.popleft())
            accepted, rejected, done = accepted + a, rejected + r, done + 1
        return accepted, rejected

    def _search(self, item: tuple) -> tuple[int, int]:
        """The loop search of keyframe ``row`` against the graph's estimate now."""
        row, stamp, d = item
        if row - self._loop_row <= self.config.loop_rest:
            return 0, 0
        mark = (self.loops.checkpoint(), self._loop_row)
        t0 = time.perf_counter()
        try:
            n = row + 1
            poses = self.graph.poses(fresh=False)[:n]
            cov = self.loops.book.marginals[row]
            places = []
            if d is not None and self.loops.wants_places(row):
                places = self.places.query(d, n - self.loops.config.min_separation)
            loops, rejected = self.loops.close(row, poses, cov, self.graph, [r.key for r in self.keyframes[:n]],
                                               self._verifier(row, poses), stamp, places)
        except Exception as exc:
            self.loops.rollback(mark[0])
            self._loop_row = mark[1]
            self.failed_searches += 1
            log.error("robot %s: the loop search of keyframe %d failed (%s: %s); it is skipped",
                      self.name, row, type(exc).__name__, exc)
            return 0, 0
        if loops:
            self._loop_row = row
        self.loops.book.loop_ms.append((time.perf_counter() - t0) * 1e3)
        return len(loops), rejected

    def _verifier(self, row: int, poses: np.ndarray):
        """The loop closer's verify(j, guess, window, strict, hypothesis): keyframe ``row``'s scan against a submap
        of the keyframes around row j (up to ``loop_submap_half`` each side, none of the
        recent ones), with the frontend's loop verifier."""
        half = self.config.loop_submap_half
        end = row - self.loops.config.min_separation + 1
        current = self.keyframes[row]

        def verify(j: int, guess, window, strict: bool = False, hypothesis: bool = False):
            lo, hi = max(0, j - half), min(end, j + half + 1)
            hi = max(hi, j + 1)
            neighbours = [(poses[i], self.keyframes[i].scan) for i in range(lo, hi)]
            # the same keyframes at the same poses are the same submap (kept by the verifier)
            key = (j, lo, hi, poses[lo:hi].tobytes())
            return self.verifier.verify(self.keyframes[j].key, relative_submap(poses[j], neighbours),
                                        current.key, current.scan, guess, window=window, strict=strict,
                                        icp_first=not hypothesis, submap_key=key)

        return verify

    def loop_report(self) -> dict:
        """The loop closer's record (graph/loop_closer.py: LoopCloser.report)."""
        return self.loops.report(self.graph)

    # -- status and queries ------------------------------------------------------------------
    def counters(self) -> Counters:
        """Loop precision is refreshed when the loops change, or every 200 scans: it re-reads the
        whole estimate."""
        key = (self.loops_accepted, self.scans_processed // 200)
        if self._report_key != key:
            self._report_key = key
            self._report = self.loop_report()
        r = self._report
        return Counters(scans_processed=self.scans_processed, keyframes=len(self.graph),
                        loops_accepted=self.loops_accepted, loops_rejected=self.loops_rejected,
                        last_scan_stamp=self.last_scan_stamp(), loops_pending=int(r.get("pending", 0)),
                        loop_precision=r.get("precision"), loops_violated=int(r.get("violated", 0)))

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        return self.graph.trajectory()

    def loop_segments(self) -> np.ndarray:
        """The accepted loop closures in the graph as (K, 4) map-frame segments."""
        return self.graph.loop_segments()

    def occupancy(self) -> OccupancyGrid:
        """The occupancy grid of its keyframe scans at the graph's poses."""
        if not len(self.graph):
            raise NotReady(f"robot {self.name!r} has no keyframes yet")
        return map_occupancy(self.snapshot())

    # -- durability: snapshot, restore, what a scan added -------------------------------------
    def snapshot(self) -> StoredMap:
        """The whole map (final estimates) as a StoredMap: what map save writes."""
        if not len(self.graph):
            raise NotReady(f"robot {self.name!r} has no keyframes yet")
        g, fe = self.graph, self.frontend
        poses = g.poses()
        local = {k.key: k.local_pose for k in fe.keyframes}
        kfs = [KeyframeRow(r.key, g.stamps[r.key], poses[i], local.get(r.key, poses[i]), r.odom, r.scan.points)
               for i, r in enumerate(self.keyframes)]
        s = g.scans
        zero = np.zeros(3)
        scans = [ScanRow(s.stamps[i], s.anchors[i], s.relative[i], zero, zero) for i in range(len(s))]
        removed = {id(f) for f in g.removed}
        return StoredMap(self.name, kfs, [f for f in g.factors if id(f) not in removed], scans,
                         {"loops_accepted": self.loops_accepted, "loops_rejected": self.loops_rejected,
                          "place_range": self.places.max_range, "frozen": True})

    def changes(self) -> ScanBatch:
        """What the last scan added since the previous call (its row, new keyframes, new and
        removed factors, the loop queue when it changed): one store transaction."""
        w = self._written
        g, fe = self.graph, self.frontend
        local = {k.key: k.local_pose for k in fe.keyframes}
        new_kfs = [KeyframeRow(r.key, g.stamps[r.key], g.pose(r.key), local[r.key], r.odom, r.scan.points)
                   for r in self.keyframes[w.keyframes:]]
        s = g.scans
        i = len(s) - 1
        row = ScanRow(s.stamps[i], s.anchors[i], s.relative[i], fe._last_local, fe._last_odom)
        # factors are append-only in the graph (removed ones stay listed), so a position is an id
        removed = [_position(g.factors, f) for f in g.removed[w.removed:]]
        queue = list(self.loops.book.queued)
        queued = tuple(id(f) for f in queue)
        batch = ScanBatch(row, new_kfs, g.factors[w.factors:], w.factors, removed,
                          {"loops_accepted": self.loops_accepted, "loops_rejected": self.loops_rejected,
                           "place_range": self.places.max_range},
                          queue if queued != w.queued else None)
        self._written = _Written(len(self.keyframes), len(g.factors), len(g.removed), queued)
        return batch

    def restore(self, stored: StoredMap) -> None:
        """Put this fresh pipeline in the state the stored robot was in after its last scan: the
        graph by one batch solve from the stored estimates, the frontend from its last
        keyframes and the last scan's local pose, so the next scan continues the same local map."""
        if not stored.keyframes:
            return
        kfs = stored.keyframes
        keys = [k.key for k in kfs]
        self.graph.restore(keys, [k.stamp for k in kfs], stored.poses(), stored.factors, stored.removed)
        for s in stored.scans:
            self.graph.add_scan(s.stamp, s.anchor, s.relative)
        laser = self.config.laser
        self.keyframes = [_KeyframeRecord(k.key, make_scan_points(k.points, laser.normal_neighbours,
                                                                  laser.normal_radius), k.odom.copy())
                          for k in kfs]
        self.places.max_range = float(stored.meta.get("place_range", self.places.max_range))
        if self.config.place.enabled:
            for r in self.keyframes:
                self.places.add(self.places.describe(r.scan.points))
        last = stored.scans[-1]
        self.frontend.restore([(k.key, k.stamp, k.local_pose, k.points) for k in kfs],
                              keys[-1] + 1, last.local_pose, last.odom)
        self._anchor_cov = self.graph.marginal_covariance(keys[-1])
        self.loops.restore(self.graph, stored.queued)   # the stored queue, the marginals, the path
        self.loops.accepted = int(stored.meta.get("loops_accepted", 0))
        self.loops.rejected = int(stored.meta.get("loops_rejected", 0))
        self._last_scan_stamp = last.stamp
        self.scans_processed = len(stored.scans)
        g = self.graph
        self._written = _Written(len(self.keyframes), len(g.factors), len(g.removed),
                                 tuple(id(f) for f in self.loops.book.queued))


def _position(factors: list, f) -> int:
    """Index of ``f`` (by identity) in ``factors``; removals are rare, a scan is fine."""
    for i in range(len(factors) - 1, -1, -1):
        if factors[i] is f:
            return i
    raise ValueError("a removed factor that the graph never held")
