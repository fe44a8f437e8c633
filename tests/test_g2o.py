"""graph/g2o.py: reading g2o/TORO files, the gtsam graph built from them, the SE-Sync objective."""

import os

import gtsam
import numpy as np
import pytest

from graph.g2o import (PoseGraphData, _unique_rows, from_values, inject_false_loops, odometry_chain, quat_to_rot,
                       read_g2o, rot2, rot_to_quat, sesync_objective, sesync_weights, to_factor_graph, to_values)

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


def test_sesync_weights_invert_the_information_blocks_not_the_whole_matrix(tmp_path):
    # SE-Sync (read_g2o_file in SESync_utils.cpp): tau = 2 / trace(inv(I_t)) with I_t the
    # translation block of the information matrix; a coupled matrix (every intel edge) must not
    # be inverted whole (its marginal covariance is wider: intel's optimum came out 6 % low).
    p = tmp_path / "coupled.g2o"
    p.write_text("EDGE_SE2 0 1 1 0 0 100 10 120 50 -50 400\n")
    g = read_g2o(p)
    kappa, tau = sesync_weights(g)
    I_t = np.array([[100.0, 10.0], [10.0, 50.0]])
    assert tau[0] == pytest.approx(2 / np.trace(np.linalg.inv(I_t)), rel=1e-12)
    assert kappa[0] == 400
    marginal = 2 / np.trace(np.linalg.inv(g.information[0])[:2, :2])
    assert tau[0] > 1.5 * marginal


def test_sesync_weights_3d_blocks(tmp_path):
    info = np.diag([4.0, 5, 6, 70, 80, 90])
    info[0, 1] = info[1, 0] = 1.0
    info[3, 5] = info[5, 3] = 7.0
    info[0, 4] = info[4, 0] = 3.0                    # couples translation and rotation
    triu = " ".join(str(info[r, c]) for r in range(6) for c in range(r, 6))
    p = tmp_path / "e3.g2o"
    p.write_text(f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {triu}\n")
    kappa, tau = sesync_weights(read_g2o(p))
    assert tau[0] == pytest.approx(3 / np.trace(np.linalg.inv(info[:3, :3])), rel=1e-12)
    assert kappa[0] == pytest.approx(3 / (2 * np.trace(np.linalg.inv(info[3:, 3:]))), rel=1e-12)


def test_the_fast_reader_and_the_general_one_agree(tmp_path):
    # A comment and an unknown tag send a file down the general (regex) path.
    path = os.path.join(GTSAM_DATA, "Klaus3.g2o")
    fast = read_g2o(path)
    lines = open(path).read().splitlines()
    odd = tmp_path / "odd.g2o"
    odd.write_text("# a comment\n" + "\n".join(lines[:3] + ["FOO 1 2 3"] + lines[3:]) + "\n")
    slow = read_g2o(odd)
    for field in ("ids", "i", "j", "rotations", "translations", "rel_rotations", "rel_translations", "information"):
        np.testing.assert_array_equal(getattr(fast, field), getattr(slow, field))


def test_a_line_of_the_wrong_length_is_an_error(tmp_path):
    p = tmp_path / "short.g2o"
    p.write_text(SQUARE.replace("EDGE_SE2 2 3 1 0 1.5707963267948966 100 0 0 100 0 400",
                                "EDGE_SE2 2 3 1 0 1.5707963267948966 100 0 0 100 0"))
    with pytest.raises(ValueError):
        read_g2o(p)


def test_unique_rows_groups_exactly():
    rng = np.random.default_rng(4)
    base = rng.normal(size=(5, 9))
    a = base[rng.integers(0, 5, 200)]
    a[7, 3] += 1e-13                                 # a near-duplicate is its own row
    first, inverse = _unique_rows(a)
    np.testing.assert_array_equal(a[first][inverse], a)
    assert len(first) == 6


def test_rot_to_quat_inverts_quat_to_rot_also_at_half_turns():
    rng = np.random.default_rng(5)
    R = quat_to_rot(rng.normal(size=(500, 4)))
    R[:4] = [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]
    q = rot_to_quat(R)                               # qw qx qy qz
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-15)
    np.testing.assert_allclose(quat_to_rot(q[:, [1, 2, 3, 0]]), R, atol=1e-14)
