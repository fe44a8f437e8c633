"""The loop closer: which older keyframes a new one may close a loop with, how wide to search
each, what the verified loops are worth, and when they go into the graph.

    new keyframe (pose, marginal) ─► plan: candidates (drift radius, covariance gate) and a
        search window each (from the graph's own relative covariance; a global search when
        the robot went long without a loop, if place recognition is off), and, when the robot
        went place_after metres without a loop, place hypotheses from anywhere in the map
        (the pipeline's descriptors): those the graph does not already put near are searched
        around the hypothesis (k near j at its heading); inside the joint marginal's gate as
        any loop, beyond it (a drift the covariances do not know of) only when alike enough,
        seen from two keyframes in a row, matched strictly, and confirmed by a second loop
        from further along the path
    ─► verify(j, guess, window): the frontend's matcher (given by the pipeline; graph/ knows
        no scans) ─► consistency: a large correction waits for a second, agreeing loop
    ─► queued ─► batch(): into the graph every ``batch`` keyframes
    ─► after_update(): the keyframe's marginal kept (the next gates' bound); every
        ``audit_every`` keyframes a truncated-least-squares check takes out loops the
        optimum disagrees with

Cartographer's constraint builder is the model: the global side decides what to match
and what a match is worth, the local side matches.
"""

from __future__ import annotations

import time
from typing import Callable, Optional, Protocol, Sequence

import numpy as np

from graph.loops import (ConsistencyConfig, LoopBook, LoopConsistency, LoopSearchConfig, loop_candidates,
                         nearest_rows, overlap_gate, place_gate, search_window, tls_outliers)
from graph.pose_graph import PoseGraph2D
from proto.factors import RelativePoseFactor
from proto.se2 import adjoint, between, compose, inverse

__all__ = ["LoopCloser", "Verdict", "Verify"]

Window = Optional[tuple[float, float]]


class Verdict(Protocol):
    """What a verification says (frontends.loop_closure.LoopVerdict is one)."""

    accepted: bool
    factor: Optional[RelativePoseFactor]
    score: float


#: verify(row_j, guess (pose of the new keyframe in j's frame), window, strict, hypothesis) ->
#: Verdict; ``window`` (m, rad) asks for a search that wide around the guess, None for the
#: matcher's default; ``strict``: a hypothesis the graph's covariance excluded, held to a
#: stricter match; ``hypothesis``: the guess is a place hypothesis, not the graph's estimate
Verify = Callable[[int, np.ndarray, Window, bool, bool], Verdict]


class Place(Protocol):
    """A place-recognition hypothesis (frontends.place.PlaceMatch is one): older keyframe
    ``row`` looks like the new one, which would be at ``heading`` (rad) in its frame, to
    within ``heading_window``."""

    row: int
    heading: float
    heading_window: float
    similarity: float


