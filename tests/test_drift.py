"""The drift benchmark, short (benchmarks/bench_drift.py runs the full logs): the frontend's
relative poses corrupted before they reach the graph (evaluation/drift.py, a wrapper of one
pipeline instance), so that only the loop closer can rebuild the map.

* a simulated building (tests/sim2d.py ring_building): one long loop through plain
  corridors, back into a furnished hall after ~35 m and ~90 deg of drift the graph's
  covariances know nothing of: the return must close, with no false loop;
* the first 400 s of the real Intel log, corrupted by 1 deg per metre and 2 % scale.
"""

import numpy as np
import pytest

from evaluation.drift import Drift, corrupt, loop_truth, run_log
from evaluation.relations import load_relations
from pipelines.mapping2d import LaserMapping
from proto.se2 import between
from tests.sim2d import ring_building, ring_drive, drive_scans


def test_drift_wraps_one_pipeline_instance_only():
    d = Drift(np.radians(1.0), 1.02)
    assert np.allclose(d.apply([1.0, 0.0, 0.1]), [1.02, 0.0, 0.1 + np.radians(1.0)])
    assert np.allclose(d.apply([0.0, 0.0, 0.3]), [0.0, 0.0, 0.3])        # turning on the spot: no bias
    a, b = LaserMapping("a"), LaserMapping("b")
    corrupt(a, d)
    assert a.frontend.process is not b.frontend.process
    assert type(a.frontend).process is type(b.frontend).process        # the class is untouched


@pytest.fixture(scope="module")
def building_run():
    walls, truth = ring_building(), ring_drive()
    pipe = LaserMapping("sim")
    corrupt(pipe, Drift(np.radians(0.62), 1.02))
    online, kf_truth = [], {}
    for i, (stamp, points, odom) in enumerate(drive_scans(walls, truth, odom_scale=1.05)):
        out = pipe.add_scan(stamp, points, odom)
        online.append(out.pose)
        if out.keyframe is not None:
            kf_truth[out.keyframe] = truth[i]
    return pipe, truth, np.array(online), kf_truth


def test_the_return_after_30_m_and_90_deg_of_drift_closes(building_run):
    pipe, truth, online, kf_truth = building_run
    back = len(truth) // 2 + int(np.argmax((truth[len(truth) // 2:, 0] > 2.0) & (truth[len(truth) // 2:, 1] < 2.0)))
    drift = between(between(online[0], online[back]), between(truth[0], truth[back]))
    assert np.hypot(*drift[:2]) > 30.0 and abs(np.degrees(drift[2])) > 80.0, drift   # what the graph held on return
    # Not one look-alike in the graph (they are metres off); a loop matched on a submap the
    # bias bent may be 20-30 cm off, which the final solution then averages.
    judged = loop_truth(pipe, kf_truth, xy=0.5, theta=np.radians(3.0))
    assert judged["loops"] >= 5
    assert judged["true"] == judged["loops"], judged
    _, est = pipe.trajectory()
    end = len(truth) - 1 - int(8.0 / 0.2)                               # the start's place, passed again
    err = between(between(est[0], est[end]), between(truth[0], truth[end]))
    assert np.hypot(*err[:2]) < 0.3 and abs(np.degrees(err[2])) < 2.0, err


@pytest.mark.realdata
def test_corrupted_intel_head_is_rebuilt_by_the_loops(intel_head, data_dir):
    rel = load_relations(data_dir / "carmen" / "intel.relations")
    bad = run_log(intel_head, rel, drift=Drift(np.radians(1.0), 1.02))
    rep = bad.pipe.loop_report()
    print(f"\ncorrupted Intel head: {bad.error.row()}, loops {rep}")
    # clean: ~0.015 m, 0.21 deg; corrupted: 0.016 m, 0.24 deg (before place recognition:
    # 0.64 m, 3.3 deg, no loop accepted at all)
    assert bad.error.trans_mean < 0.03 and bad.error.rot_mean_deg < 0.5
    assert rep["place_verified"] > 0 and rep["in_graph"] >= 5
    # the final solution holds every loop within 20 cm (a loop matched on a submap the bias
    # bent may miss 1 deg; none is a look-alike)
    trans, _, _ = bad.pipe.graph.violations("loop")
    assert trans.max() <= 0.2
