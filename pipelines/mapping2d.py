"""One robot's localization pipeline: the path of a scan from frontend to graph to fuser.

    odometry ──────────────────────────────► fuser.predict ──► published pose
    scan ─► frontend (local match) ─► graph (keyframes, loops) ─► fuser.correct

Transport-free on purpose: the zenoh layer hands it validated messages, the
offline benchmarks call it directly, and both see the same behaviour.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from proto.factors import RelativePoseFactor
from frontends.laser2d import FrontendResult, Laser2DConfig, Laser2DFrontend, odometry_covariance
from frontends.loop_closure import LoopConfig, LoopVerifier, NeighbourConfig, NeighbourMatcher, relative_submap
from frontends.scan2d import ScanPoints
from proto.se2 import adjoint, between, compose, inverse, tangent_to_world
from graph.fuser import FuserConfig, PoseFuser
from graph.loops import (ConsistencyConfig, LoopBook, LoopConsistency, LoopSearchConfig, loop_candidates,
                         nearest_rows, overlap_gate, search_window, tls_outliers)
from graph.pose_graph import GraphConfig, PoseGraph2D

from proto.errors import NotReady, TimeBackwards
from pipelines.history import PoseHistory


class PipelineConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    laser: Laser2DConfig = Laser2DConfig()
    graph: GraphConfig = GraphConfig()
    loop_search: LoopSearchConfig = LoopSearchConfig()
    loop: LoopConfig = LoopConfig()
    consistency: ConsistencyConfig = ConsistencyConfig()
    # Lu-Milios: each new keyframe also matched against the overlapping earlier ones
    neighbours: NeighbourConfig = NeighbourConfig()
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
    loop_batch: int = Field(5, ge=1, description="loops found go into the graph every n-th keyframe")
    anchor_sigma: tuple[float, float, float] = Field((0.01, 0.01, 0.005), description="keyframe noise in the fuser's corrections")


@dataclass(frozen=True)
class ScanOutcome:
    stamp: float
    pose: np.ndarray          # graph pose of the scan (map frame)
    covariance: np.ndarray
    keyframe: int | None      # key if this scan became a keyframe
    loops_accepted: int
    loops_rejected: int
    matched: bool
    processing_ms: float


@dataclass
class _KeyframeRecord:
    key: int
    scan: ScanPoints
    odom: np.ndarray


@dataclass(frozen=True)
class _Offset:
    relative: np.ndarray
    covariance: np.ndarray


_AT_KEYFRAME = _Offset(np.zeros(3), np.zeros((3, 3)))


class OdometryFusion:
    """Odometry moves the published pose: the fuser's prediction, per message.

    Shared by the mapping pipeline and the localization one (service/localization.py);
    the class using it owns ``fuser``, ``odometry``, ``fused`` (PoseHistory),
    ``_last_odom_stamp``, ``_last_scan_stamp``, ``odom_processed`` and ``_global_cov`` (the graph's part of the
    published covariance, map frame).
    """

    def _init_fusion(self, config: FuserConfig) -> None:
        """The fusion state every pipeline starts with."""
        self.fuser = PoseFuser(config)
        self.odometry = PoseHistory()
        self.fused = PoseHistory()
        self._global_cov = np.zeros((3, 3))
        self._last_scan_stamp = -np.inf
        self._last_odom_stamp = -np.inf
        self.odom_processed = 0

    def add_odometry(self, stamp: float, pose) -> tuple[np.ndarray, np.ndarray]:
        if stamp < self._last_odom_stamp:
            raise TimeBackwards(f"odometry stamp {stamp:.6f} is before the previous {self._last_odom_stamp:.6f}")
        self._last_odom_stamp = stamp
        pose = np.asarray(pose, float)
        self.odometry.append(stamp, pose)
        self.fuser.predict(pose, stamp)
        self.odom_processed += 1
        if self.fuser.initialized:
            self.fused.append(stamp, self.fuser.pose, self.published_covariance())
        return self.fuser.pose, self.published_covariance()

    def published_covariance(self) -> np.ndarray:
        """What a pose query reports: the graph's marginal of the anchor keyframe (carried to
        the last scan, map frame) plus the filter's local part (match and odometry since)."""
        return self.fuser.covariance + self._global_cov

    def odometry_at(self, stamp: float) -> np.ndarray | None:
        found = self.odometry.at(stamp)
        return None if found is None else found[0]

    def _place(self, anchor_pose, anchor_cov, result, odom_pose, stamp: float, correct: bool = True):
        """The scan's map pose from its anchor keyframe's, and its covariance (map frame): the
        anchor's marginal carried to the scan plus the scan's own match uncertainty. The
        fuser is corrected with the local part only: successive scans share the anchor's
        (global) error, so feeding the marginal each scan would count it many times over;
        the published covariance adds it back (``_global_cov``)."""
        pose = compose(anchor_pose, result.relative)
        Ainv = np.linalg.inv(adjoint(result.relative))
        B = tangent_to_world(pose[2])
        self._global_cov = B @ Ainv @ anchor_cov @ Ainv.T @ B.T
        world_cov = self._global_cov + B @ result.covariance @ B.T
        if correct:
            local_cov = B @ (result.covariance + np.diag(np.square(self.config.anchor_sigma))) @ B.T
            self.fuser.correct(pose, local_cov, odom_pose)
            if self.fuser.initialized and self.fuser.stamp is None:
                self.fuser.stamp = stamp
        return pose, world_cov

    def _place_keyframe(self, key: int, odom_pose, stamp: float):
        """_place for a scan that is a keyframe itself (sweeps, turntable scans): no offset."""
        return self._place(self.graph.pose(key), self.graph.marginal_covariance(key), _AT_KEYFRAME, odom_pose, stamp)

    def _scan_odometry(self, stamp: float, odom_pose) -> np.ndarray:
        """A scan's odometry pose (its own, or the stream's at its stamp); refuses time going back."""
        if stamp < self._last_scan_stamp:
            raise TimeBackwards(f"scan stamp {stamp:.6f} is before the previous {self._last_scan_stamp:.6f}")
        if odom_pose is None:
            odom_pose = self.odometry_at(stamp)
            if odom_pose is None:
                if not len(self.odometry):
                    raise NotReady("no odometry received yet; a scan needs odometry at its stamp")
                odom_pose = self.odometry.latest[1]  # newer than all odometry: hold the last
        return np.asarray(odom_pose, float)