class LoopCloser:
    """One robot's loop search and its record (``book``); rows are keyframe indices."""

    def __init__(self, search: LoopSearchConfig, consistency: ConsistencyConfig, *, batch: int = 5,
                 extra_updates: int = 2):
        self.config = search
        self.consistency = LoopConsistency(consistency)
        self.batch_every = batch
        self.extra_updates = extra_updates
        self.book = LoopBook()
        self.path: list[float] = []      # path length travelled at each keyframe (m)
        self.accepted = 0
        self.rejected = 0
        self.log: list | None = None      # set to a list to record every verification
        self._place_memory: list = []     # (row, implied map pose) of recent place hypotheses beyond the gate

    # -- state kept per keyframe ------------------------------------------------------------------
    def add_keyframe_path(self, step: float) -> None:
        self.path.append((self.path[-1] if self.path else 0.0) + step)

    def queue(self, factor: RelativePoseFactor, neighbour: bool = False) -> None:
        """An accepted factor to an older keyframe (a loop, a Lu-Milios link): it joins the graph
        with the next batch."""
        self.book.queued.append(factor)
        if neighbour:
            self.book.neighbour_factors += 1

    def take_batch(self, keyframes: int) -> list[RelativePoseFactor]:
        """The queued factors, if this keyframe count is a batch point. One iSAM2 update for the
        keyframe, its chain link and the loops found since: each re-eliminates the Bayes tree
        from its old end to the root, and several share most of that path (full Intel: backend
        p99 60 ms with neighbours unbatched, see benchmarks/bench_backend.py)."""
        if self.book.queued and keyframes % self.batch_every == 0:
            out, self.book.queued = self.book.queued, []
            return out
        return []

    def after_update(self, graph: PoseGraph2D, key: int, keyframes: int) -> Optional[np.ndarray]:
        """Keep the new keyframe's marginal (``marginal``: after the update) and, at audit points,
        take out loops the optimum rejects; returns the keyframe's marginal afterwards."""
        marginal = graph.marginal_covariance(key)
        self.book.marginals.append(marginal)
        cc = self.consistency.config
        if cc.audit_every and keyframes % cc.audit_every == 0:
            err, loops = graph.residuals("loop")
            out = tls_outliers(err, loops, cc.audit_chi2)
            if out:
                graph.remove_factors(out, iterations=self.extra_updates)
                self.book.removed += len(out)
                marginal = graph.marginal_covariance(key)
        return marginal

    def restore(self, graph: PoseGraph2D, queued: list[RelativePoseFactor]) -> None:
        """The state after a restart: the stored queue, every keyframe's marginal now, the path."""
        self.book = LoopBook(queued=list(queued))
        self.book.marginals = [graph.marginal_covariance(k) for k in graph.keys]
        poses = graph.poses()
        steps = np.hypot(*np.diff(poses[:, :2], axis=0).T) if len(poses) > 1 else np.zeros(0)
        self.path = list(np.concatenate([[0.0], np.cumsum(steps)]))

    # -- transactions ----------------------------------------------------------------------------
    def checkpoint(self) -> tuple:
        """The closer's state now (its lists only grow, but the queue and pending loops change)."""
        b = self.book
        lists = {f: len(getattr(b, f)) for f in ("marginals", "neighbour_ms", "loop_ms", "backend_ms",
                                                  "backend_cpu_ms")}
        counters = {f: getattr(b, f) for f in ("verified", "gated", "gated_out", "global_searches",
                                               "global_accepted", "last_loop_path", "last_global_row",
                                               "neighbour_factors", "removed")}
        return (lists, counters, list(b.queued), list(self.consistency.pending), self.consistency.expired,
                len(self.path), self.accepted, self.rejected, None if self.log is None else len(self.log))

    def rollback(self, state: tuple) -> None:
        lists, counters, queued, pending, expired, n_path, self.accepted, self.rejected, n_log = state
        b = self.book
        for f, n in lists.items():
            del getattr(b, f)[n:]
        for f, v in counters.items():
            setattr(b, f, v)
        b.queued = queued
        self.consistency.pending, self.consistency.expired = pending, expired
        del self.path[n_path:]
        if n_log is not None:
            del self.log[n_log:]

    # -- the search ----------------------------------------------------------------------------
    def wants_places(self, row: int) -> bool:
        """Whether keyframe ``row``'s loop search would use place hypotheses: place recognition
        on, and no loop accepted for place_after metres."""
        cfg = self.config
        return cfg.place and row < len(self.path) and self.path[row] - self.book.last_loop_path >= cfg.place_after

    def plan(self, row: int, poses: np.ndarray, cov: np.ndarray, graph: PoseGraph2D,
             keys: list[int], places: Sequence[Place] = ()) -> list[tuple]:
        """(row j, search window, guess, separation) to verify for keyframe ``row`` (its pose
        poses[row], marginal ``cov``; in the graph already when the pipeline runs the search after
        the keyframe's update, as LaserMapping does). ``keys``: the graph key of each
        row; ``places``: place-recognition hypotheses. guess None: the graph's estimate;
        separation > 0: a loop the joint marginal excluded, which needs a confirming loop
        from that far along the path."""
        plan = [(j, w, None, 0.0) for j, w in self._plan_near(row, poses, cov, graph, keys)]
        if self.config.place and places:
            plan += self._plan_places(row, poses, cov, graph, keys, places)
        return plan

    def _relative_cov(self, j: int, row: int, poses: np.ndarray, cov: np.ndarray, graph: PoseGraph2D,
                      keys: list[int]) -> np.ndarray:
        """Covariance of the new keyframe (row) relative to j, in its
        tangent: iSAM2's joint marginal of j and the anchor (row - 1), carried along the new link."""
        B = adjoint(inverse(between(poses[row - 1], poses[row])))
        return B @ graph.relative_covariance(keys[j], keys[row - 1]) @ B.T + (cov - B @ self.book.marginals[row - 1] @ B.T)

    def _plan_places(self, row: int, poses: np.ndarray, cov: np.ndarray, graph: PoseGraph2D, keys: list[int],
                     places: Sequence[Place]) -> list[tuple]:
        """Place hypotheses worth a search of their own: ones the graph does not already put
        near, that the joint marginal allows (or, with place_beyond_gate, excludes: then
        strict), up to place_verify."""
        cfg, book = self.config, self.book
        end = row - cfg.min_separation
        out: list[tuple] = []
        self._place_memory = [(r, q) for r, q in self._place_memory if r >= row - cfg.place_sequence]
        for p in places:
            if len(out) >= cfg.place_verify:
                break
            j = int(p.row)
            if j >= end or j < 0:
                continue
            book.places += 1
            guess = between(poses[j], poses[row])
            dth = abs(float((guess[2] - p.heading + np.pi) % (2 * np.pi) - np.pi))
            if np.hypot(guess[0], guess[1]) <= cfg.place_window_xy and dth <= p.heading_window + cfg.local_window_theta:
                # The graph puts k there already: the drift radius's candidates cover it.
                book.place_agreed += 1
                continue
            # Var(k - j) <= 2 (Var j + Var k) first (no solve); the joint marginal only if that allows it.
            A = adjoint(inverse(guess))
            bound = 2.0 * (A @ book.marginals[j] @ A.T + cov)
            inside = place_gate(guess, p.heading, p.heading_window, bound, cfg.place_window_xy) <= cfg.place_chi2
            if inside:
                rel_cov = self._relative_cov(j, row, poses, cov, graph, keys)
                inside = place_gate(guess, p.heading, p.heading_window, rel_cov, cfg.place_window_xy) <= cfg.place_chi2
            if not inside and not cfg.place_beyond_gate:
                book.place_excluded += 1
                continue
            hypothesis = np.array([0.0, 0.0, p.heading])
            if not inside:
                # Beyond the gate: verified only when it looks alike enough and a hypothesis of
                # the last few keyframes puts this one at the same place (two views in a row
                # agreeing, before any matching).
                if p.similarity < cfg.place_strict_similarity:
                    book.place_unconfirmed += 1
                    continue
                implied = compose(poses[j], hypothesis)
                seen = any(_agree(compose(q, between(poses[r], poses[row])), implied,
                                  2 * cfg.place_window_xy, 2 * p.heading_window)
                           for r, q in self._place_memory if row - cfg.place_sequence <= r < row)
                self._place_memory.append((row, implied))
                if not seen:
                    book.place_unconfirmed += 1
                    continue
            book.place_beyond += int(not inside)
            out.append((j, (cfg.place_window_xy, p.heading_window), hypothesis,
                        0.0 if inside else cfg.place_confirm_path))
        return out

    def _plan_near(self, row: int, poses: np.ndarray, cov: np.ndarray, graph: PoseGraph2D,
                   keys: list[int]) -> list[tuple[int, Window]]:
        """(row j, search window) of the candidates the graph's estimate puts near: the drift
        radius, the covariance gate, the global search after a long path without loops."""
        book = self.book
        cfg = self.config
        path = np.asarray(self.path)
        # (row, search window): None is the verifier's default (ICP, then correlative).
        plan: list[tuple[int, Window]] = [(j, None) for j in loop_candidates(poses, path, row, cfg)]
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
                    rel_cov = self._relative_cov(j, row, poses, cov, graph, keys)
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
        if ((cfg.global_search and not cfg.place) and path[row] - book.last_loop_path > cfg.global_after
                and row - book.last_global_row >= cfg.global_every and not any(w is not None for _, w in plan)):
            # Long without a loop: the drift may exceed what the default search reaches.
            pick = [j for j, _ in plan] or nearest_rows(poses, row, end, cfg.gate_radius, 1, cfg.spacing)
            if pick:
                window = (cfg.global_window_xy, cfg.global_window_theta)
                plan = [(i, w) for i, w in plan if i != pick[0]] + [(pick[0], window)]
        return plan

    def close(self, row: int, poses: np.ndarray, cov: np.ndarray, graph: PoseGraph2D, keys: list[int],
              verify: Verify, stamp: float = 0.0, places: Sequence[Place] = ()) -> tuple[list[RelativePoseFactor], int]:
        """Loop factors for keyframe ``row`` safe to add (verified, and consistent or small), and
        the number of candidates rejected; the accepted ones are queued for the next batch."""
        book = self.book
        factors: list[RelativePoseFactor] = []
        rejected = 0
        expired_before = self.consistency.expired
        for j, window, hypothesis, separation in self.plan(row, poses, cov, graph, keys, places):
            guess = between(poses[j], poses[row]) if hypothesis is None else hypothesis
            t0 = time.perf_counter()
            verdict = verify(j, guess, window, separation > 0, hypothesis is not None)
            kind = "place" if hypothesis is not None else "near" if window is None else "wide"
            book.verify_ms[kind] += (time.perf_counter() - t0) * 1e3
            book.verified += 1
            if hypothesis is not None:
                book.place_verified += 1
                book.place_accepted += int(verdict.accepted)
            elif window is not None:
                book.last_global_row = row
                if np.isfinite(verdict.score):   # ICP from the guess failed: the wide search ran
                    book.global_searches += 1
                    book.global_accepted += int(verdict.accepted)
            if verdict.accepted:
                factors.extend(self.consistency.offer(verdict.factor, poses, row, float(self.path[row]), separation))
            else:
                rejected += 1
            if self.log is not None:
                self.log.append((stamp, keys[j], keys[row], guess, verdict))
        if factors:
            book.last_loop_path = float(self.path[row])
        rejected += self.consistency.expired - expired_before
        self.accepted += len(factors)
        self.rejected += rejected
        book.queued.extend(factors)
        return factors, rejected

    def timed(self, name: str, t0: float) -> float:
        """Record ``time.perf_counter() - t0`` (ms) in the book's ``<name>_ms`` list; returns now."""
        now = time.perf_counter()
        getattr(self.book, f"{name}_ms").append((now - t0) * 1e3)
        return now

    # -- the record --------------------------------------------------------------------------------
    def report(self, graph: PoseGraph2D) -> dict:
        """Loop closures so far: accepted (factors in the graph), rejected (failed verification
        or expired unconfirmed), pending (awaiting confirmation), and precision: the fraction
        of loop factors the current solution violates by no more than 20 cm and 1 deg (None
        without loops). Computing it refreshes the estimate (O(keyframes))."""
        book = self.book
        trans, rot, _ = graph.violations("loop")
        ok = (trans <= 0.20) & (rot <= np.radians(1.0))
        return {
            "accepted": self.accepted,
            "rejected": self.rejected + book.removed,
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
            "places": book.places,
            "place_agreed": book.place_agreed,
            "place_excluded": book.place_excluded,
            "place_verified": book.place_verified,
            "place_beyond": book.place_beyond,
            "place_accepted": book.place_accepted,
            "place_unconfirmed": book.place_unconfirmed,
        }


def _agree(a, b, xy: float, theta: float) -> bool:
    """Two map poses within ``xy`` m and ``theta`` rad of each other."""
    d = between(a, b)
    return bool(np.hypot(d[0], d[1]) <= xy and abs(d[2]) <= theta)
