"""formats/g2o.py (reading g2o/TORO files), graph/g2o.py (the gtsam graph built from them) and evaluation/posegraphs.py (the SE-Sync objective)."""

import os
from dataclasses import replace

import gtsam
import numpy as np
import pytest

from formats.g2o import G2oError, read_g2o
from proto.posegraph import odometry_chain
from proto.posegraph import PoseGraphData, _unique_rows, quat_to_rot, rot2, rot_to_quat, sesync_weights
from graph.g2o import from_values, to_factor_graph, to_values
from evaluation.posegraphs import inject_false_loops, sesync_objective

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


# ---------------------------------------------------------------- layouts and broken files

def _read_text(tmp_path, text, name="g.g2o"):
    p = tmp_path / name
    p.write_bytes(text.encode())
    return read_g2o(p)


def _by_edge(g):
    """g with its edges sorted by (i, j): the same graph whatever the order of its lines."""
    o = np.lexsort((g.j, g.i))
    return replace(g, i=g.i[o], j=g.j[o], rel_rotations=g.rel_rotations[o], rel_translations=g.rel_translations[o],
                   information=g.information[o])


def _same_graph(a, b):
    for field in ("ids", "i", "j", "rotations", "translations", "rel_rotations", "rel_translations", "information"):
        np.testing.assert_allclose(getattr(a, field), getattr(b, field), atol=1e-15, err_msg=field)


@pytest.mark.parametrize("layout", ["edges first", "shuffled", "CRLF", "comments and FIX", "tabs and blank lines"])
def test_every_line_order_and_spacing_reads_the_same(tmp_path, square, layout):
    lines = SQUARE.splitlines()
    if layout == "edges first":
        text = "\n".join(lines[4:] + lines[:4]) + "\n"
    elif layout == "shuffled":
        order = np.random.default_rng(2).permutation(len(lines))
        text = "\n".join(lines[k] for k in order) + "\n"
    elif layout == "CRLF":
        text = "\r\n".join(lines) + "\r\n"
    elif layout == "comments and FIX":
        text = "# square\nFIX 0\n" + "\n".join(lines[:2] + ["# the rest", "FIX 1 2"] + lines[2:])
    else:
        text = "\n\n".join("\t" + line.replace(" ", "\t  ") for line in lines) + "\n\n"
    g = _read_text(tmp_path, text)
    _same_graph(_by_edge(g), _by_edge(square))
    assert g.notes == ()


def test_ids_need_not_be_contiguous(tmp_path, square):
    def renumber(line):                                  # id k -> 10 (k + 1)
        tok = line.split()
        n = 3 if tok[0].startswith("EDGE") else 2
        return " ".join(tok[:1] + [str(10 * (int(x) + 1)) for x in tok[1:n]] + tok[n:])

    g = _read_text(tmp_path, "\n".join(map(renumber, SQUARE.splitlines())) + "\n")
    assert g.ids.tolist() == [10, 20, 30, 40]
    np.testing.assert_array_equal(g.i, square.i)
    assert g.odometry.tolist() == square.odometry.tolist()      # consecutive rows
    np.testing.assert_allclose(g.translations, square.translations)


def test_a_repeated_vertex_takes_its_last_line(tmp_path, square):
    g = _read_text(tmp_path, SQUARE + "VERTEX_SE2 2 5 6 0\n")
    np.testing.assert_allclose(g.translations[2], [5, 6])
    assert len(g.notes) == 1 and "id 2, line 3 (VERTEX_SE2) and line 9 (VERTEX_SE2)" in g.notes[0]
    same = _read_text(tmp_path, SQUARE + SQUARE.splitlines()[2] + "\n")     # the same line again: no note
    _same_graph(same, square)
    assert same.notes == ()


def test_an_undeclared_vertex_is_composed_from_its_declared_neighbours(tmp_path, square):
    lines = SQUARE.splitlines()
    moved = lines[3].replace("VERTEX_SE2 3 0 1", "VERTEX_SE2 3 0.5 1")       # declared: kept as written
    g = _read_text(tmp_path, "\n".join(lines[:2] + [moved] + lines[4:]) + "\n")
    assert not g.has_initial and g.ids.tolist() == [0, 1, 2, 3]
    np.testing.assert_allclose(g.translations[[0, 1, 3]], [[0, 0], [1, 0], [0.5, 1]], atol=1e-12)
    np.testing.assert_allclose(g.translations[2], [1, 1], atol=1e-12)       # 1 -> 2 composed
    assert "1 of 4 vertices have no VERTEX line (first: id 2, used on line 5 (EDGE_SE2))" in g.notes[0]


def test_a_vertices_only_file_is_a_graph_without_edges(tmp_path):
    g = _read_text(tmp_path, "VERTEX_SE3:QUAT 3 1 2 3 0 0 0 1\nVERTEX_SE3:QUAT 1 0 0 0 0 0 0 1\n")
    assert (g.dim, g.num_poses, g.num_edges, g.has_initial) == (3, 2, 0, True)
    assert g.ids.tolist() == [1, 3]


