"""graph/g2o.py: reading g2o/TORO files, the gtsam graph built from them, the SE-Sync objective."""

import os

import gtsam
import numpy as np
import pytest

from graph.g2o import (PoseGraphData, from_values, inject_false_loops, odometry_chain, read_g2o, rot2,
                       sesync_objective, sesync_weights, to_factor_graph, to_values)

GTSAM_DATA = os.path.join(os.path.dirname(gtsam.__file__), "Data")

SQUARE = """VERTEX_SE2 0 0 0 0
VERTEX_SE2 1 1 0 1.5707963267948966
VERTEX_SE2 2 1 1 3.141592653589793
VERTEX_SE2 3 0 1 -1.5707963267948966
EDGE_SE2 0 1 1 0 1.5707963267948966 100 0 0 100 0 400
EDGE_SE2 1 2 1 0 1.5707963267948966 100 0 0 100 0 400
EDGE_SE2 2 3 1 0 1.5707963267948966 100 0 0 100 0 400
EDGE_SE2 3 0 1 0 1.5707963267948966 100 0 0 100 0 400
"""


@pytest.fixture
def square(tmp_path):
    p = tmp_path / "square.g2o"
    p.write_text(SQUARE)
    return read_g2o(p)


def test_reads_a_2d_graph_into_arrays(square):
    g = square
    assert (g.dim, g.num_poses, g.num_edges, g.has_initial) == (2, 4, 4, True)
    assert g.ids.tolist() == [0, 1, 2, 3]
    assert g.odometry.tolist() == [True, True, True, False]
    np.testing.assert_allclose(g.translations[2], [1, 1])
    np.testing.assert_allclose(g.information[0], np.diag([100, 100, 400]))


def test_objective_is_zero_at_consistent_poses_and_matches_the_formula(square):
    g = square
    assert sesync_objective(g, g.rotations, g.translations) == pytest.approx(0, abs=1e-20)
    R, t = g.rotations.copy(), g.translations.copy()
    R[1] = rot2(np.pi / 2 + 0.1)         # edges 0->1 and 1->2 both see a 0.1 rad error
    t[1] += [0.0, 0.2]
    kappa, tau = sesync_weights(g)
    assert (kappa[0], tau[0]) == (400, 100)
    rot = 2 * 400 * 4 * (1 - np.cos(0.1))              # ||R(a) - I||_F^2 = 4 (1 - cos a)
    tr0 = 100 * 0.2 ** 2                               # edge 0->1: t1 - t0 - R0 t01
    d12 = t[2] - t[1] - R[1] @ g.rel_translations[1]   # edge 1->2 uses the perturbed R1
    assert sesync_objective(g, R, t) == pytest.approx(rot + tr0 + 100 * d12 @ d12)


@pytest.mark.parametrize("name, is3d", [("noisyToyGraph.txt", False), ("pose3example.txt", True),
                                         ("Klaus3.g2o", True)])
def test_factor_graph_matches_gtsam_readG2o(name, is3d):
    path = os.path.join(GTSAM_DATA, name)
    g = read_g2o(path)
    graph, initial = gtsam.readG2o(path, is3d)
    ours = to_factor_graph(g)
    assert ours.size() == graph.size() and g.dim == (3 if is3d else 2)
    values = to_values(g)
    assert ours.error(values) == pytest.approx(graph.error(initial), rel=1e-9)
    R, t = from_values(g, initial)
    np.testing.assert_allclose(R, g.rotations, atol=1e-6)
    np.testing.assert_allclose(t, g.translations, atol=1e-9)


def test_toro_graph_matches_gtsam_load2D():
    path = os.path.join(GTSAM_DATA, "w100.graph")
    g = read_g2o(path)
    graph, initial = gtsam.load2D(path)
    assert (g.num_poses, g.num_edges) == (initial.size(), graph.size())
    assert to_factor_graph(g).error(to_values(g)) == pytest.approx(graph.error(initial), rel=1e-9)


def test_edges_only_file_starts_from_the_odometry_chain(tmp_path, square):
    p = tmp_path / "edges.g2o"
    p.write_text("".join(line + "\n" for line in SQUARE.splitlines() if line.startswith("EDGE")))
    g = read_g2o(p)
    assert not g.has_initial
    np.testing.assert_allclose(g.translations, square.translations, atol=1e-12)
    np.testing.assert_allclose(g.rotations, square.rotations, atol=1e-12)


def test_odometry_chain_bridges_a_gap_with_a_loop(square):
    g = square.subset([True, False, True, True])       # 1->2 gone: 2 is reached through 3
    R, t = odometry_chain(g)
    np.testing.assert_allclose(t, square.translations, atol=1e-12)


def test_inject_false_loops_sets_the_false_fraction(square):
    rng = np.random.default_rng(1)
    g = PoseGraphData(**{**square.__dict__})
    bad, false = inject_false_loops(g, 0.5, rng)
    loops = ~bad.odometry
    assert false.sum() == (loops & ~false).sum() == 1
    assert not (false & bad.odometry).any()
    np.testing.assert_array_equal(bad.information[false][0], g.information[3])


@pytest.mark.realdata
def test_shared_posegraphs_read(data_dir):
    g = read_g2o(data_dir / "posegraphs" / "city10000.g2o")
    assert (g.num_poses, g.num_edges) == (10000, 20687)
    m = read_g2o(data_dir / "posegraphs" / "manhattan.g2o")     # edges only
    assert not m.has_initial and m.num_poses == 3500
