"""A robot pipeline backed by a durable store: journal every scan, restore after a restart.

    scan ─► RobotPipeline.add_scan ─► journal: ScanBatch (its row, new keyframes, new
            factors) ─► store.append (COMMIT) ─► add_scan returns ─► the scan is acked

On restart the pipeline is rebuilt from the store: the graph by one batch solve
from the stored estimates, the frontend from its last keyframes and the last scan's
local pose, so the next scan continues the same local map.
"""

from __future__ import annotations


import numpy as np

from frontends.loop_closure import NeighbourMatcher
from frontends.scan2d import make_scan_points
from graph.loops import LoopBook

from pipelines.mapping2d import PipelineConfig, RobotPipeline, _KeyframeRecord
from pipelines.records import KeyframeRow, ScanBatch, ScanRow, StoredMap



class PipelineJournal:
    """Writes what each scan added to ``store``; installed as ``pipeline.journal``."""

    def __init__(self, pipe: RobotPipeline, store):
        self.store = store
        self.keyframes = len(pipe.keyframes)
        self.factors = len(pipe.graph.factors)
        self.removed = len(pipe.graph.removed)
        self.scans = len(pipe.graph.scans)
        self.queued: tuple = tuple(id(f) for f in _queue(pipe))

    def __call__(self, pipe: RobotPipeline) -> None:
        g, fe = pipe.graph, pipe.frontend
        local = {k.key: k.local_pose for k in fe.keyframes}
        new_kfs = [KeyframeRow(r.key, g.stamps[r.key], g.pose(r.key), local[r.key], r.odom, r.scan.points)
                   for r in pipe.keyframes[self.keyframes:]]
        s = g.scans
        i = len(s) - 1
        row = ScanRow(s.stamps[i], s.anchors[i], s.relative[i], fe._last_local, fe._last_odom)
        # factors are append-only in the graph (removed ones stay listed), so a position is an id
        removed = [_position(g.factors, f) for f in g.removed[self.removed:]]
        queue = _queue(pipe)
        queued = tuple(id(f) for f in queue)
        batch = ScanBatch(row, new_kfs, g.factors[self.factors:], self.factors, removed,
                          {"loops_accepted": pipe.loops_accepted, "loops_rejected": pipe.loops_rejected},
                          list(queue) if queued != self.queued else None)
        self.store.append(batch)
        self.queued = queued
        self.keyframes = len(pipe.keyframes)
        self.factors = len(g.factors)
        self.removed = len(g.removed)
        self.scans = len(s)


def _queue(pipe: RobotPipeline) -> list:
    """Accepted factors (loops, Lu-Milios links) the graph takes at its next batched update."""
    book = pipe.__dict__.get("_book")
    return list(book.queued) if book is not None else []


def _position(factors: list, f) -> int:
    """Index of ``f`` (by identity) in ``factors``; removals are rare, a scan is fine."""
    for i in range(len(factors) - 1, -1, -1):
        if factors[i] is f:
            return i
    raise ValueError("a removed factor that the graph never held")


def restore(pipe: RobotPipeline, stored: StoredMap) -> None:
    """Put a fresh pipeline in the state the stored robot was in after its last scan."""
    if not stored.keyframes:
        return
    kfs = stored.keyframes
    keys = [k.key for k in kfs]
    pipe.graph.restore(keys, [k.stamp for k in kfs], stored.poses(), stored.factors, stored.removed)
    for s in stored.scans:
        pipe.graph.add_scan(s.stamp, s.anchor, s.relative)
    pipe.keyframes = [_KeyframeRecord(k.key, make_scan_points(k.points, pipe.config.laser.normal_neighbours,
                                                              pipe.config.laser.normal_radius), k.odom.copy())
                      for k in kfs]
    poses = pipe.graph.poses()
    steps = np.hypot(*np.diff(poses[:, :2], axis=0).T) if len(poses) > 1 else np.zeros(0)
    pipe._path_length = list(np.concatenate([[0.0], np.cumsum(steps)]))
    last = stored.scans[-1]
    pipe.frontend.restore([(k.key, k.stamp, k.local_pose, k.points) for k in kfs],
                          keys[-1] + 1, last.local_pose, last.odom)
    pipe._anchor_cov = pipe.graph.marginal_covariance(keys[-1])
    # the loop search's book, as _insert_keyframe would make it, with the stored queue
    book = pipe._book = LoopBook(queued=list(stored.queued))
    pipe._neighbours = NeighbourMatcher(pipe.config.neighbours)
    book.marginals = [pipe.graph.marginal_covariance(k) for k in keys]
    pipe._last_scan_stamp = last.stamp
    pipe.loops_accepted = int(stored.meta.get("loops_accepted", 0))
    pipe.loops_rejected = int(stored.meta.get("loops_rejected", 0))
    pipe.scans_processed = len(stored.scans)


def snapshot(pipe: RobotPipeline) -> StoredMap:
    """The pipeline's whole map (final estimates) as a StoredMap: what map save writes."""
    g, fe = pipe.graph, pipe.frontend
    poses = g.poses()
    local = {k.key: k.local_pose for k in fe.keyframes}
    kfs = [KeyframeRow(r.key, g.stamps[r.key], poses[i], local.get(r.key, poses[i]), r.odom, r.scan.points)
           for i, r in enumerate(pipe.keyframes)]
    s = g.scans
    zero = np.zeros(3)
    scans = [ScanRow(s.stamps[i], s.anchors[i], s.relative[i], zero, zero) for i in range(len(s))]
    removed = {id(f) for f in g.removed}
    return StoredMap(pipe.name, kfs, [f for f in g.factors if id(f) not in removed], scans,
                     {"loops_accepted": pipe.loops_accepted, "loops_rejected": pipe.loops_rejected,
                      "frozen": True})
