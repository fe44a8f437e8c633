"""graph/batch.py: the batch pose-graph solver, plain and robust (GNC-TLS)."""

import os

import gtsam
import numpy as np
import pytest

from graph.batch import BatchConfig, aligned_errors, ate_rmse, pairwise_support, solve
from graph.g2o import information_gtsam
from evaluation.posegraphs import inject_false_loops, sesync_objective
from formats.g2o import read_g2o
from proto.posegraph import rot2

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


@pytest.mark.realdata
def test_3d_grid_reaches_the_same_optimum_from_chordal_and_file(data_dir):
    g = read_g2o(data_dir / "posegraphs" / "smallGrid3D.g2o")
    a = solve(g, BatchConfig(weights="sesync"))
    b = solve(g, BatchConfig(weights="sesync", init="file"))
    fa, fb = sesync_objective(g, a.rotations, a.translations), sesync_objective(g, b.rotations, b.translations)
    assert fa == pytest.approx(fb, rel=1e-6)
    assert fa < sesync_objective(g, g.rotations, g.translations) / 10


@pytest.mark.parametrize("prefilter", [True, False])
def test_robust_mode_drops_false_loops_and_keeps_true_ones(w100, prefilter):
    ref = solve(w100)
    bad, false = inject_false_loops(w100, 0.3, np.random.default_rng(0))
    r = solve(bad, BatchConfig(robust=True, prefilter=prefilter))
    assert (r.prefilter is not None) == prefilter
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


@pytest.fixture(scope="module")
def intel_50(data_dir):
    """intel.g2o, its outlier-free optimum, and the graph with as many false loops as true ones."""
    g = read_g2o(data_dir / "posegraphs" / "intel.g2o")
    bad, false = inject_false_loops(g, 0.5, np.random.default_rng(0))
    return g, solve(g), bad, false


@pytest.mark.realdata
def test_pairwise_support_finds_true_loops_and_no_false_one(intel_50):
    _, _, bad, false = intel_50
    supported, pairs, consistent, scale = pairwise_support(bad, information_gtsam(bad))
    true_loops = ~bad.odometry & ~false
    assert not (supported & false).any()
    assert not (supported & bad.odometry).any()
    assert (supported & true_loops).sum() >= 0.9 * true_loops.sum()
    # intel's covariances are far wider than its cycles' errors: the pairs measure it.
    assert 0 < scale < 0.1 and 0 < consistent <= pairs


@pytest.mark.realdata
def test_prefilter_then_gnc_on_intel_with_half_the_loops_false(intel_50):
    g, ref, bad, false = intel_50
    r = solve(bad, BatchConfig(robust=True))
    true_loops = ~bad.odometry & ~false
    p = r.prefilter
    assert p is not None
    assert (~p.passed & true_loops).sum() == 0           # the gate stops no true loop
    assert (p.passed & false).sum() < 0.01 * false.sum()  # and nearly every false one
    assert not (r.kept & false).any()                    # GNC rejects the rest
    assert (r.kept & true_loops).sum() >= 0.9 * true_loops.sum()
    assert ate_rmse(ref.translations, r.translations) < 0.05
    assert r.seconds["total"] < 30


@pytest.mark.realdata
def test_a_loop_the_gate_stopped_comes_back_when_the_solution_agrees(intel_50):
    # A gate at GNC's own threshold stops true loops too; those the solution agrees with
    # are re-admitted (and no false loop is).
    g, ref, bad, false = intel_50
    r = solve(bad, BatchConfig(robust=True, prefilter_gate=1.0001))
    true_loops = ~bad.odometry & ~false
    assert (~r.prefilter.passed & true_loops).sum() > 0
    assert r.prefilter.readmitted > 0
    assert not (r.kept & false).any()
    assert ate_rmse(ref.translations, r.translations) < 0.05


@pytest.mark.realdata
@pytest.mark.parametrize("name, published", [("manhattan", 6.432e3), ("sphere2500", 1.687e3), ("intel", 5.235e1)])
def test_reaches_sesync_published_optimum(data_dir, name, published):
    g = read_g2o(data_dir / "posegraphs" / f"{name}.g2o")
    r = solve(g, BatchConfig(weights="sesync"))
    assert abs(sesync_objective(g, r.rotations, r.translations) / published - 1) < 1e-3
