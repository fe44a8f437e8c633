"""A test harness, not a pipeline stage: corrupt the relative poses a 2D mapping pipeline's
frontend hands its graph, so that only the loop closer can rebuild the map.

    pipe = LaserMapping("bench")
    corrupt(pipe, Drift(yaw_per_metre=np.radians(1.0), scale=1.02))

wraps two methods of that one pipeline instance (its frontend's ``process`` and its
neighbour matcher's ``match``): every chain factor (scan or odometry fallback) and every
Lu-Milios factor reaches the graph with its delta corrupted, with its covariance as the
frontend made it (the corruption is a systematic error the frontend does not know of).
The frontend's own local map, keyframe decisions and scans are untouched, so a clean run and
a corrupted run of one log have the same keyframes. Nothing in pipelines/, graph/ or
frontends/ knows of it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from proto.se2 import wrap

__all__ = ["Drift", "corrupt"]


@dataclass(frozen=True)
class Drift:
    """A yaw bias proportional to the distance of each relative pose, and a scale error."""

    yaw_per_metre: float = float(np.radians(1.0))   # rad added per metre of the delta's translation
    scale: float = 1.02                              # the delta's translation multiplied by this

    def apply(self, delta) -> np.ndarray:
        d = np.asarray(delta, float)
        dist = float(np.hypot(d[0], d[1]))
        return np.array([self.scale * d[0], self.scale * d[1], wrap(d[2] + self.yaw_per_metre * dist)])


def corrupt(pipe, drift: Drift) -> None:
    """Make ``pipe`` (a LaserMapping) see its chain and neighbour factors through ``drift``."""
    process = pipe.frontend.process
    match = pipe.neighbours.match

    def corrupted_process(*args, **kwargs):
        result = process(*args, **kwargs)
        if result.factor is None:
            return result
        return replace(result, factor=replace(result.factor, delta=drift.apply(result.factor.delta)))

    def corrupted_match(*args, **kwargs):
        f = match(*args, **kwargs)
        return None if f is None else replace(f, delta=drift.apply(f.delta))

    pipe.frontend.process = corrupted_process
    pipe.neighbours.match = corrupted_match
    pipe.drift = drift   # says so, for a report


# -- running a log clean and corrupted (benchmarks/bench_drift.py, tests/test_drift.py) ------------
@dataclass
class DriftRun:
    """One run of a log through a LaserMapping: its trajectory, relation error, loops."""

    pipe: object
    stamps_written: np.ndarray
    poses: np.ndarray
    error: object            # evaluation.relations.RelationError (None without relations)
    wall_s: float
    cpu_s: float


def run_log(log, relations, config=None, drift: Drift | None = None, name: str = "drift") -> DriftRun:
    """Feed a read CARMEN log (formats.carmen.read_carmen) to a fresh LaserMapping, corrupted
    by ``drift`` if given; relations (rows t1 t2 x y yaw) within the log's span are scored."""
    import time

    from evaluation.offline import feed
    from evaluation.relations import relation_error, relations_within
    from pipelines.mapping2d import LaserMapping, PipelineConfig

    if isinstance(config, dict):
        config = PipelineConfig(**config)
    pipe = LaserMapping(name, config or PipelineConfig())
    if drift is not None:
        corrupt(pipe, drift)
    written = []
    t, c = time.perf_counter(), time.process_time()
    for r, _, _ in feed(pipe, log.records):
        written.append(r.stamp_written)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    _, poses = pipe.trajectory()
    st = np.asarray(written)
    err = None
    if relations is not None:
        rel = relations_within(relations, st)
        err = relation_error(st, poses, rel) if len(rel) else None
    return DriftRun(pipe, st, poses, err, wall, cpu)


def keyframe_poses(pipe) -> dict[int, np.ndarray]:
    """key -> the final estimate of that keyframe."""
    poses = pipe.graph.poses()
    return {k: poses[i] for i, k in enumerate(pipe.graph.keys)}


def loop_truth(pipe, reference: dict[int, np.ndarray], xy: float = 0.20, theta: float = np.radians(1.0)) -> dict:
    """The loop factors still in ``pipe``'s graph judged against reference keyframe poses (a
    clean run's final estimate of the same keyframes: the frontend is the same, so are the
    keys): how many agree within ``xy`` m and ``theta`` rad, and the worst."""
    from proto.se2 import between

    removed = {id(f) for f in pipe.graph.removed}
    loops = [f for f in pipe.graph.factors if f.kind == "loop" and id(f) not in removed
             and f.from_key in reference and f.to_key in reference]
    if not loops:
        return {"loops": 0, "true": 0, "precision": None, "worst_m": 0.0, "worst_deg": 0.0, "sources": {}}
    truth = between(np.array([reference[f.from_key] for f in loops]), np.array([reference[f.to_key] for f in loops]))
    err = between(truth, np.array([f.delta for f in loops]))
    et, er = np.hypot(err[:, 0], err[:, 1]), np.abs(err[:, 2])
    ok = (et <= xy) & (er <= theta)
    sources: dict[str, list[int]] = {}
    for f, good in zip(loops, ok):
        s = sources.setdefault(f.source, [0, 0])
        s[0] += 1
        s[1] += int(good)
    return {"loops": len(loops), "true": int(ok.sum()), "precision": float(ok.mean()),
            "worst_m": float(et.max()), "worst_deg": float(np.degrees(er.max())), "sources": sources}
