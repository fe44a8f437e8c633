"""graph/batch.py: the batch pose-graph solver, plain and robust (GNC-TLS)."""

import os

import gtsam
import numpy as np
import pytest

from graph.batch import BatchConfig, aligned_errors, ate_rmse, solve
from graph.g2o import inject_false_loops, read_g2o, rot2, sesync_objective

GTSAM_DATA = os.path.join(os.path.dirname(gtsam.__file__), "Data")


@pytest.fixture(scope="module")
def w100():
    return read_g2o(os.path.join(GTSAM_DATA, "w100.graph"))


def test_solve_matches_plain_gtsam_lm(w100):
    graph, initial = gtsam.load2D(os.path.join(GTSAM_DATA, "w100.graph"))
    graph.add(gtsam.PriorFactorPose2(0, initial.atPose2(0), gtsam.noiseModel.Unit.Create(3)))
    expected = gtsam.LevenbergMarquardtOptimizer(graph, initial).optimize()
    r = solve(w100, BatchConfig(init="file"))
    assert r.error == pytest.approx(graph.error(expected), rel=1e-4)
    assert r.rotations.shape == (100, 2, 2) and r.translations.shape == (100, 2)


@pytest.mark.parametrize("init", ["chordal", "file", "odometry"])
def test_every_initialization_reaches_the_same_optimum(w100, init):
    ref = solve(w100)
    r = solve(w100, BatchConfig(init=init))
    assert r.init == init
    assert ate_rmse(ref.translations, r.translations) < 1e-4


def test_3d_grid_reaches_the_same_optimum_from_chordal_and_file(data_dir):
    g = read_g2o(data_dir / "posegraphs" / "smallGrid3D.g2o")
    a = solve(g, BatchConfig(weights="sesync"))
    b = solve(g, BatchConfig(weights="sesync", init="file"))
    fa, fb = sesync_objective(g, a.rotations, a.translations), sesync_objective(g, b.rotations, b.translations)
    assert fa == pytest.approx(fb, rel=1e-6)
    assert fa < sesync_objective(g, g.rotations, g.translations) / 10


def test_robust_mode_drops_false_loops_and_keeps_true_ones(w100):
    ref = solve(w100)
    bad, false = inject_false_loops(w100, 0.3, np.random.default_rng(0))
    r = solve(bad, BatchConfig(robust=True))
    assert r.init == "odometry"
    assert not (r.kept & false).any()
    assert r.kept[bad.odometry].all()                   # known inliers
    true_loops = ~bad.odometry & ~false
    # w100's unit information is ~600x wider than its residuals: the noise recalibration
    # is what rejects the false loops here (see BatchConfig.recalibrate_below).
    assert r.noise_scale < 0.01
    assert (r.kept & true_loops).sum() >= 0.95 * true_loops.sum()
    assert ate_rmse(ref.translations, r.translations) < 0.05
    np.testing.assert_array_equal(r.loops_kept(bad), np.flatnonzero(r.kept & ~bad.odometry))


def test_plain_lm_is_pulled_off_by_false_loops(w100):
    bad, _ = inject_false_loops(w100, 0.3, np.random.default_rng(0))
    assert ate_rmse(solve(w100).translations, solve(bad).translations) > 0.1


def test_ate_is_invariant_to_a_rigid_motion():
    rng = np.random.default_rng(3)
    t = rng.normal(size=(50, 2))
    moved = t @ rot2(0.7).T + [3.0, -2.0]
    assert ate_rmse(t, moved) == pytest.approx(0, abs=1e-12)
    moved[0] += [0.5, 0]
    assert aligned_errors(t, moved).argmax() == 0


@pytest.mark.realdata
@pytest.mark.parametrize("name, published", [("manhattan", 6.432e3), ("sphere2500", 1.687e3)])
def test_reaches_sesync_published_optimum(data_dir, name, published):
    g = read_g2o(data_dir / "posegraphs" / f"{name}.g2o")
    r = solve(g, BatchConfig(weights="sesync"))
    assert abs(sesync_objective(g, r.rotations, r.translations) / published - 1) < 1e-3
