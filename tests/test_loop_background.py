"""The loop search off the scan path (LaserMapping.background): a keyframe's scan is answered
before its loop search, the searches wait in a bounded queue that run_deferred works off, a
search that raises is undone and logged, and the map is as good as with the searches inline
(the first 400 s of the real Intel log: its first loops come near 360 s)."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from evaluation.offline import feed
from evaluation.relations import load_relations, relation_error, relations_within
from pipelines.mapping2d import LaserMapping, PipelineConfig

pytestmark = pytest.mark.realdata


def _drive(log, background: bool, idle_every: int = 0, config=None):
    """Feed the log; with idle_every > 0, run_deferred(1) after every idle_every-th scan (a
    worker with some time to spare). Returns the pipeline and the longest queue seen; the log's
    written stamps of its scans (what the relations refer to) in ``pipe.written``."""
    pipe = LaserMapping("intel", config or PipelineConfig())
    pipe.background = background
    longest = 0
    pipe.written = []
    for i, (r, _, out) in enumerate(feed(pipe, log.records)):
        pipe.written.append(r.stamp_written)
        longest = max(longest, pipe.deferred)
        if idle_every and i % idle_every == 0:
            pipe.run_deferred(1)
    return pipe, longest


@pytest.fixture(scope="module")
def runs(intel_head):
    inline, q0 = _drive(intel_head, background=False)
    busy, q1 = _drive(intel_head, background=True)                 # never idle: only the bound works it off
    idle, q2 = _drive(intel_head, background=True, idle_every=3)   # idle now and then
    return inline, busy, idle, (q0, q1, q2)


def test_inline_searches_leave_no_queue(runs):
    inline, _, _, (q0, _, _) = runs
    assert q0 == 0 and inline.deferred == 0


def test_a_busy_robot_queues_at_most_loop_lag_searches(runs):
    _, busy, _, (_, q1, _) = runs
    lag = busy.config.loop_lag
    assert q1 == lag                  # the queue fills to the bound (the robot never idles) and no further
    assert busy.deferred == lag       # the last keyframes' searches still wait
    a, _ = busy.run_deferred()
    assert busy.deferred == 0 and a >= 0


def test_deferred_searches_map_as_well_as_inline_ones(runs, data_dir):
    inline, busy, idle, _ = runs
    rel = load_relations(data_dir / "carmen" / "intel.relations")
    errs = []
    for pipe in (inline, busy, idle):
        pipe.run_deferred()
        assert pipe.loops_accepted > 20              # the return after ~360 s closes in every mode
        _, poses = pipe.trajectory()
        st = np.asarray(pipe.written)
        e = relation_error(st, poses, relations_within(rel, st))
        errs.append(e.trans.mean())
    # the same keyframes and chain; loops found some keyframes later join the graph a batch later
    assert max(errs) < 1.25 * errs[0] + 0.002, errs


def test_a_search_that_raises_is_undone_and_logged(intel_head, caplog):
    pipe = LaserMapping("intel")
    pipe.background = True
    records = [r for r in intel_head.records if r.stamp - intel_head.records[0].stamp < 60]
    for _ in feed(pipe, records):
        pass
    assert pipe.deferred > 0
    real = pipe.loops.close
    before = (pipe.loops.checkpoint(), pipe.loops_accepted, len(pipe.graph.factors))

    def broken(*args, **kwargs):
        real(*args, **kwargs)                        # it did its work, then something broke
        raise RuntimeError("a bug in the search")

    pipe.loops.close = broken
    pipe.loops.config = pipe.loops.config.model_copy(update={"min_separation": 1})   # so that it searches
    pipe._loop_row = -(1 << 30)
    waiting = pipe.deferred
    with caplog.at_level(logging.ERROR, logger="zenloc.pipeline"):
        assert pipe.run_deferred() == (0, 0)
    assert pipe.deferred == 0 and pipe.failed_searches == waiting
    assert "loop search of keyframe" in caplog.text
    after = (pipe.loops.checkpoint(), pipe.loops_accepted, len(pipe.graph.factors))
    assert repr(after) == repr(before)               # the closer's record, its queue, the graph: untouched
    np.testing.assert_array_equal(pipe.graph.poses().shape, (len(pipe.keyframes), 3))