def test_toro_3d_lines_match_their_g2o_form(tmp_path):
    # VERTEX3 / EDGE3: x y z roll pitch yaw, R = Rz(yaw) Ry(pitch) Rx(roll) (gtsam's Rot3::Ypr)
    R = gtsam.Rot3.Ypr(0.3, -0.2, 0.1)
    q = R.toQuaternion()
    info = " ".join("%g" % (10 * (r + 1) if r == c else 1 if c == r + 1 else 0) for r in range(6) for c in range(r, 6))
    toro = f"VERTEX3 0 0 0 0 0 0 0\nVERTEX3 1 1 2 3 0.1 -0.2 0.3\nEDGE3 0 1 1 2 3 0.1 -0.2 0.3 {info}\n"
    quat = (f"VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 2 3 {q.x()} {q.y()} {q.z()} {q.w()}\n"
            f"EDGE_SE3:QUAT 0 1 1 2 3 {q.x()} {q.y()} {q.z()} {q.w()} {info}\n")
    a, b = _read_text(tmp_path, toro, "a.graph"), _read_text(tmp_path, quat, "b.g2o")
    np.testing.assert_allclose(a.rotations, b.rotations, atol=1e-12)
    np.testing.assert_allclose(a.rel_rotations[0], R.matrix(), atol=1e-12)
    np.testing.assert_array_equal(a.information, b.information)


@pytest.mark.realdata
def test_gtsam_sphere2500_toro_file_is_the_shared_g2o_one(data_dir):
    a = _by_edge(read_g2o(os.path.join(GTSAM_DATA, "sphere2500.txt")))      # EDGE3 lines, no vertices
    b = _by_edge(read_g2o(data_dir / "posegraphs" / "sphere2500.g2o"))
    np.testing.assert_array_equal(a.i, b.i)
    np.testing.assert_array_equal(a.j, b.j)
    np.testing.assert_allclose(a.rel_translations, b.rel_translations, atol=1e-12)
    np.testing.assert_allclose(a.rel_rotations, b.rel_rotations, atol=2e-6)   # 6 digits either way
    np.testing.assert_array_equal(a.information[:, :3, :3], b.information[:, :3, :3])


def test_isam_edge2_lines_are_read_as_square_root_information():
    # iSAM writes EDGE2 with the upper triangle of R (information R^T R): 3.16228 0 0 3.16228 0 5.
    # Read as TORO's information that matrix is indefinite, so the file is iSAM's.
    g = read_g2o(os.path.join(GTSAM_DATA, "w20000.txt"))
    np.testing.assert_allclose(g.information[0], np.diag([10.0, 10.0, 25.0]), rtol=1e-5)
    assert "iSAM" in g.notes[0] and "line 1 " in g.notes[0]
    toro = read_g2o(os.path.join(GTSAM_DATA, "w100.graph"))      # TORO's order: no note
    assert toro.notes == ()
    np.testing.assert_array_equal(toro.information[0], np.eye(3))


@pytest.mark.parametrize("text, message", [
    (SQUARE.replace("100 0 400\nEDGE_SE2 2 3", "100 0\nEDGE_SE2 2 3"), r"^line 6: EDGE_SE2 needs 11 numbers, found 10$"),
    ("# x\n" + SQUARE.replace("100 0 400\nEDGE_SE2 2 3", "100 0\nEDGE_SE2 2 3"), r"^line 7: EDGE_SE2 needs 11"),
    (SQUARE.replace("VERTEX_SE2 2 1 1", "VERTEX_SE2 2 1 one"), r"^line 3: VERTEX_SE2: 'one' is not a number$"),
    (SQUARE + "EDGE_SE2\n", r"^line 9: EDGE_SE2 needs 11 numbers, found 0$"),
    (SQUARE.replace("VERTEX_SE2 2 1 1", "VERTEX_SE2 2 1 nan"), r"^line 3: VERTEX_SE2: a number is not finite$"),
    (SQUARE.replace("EDGE_SE2 3 0", "EDGE_SE2 3 -1"), r"^line 8: EDGE_SE2: id -1 is not a non-negative integer$"),
    (SQUARE.replace("VERTEX_SE2 3 ", "VERTEX_SE2 3.5 "), r"^line 4: VERTEX_SE2: id 3.5 is not a non-negative"),
    (SQUARE.replace("EDGE_SE2 1 2 1 0 1.5707963267948966 100 0 0", "EDGE_SE2 1 2 1 0 1.5707963267948966 100 0 300"),
     r"^line 6 \(EDGE_SE2\): the information matrix is not positive semidefinite$"),
    (SQUARE + "VERTEX_SE3:QUAT 9 0 0 0 0 0 0 1\n",
     r"^mixes 2D lines \(VERTEX_SE2 on line 1\) and 3D lines \(VERTEX_SE3:QUAT on line 9\)$"),
    ("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 0 0 0 0 0 0 0\n",
     r"^line 2 \(VERTEX_SE3:QUAT\): the quaternion is zero$"),
    ("EDGE3 0 1 0 0 0 0 0 0\n", r"^line 1: EDGE3 needs 29 numbers, found 8$"),
    ("hello\nworld\n", r"^no pose-graph lines"),
])
def test_a_broken_file_names_its_line(tmp_path, text, message):
    with pytest.raises(G2oError, match=message):
        _read_text(tmp_path, text)


def test_odometry_chain_grows_from_known_rows(square):
    g = square.with_poses(square.rotations, square.translations + [[0, 0], [0, 0], [7, 7], [0, 0]])
    known = np.array([True, True, True, False])
    _, t = odometry_chain(g, known=known)
    np.testing.assert_allclose(t[:3], g.translations[:3])                   # known rows keep theirs
    # row 3 hangs from its nearest known neighbour over odometry (2 -> 3), i.e. from the moved row 2
    np.testing.assert_allclose(t[3], [7, 8], atol=1e-12)