class RobotPipeline(OdometryFusion):
    def __init__(self, name: str, config: PipelineConfig | None = None):
        self.name = name
        self.config = config or PipelineConfig()
        self.frontend = Laser2DFrontend(self.config.laser)
        self.graph = PoseGraph2D(self.config.graph)
        self.verifier = LoopVerifier(self.config.loop)
        self.consistency = LoopConsistency(self.config.consistency)
        self._init_fusion(self.config.fuser)
        self.keyframes: list[_KeyframeRecord] = []
        self._path_length: list[float] = []
        self._anchor_cov = np.zeros((3, 3))
        self.loops_accepted = 0
        self.loops_rejected = 0
        self.loop_log: list | None = None  # set to a list to record every verification
        # called with the pipeline after each scan, before add_scan returns (and so before the
        # scan is acknowledged): the durable store's hook (service/durable.py)
        self.journal: Callable[["RobotPipeline"], None] | None = None
        self.scans_processed = 0

    # -- scans: the local match, the graph, the loops, the correction ------------------------
    def add_scan(self, stamp: float, points: np.ndarray, odom_pose=None) -> ScanOutcome:
        t0 = time.perf_counter()
        odom_pose = self._scan_odometry(stamp, odom_pose)
        result = self.frontend.process(points, odom_pose, stamp)
        self._last_scan_stamp = stamp
        accepted = rejected = 0
        if result.new_keyframe is not None:
            accepted, rejected = self._insert_keyframe(result, odom_pose, stamp)
        self.graph.add_scan(stamp, result.anchor, result.relative)
        pose, world_cov = self._place(self.graph.pose(result.anchor), self._anchor_cov, result, odom_pose, stamp)
        self.scans_processed += 1
        if self.journal is not None:
            self.journal(self)
        return ScanOutcome(stamp, pose, world_cov, result.new_keyframe.key if result.new_keyframe else None,
                           accepted, rejected, result.match is not None,
                           (time.perf_counter() - t0) * 1e3)

    def _insert_keyframe(self, result: FrontendResult, odom_pose, stamp: float) -> tuple[int, int]:
        book = self.__dict__.get("_book")
        if book is None:   # the loop search's record and the Lu-Milios matcher, made on first use
            book = self._book = LoopBook()
            self._neighbours = NeighbourMatcher(self.config.neighbours)
            # a restored graph's keyframes: their marginals now (the loop gate's bound)
            book.marginals = [self.graph.marginal_covariance(k) for k in self.graph.keys]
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
            # The new keyframe's marginal before the update: its anchor's carried along the link.
            A = adjoint(inverse(result.factor.delta))
            cov = A @ self._anchor_cov @ A.T + result.factor.covariance
        else:
            initial = kf.local_pose
            step = 0.0
            cov = self._anchor_cov
        t0 = time.perf_counter()
        poses = np.vstack([self.graph.poses(fresh=False), initial])   # row len(keyframes): the new one
        if self.config.neighbours.enabled and result.factor is not None:
            # Lu-Milios: the new keyframe against the earlier ones its scan overlaps (the
            # anchor is linked by the chain factor already).
            for j in self._neighbours.candidates(poses, initial, len(self.keyframes)):
                rec = self.keyframes[j]
                f = self._neighbours.match(rec.key, rec.scan, kf.key, kf.scan, between(poses[j], initial))
                if f is not None:
                    # to an older keyframe, so for iSAM2 like a loop: batched with the loops
                    book.queued.append(f)
                    book.neighbour_factors += 1
        t1 = time.perf_counter()
        self.keyframes.append(_KeyframeRecord(kf.key, kf.scan, odom_pose.copy()))
        self._path_length.append((self._path_length[-1] if self._path_length else 0.0) + step)
        accepted = rejected = 0
        if len(self.keyframes) % self.config.loop_every == 0 and result.factor is not None:
            loops, rejected = self._close_loops(len(self.keyframes) - 1, poses, cov, stamp)
            book.queued.extend(loops)
            accepted = len(loops)
        t2, c2 = time.perf_counter(), time.thread_time()
        # One iSAM2 update for the keyframe, its chain link and, every loop_batch keyframes,
        # the loops and neighbour factors found since: each re-eliminates the Bayes tree from
        # its old end to the root, and several share most of that path (full Intel: backend
        # p99 60 ms with neighbours unbatched, see benchmarks/bench_backend.py).
        if book.queued and len(self.keyframes) % self.config.loop_batch == 0:
            factors.extend(book.queued)
            book.queued = []
        self.graph.add_keyframe(kf.key, stamp, initial, factors)
        self._anchor_cov = self.graph.marginal_covariance(kf.key)
        book.marginals.append(self._anchor_cov)
        cc = self.consistency.config
        if cc.audit_every and len(self.keyframes) % cc.audit_every == 0:
            err, loops = self.graph.residuals("loop")
            out = tls_outliers(err, loops, cc.audit_chi2)
            if out:
                self.graph.remove_factors(out, iterations=self.config.graph.loop_extra_updates)
                book.removed += len(out)
                self._anchor_cov = self.graph.marginal_covariance(kf.key)
        t3, c3 = time.perf_counter(), time.thread_time()
        book.neighbour_ms.append((t1 - t0) * 1e3)
        book.loop_ms.append((t2 - t1) * 1e3)
        book.backend_ms.append((t3 - t2) * 1e3)
        book.backend_cpu_ms.append((c3 - c2) * 1e3)   # the same, in this thread's CPU time
        return accepted, rejected

    def _close_loops(self, row: int, poses: np.ndarray, cov: np.ndarray, stamp: float) -> tuple[list, int]:
        """Loop factors for keyframe ``row`` (its pose poses[row], marginal cov; not in the
        graph yet) and the number of candidates rejected."""
        book = self._book
        cfg = self.config.loop_search
        path = np.asarray(self._path_length)
        current = self.keyframes[row]
        # (row, search window): None is the verifier's default (ICP, then correlative).
        plan: list[tuple[int, tuple[float, float] | None]] = [
            (j, None) for j in loop_candidates(poses, path, row, cfg)]
        end = row - cfg.min_separation
        if cfg.gate and end > 0:
            # Beside the radius: older keyframes the graph's uncertainty allows, and for each
            # the window the gate spans (a global search where it is wider than the default).
            radius_rows = [j for j, _ in plan]
            extra = nearest_rows(poses, row, end, cfg.gate_radius, cfg.gated_candidates, cfg.spacing, radius_rows)
            exact_left, wide_left = 1, 1     # joint marginals and global searches per keyframe
            for j in radius_rows + extra:
                rel = between(poses[j], poses[row])
                A = adjoint(inverse(rel))
                # Var(k - j) <= 2 (Var j + Var k): a bound from the marginals, no solve.
                rel_cov = 2.0 * (A @ book.marginals[j] @ A.T + cov)
                if j in extra and overlap_gate(rel, rel_cov, cfg.overlap) > cfg.gate_chi2:
                    continue
                wx, wt = search_window(rel_cov, cfg.gate_chi2)
                wide = wx > cfg.local_window_xy or wt > cfg.local_window_theta
                if wide and exact_left:
                    # The bound is loose: the graph's own relative covariance (iSAM2's joint
                    # marginal of j and the anchor, carried along the new link).
                    exact_left -= 1
                    prev = self.keyframes[row - 1]
                    B = adjoint(inverse(between(poses[row - 1], poses[row])))
                    rel_cov = B @ self.graph.relative_covariance(self.keyframes[j].key, prev.key) @ B.T \
                        + (cov - B @ book.marginals[row - 1] @ B.T)
                    if j in extra and overlap_gate(rel, rel_cov, cfg.overlap) > cfg.gate_chi2:
                        continue
                    wx, wt = search_window(rel_cov, cfg.gate_chi2)
                    wide = wx > cfg.local_window_xy or wt > cfg.local_window_theta
                elif wide:
                    wide = False     # only the graph's own covariance opens a wide window
                window = None
                if wide and wide_left:
                    wide_left -= 1
                    window = (min(max(wx, cfg.local_window_xy), cfg.global_window_xy),
                              min(max(wt, cfg.local_window_theta), cfg.global_window_theta))
                if j in extra:
                    plan.append((j, window))
                    book.gated += 1
                elif window is not None:
                    plan = [(i, window if i == j else w) for i, w in plan]
        if (path[row] - book.last_loop_path > cfg.global_after and row - book.last_global_row >= cfg.global_every
                and not any(w is not None for _, w in plan)):
            # Long without a loop: the drift may exceed what the default search reaches.
            pick = [j for j, _ in plan] or nearest_rows(poses, row, end, cfg.gate_radius, 1, cfg.spacing)
            if pick:
                window = (cfg.global_window_xy, cfg.global_window_theta)
                plan = [(i, w) for i, w in plan if i != pick[0]] + [(pick[0], window)]
        factors = []
        rejected = 0
        half = self.config.loop_submap_half
        expired_before = self.consistency.expired
        for j, window in plan:
            lo, hi = max(0, j - half), min(row - cfg.min_separation + 1, j + half + 1)
            neighbours = [(poses[i], self.keyframes[i].scan) for i in range(lo, max(hi, j + 1))]
            submap = relative_submap(poses[j], neighbours)
            guess = between(poses[j], poses[row])
            verdict = self.verifier.verify(self.keyframes[j].key, submap, current.key, current.scan, guess,
                                           window=window)
            book.verified += 1
            if window is not None:
                book.last_global_row = row
                if np.isfinite(verdict.score):   # ICP from the guess failed: the wide search ran
                    book.global_searches += 1
                    book.global_accepted += int(verdict.accepted)
            if verdict.accepted:
                factors.extend(self.consistency.offer(verdict.factor, poses, row))
            else:
                rejected += 1
            if self.loop_log is not None:
                self.loop_log.append((stamp, self.keyframes[j].key, current.key, guess, verdict))
        if factors:
            book.last_loop_path = float(path[row])
        rejected += self.consistency.expired - expired_before
        self.loops_accepted += len(factors)
        self.loops_rejected += rejected
        return factors, rejected

    def loop_report(self) -> dict:
        """Loop closures so far: accepted (factors in the graph), rejected (failed verification
        or expired unconfirmed), pending (awaiting confirmation), and precision: the fraction
        of loop factors the current solution violates by no more than 20 cm and 1 deg (None
        without loops). Computing it refreshes the estimate (O(keyframes))."""
        book = self.__dict__.get("_book") or LoopBook()
        trans, rot, _ = self.graph.violations("loop")
        ok = (trans <= 0.20) & (rot <= np.radians(1.0))
        return {
            "accepted": self.loops_accepted,
            "rejected": self.loops_rejected + book.removed,
            "pending": len(self.consistency.pending),
            "precision": float(ok.mean()) if len(ok) else None,
            "violated": int((~ok).sum()),
            "in_graph": len(trans),
            "queued": sum(f.kind == "loop" for f in book.queued),   # accepted, waiting for the next batched update
            "removed": book.removed,             # taken out again by the periodic TLS check
            "verified": book.verified,
            "gated": book.gated,
            "global_searches": book.global_searches,
            "global_accepted": book.global_accepted,
            "neighbour_factors": book.neighbour_factors,
        }

    # -- queries ----------------------------------------------------------------------------
    def latest_pose(self) -> tuple[float, np.ndarray, np.ndarray]:
        if not self.fuser.initialized or not len(self.fused):
            raise NotReady(f"robot {self.name!r} has no pose yet (needs odometry and a first scan)")
        stamp, pose, cov = self.fused.latest
        return stamp, pose, cov

    def pose_at(self, stamp: float) -> tuple[np.ndarray, np.ndarray]:
        found = self.fused.at(stamp)
        if found is None:
            raise NotReady(f"no pose at {stamp:.6f}: outside the buffered span")
        return found

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        return self.graph.trajectory()
