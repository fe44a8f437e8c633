"""`zenloc graph optimize` on awkward but valid pose graphs: never an internal error, and never
a higher error than plain gtsam LM from the file's own guess.

The two failures this guards against (held-out benchmark graphs): LAGO's default spanning tree
(its "odometric path" of consecutive keys) raised IndexError: map::at as soon as the
consecutive ids did not chain the whole graph (ids with gaps, a missing odometry edge, a vertex
without edges, a second component); InitializePose3 raised IndeterminateSystemException when a
connected component had no prior. Each layout is built synthetically here, in 2D and 3D, and
solved through the CLI; gtsam's own Data graphs are extra real inputs.
"""

from __future__ import annotations

import os
from dataclasses import replace

import gtsam
import numpy as np
import pytest
from typer.testing import CliRunner

from graph.batch import BatchConfig, SolveError, _gauge, _priors, chordal_initial, solve
from formats.g2o import read_g2o
from graph.g2o import to_factor_graph, to_values
from service.cli import app

GTSAM_DATA = os.path.join(os.path.dirname(gtsam.__file__), "Data")
runner = CliRunner()

# ---------------------------------------------------------------- synthetic graphs

_INFO_2D = "100 0 0 100 0 400"
_INFO_3D = " ".join("%g" % (100 if r == c and r < 3 else 400 if r == c else 0) for r in range(6) for c in range(r, 6))


def _truth(n: int, dim: int, shift: float = 0.0):
    """n poses around a circle of radius 5 (3D: with a z wave and small tilts)."""
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        if dim == 2:
            out.append(gtsam.Pose2(5 * np.cos(a) + shift, 5 * np.sin(a), a + np.pi / 2))
        else:
            R = gtsam.Rot3.Ypr(a + np.pi / 2, 0.1 * np.sin(3 * a), 0.05 * np.cos(2 * a))
            out.append(gtsam.Pose3(R, np.array([5 * np.cos(a) + shift, 5 * np.sin(a), 0.5 * np.sin(2 * a)])))
    return out


def _noisy(pose, dim: int, rng, sigma: float):
    d = rng.normal(0, sigma, 3 if dim == 2 else 6)
    return pose.compose(gtsam.Pose2.Expmap(d) if dim == 2 else gtsam.Pose3.Expmap(d))


def _vertex(dim: int, key: int, p) -> str:
    if dim == 2:
        return f"VERTEX_SE2 {key} {p.x():.9g} {p.y():.9g} {p.theta():.9g}"
    q = p.rotation().toQuaternion()
    t = p.translation()
    return f"VERTEX_SE3:QUAT {key} {t[0]:.9g} {t[1]:.9g} {t[2]:.9g} {q.x():.9g} {q.y():.9g} {q.z():.9g} {q.w():.9g}"


def _edge(dim: int, a: int, b: int, z) -> str:
    if dim == 2:
        return f"EDGE_SE2 {a} {b} {z.x():.9g} {z.y():.9g} {z.theta():.9g} {_INFO_2D}"
    q = z.rotation().toQuaternion()
    t = z.translation()
    return (f"EDGE_SE3:QUAT {a} {b} {t[0]:.9g} {t[1]:.9g} {t[2]:.9g} {q.x():.9g} {q.y():.9g} {q.z():.9g} {q.w():.9g} "
            f"{_INFO_3D}")


def _ring(dim: int, rng, n: int = 30, ids=None, shift: float = 0.0, loops: int = 6, guess: str = "odometry",
          skip_odometry: tuple = (), reverse: int = 0):
    """(vertex lines, edge lines) of a noisy ring: odometry k -> k+1 (except skip_odometry),
    `loops` closures k -> k + n/2 and n-1 -> 0; every `reverse`-th edge written the other way
    round (j i, inverse measurement). guess: "odometry" (dead reckoning of the measurements),
    "identity", or "truth"."""
    ids = list(range(n)) if ids is None else list(ids)
    truth = _truth(n, dim, shift)
    pairs = [(k, k + 1) for k in range(n - 1) if k not in skip_odometry] + [(n - 1, 0)]
    pairs += [(k, (k + n // 2) % n) for k in range(0, n, max(1, n // max(loops, 1)))][:loops]
    z = {p: _noisy(truth[p[0]].between(truth[p[1]]), dim, rng, 0.02) for p in pairs}
    if guess == "identity":
        poses = [gtsam.Pose2() if dim == 2 else gtsam.Pose3()] * n
    elif guess == "truth":
        poses = truth
    else:
        poses = [truth[0]]
        for k in range(n - 1):
            poses.append(poses[-1].compose(z[(k, k + 1)] if (k, k + 1) in z else truth[k].between(truth[k + 1])))
    vertices = [_vertex(dim, ids[k], poses[k]) for k in range(n)]
    edges = [_edge(dim, ids[b], ids[a], m.inverse()) if reverse and n_ % reverse == 0 else _edge(dim, ids[a], ids[b], m)
             for n_, ((a, b), m) in enumerate(z.items())]
    return vertices, edges


def _case(kind: str, dim: int, rng) -> str:
    """The text of a g2o file of one awkward layout."""
    if kind == "gapped ids":                       # no two ids consecutive: no odometric path at all
        v, e = _ring(dim, rng, ids=[10 * k + 3 for k in range(30)])
        lines = v + e
    elif kind == "two components":
        v1, e1 = _ring(dim, rng)
        v2, e2 = _ring(dim, rng, ids=range(100, 130), shift=20.0)
        lines = v1 + v2 + e1 + e2
    elif kind == "two components, identity guess":
        v1, e1 = _ring(dim, rng, guess="identity")
        v2, e2 = _ring(dim, rng, ids=range(30, 60), shift=20.0, guess="identity")
        lines = v1 + v2 + e1 + e2                  # ids contiguous 0..59, no edge 29 -> 30
    elif kind == "edges before vertices":
        v, e = _ring(dim, rng)
        lines = e + v
    elif kind == "vertex without edges":
        v, e = _ring(dim, rng)
        lines = v + [_vertex(dim, 30, _truth(1, dim, 3.0)[0])] + e
    elif kind == "undeclared vertex":              # an edge uses id 7, no VERTEX line declares it
        v, e = _ring(dim, rng)
        lines = v[:7] + v[8:] + e
    elif kind == "repeated vertex":
        v, e = _ring(dim, rng)
        lines = v[:5] + [_vertex(dim, 5, _truth(1, dim, 3.0)[0])] + v[5:] + e   # the later line wins
    elif kind == "comments, FIX, blank lines, CRLF":
        v, e = _ring(dim, rng)
        return "\r\n".join(["# written by hand", "FIX 0", ""] + v[:10] + ["# more", "   "] + v[10:] + e) + "\r\n"
    elif kind == "shuffled, duplicate and reversed edges":
        v, e = _ring(dim, rng, reverse=3)
        lines = v + e + e[:3]
        rng.shuffle(lines)
    elif kind == "broken odometry chain":          # 9 -> 10 missing: the chain is bridged by a loop
        v, e = _ring(dim, rng, skip_odometry=(9,))
        lines = v + e
    else:
        raise ValueError(kind)
    return "\n".join(lines) + "\n"


KINDS = ["gapped ids", "two components", "two components, identity guess", "edges before vertices",
         "vertex without edges", "undeclared vertex", "repeated vertex", "comments, FIX, blank lines, CRLF",
         "shuffled, duplicate and reversed edges", "broken odometry chain"]


def _plain_lm_error(g) -> float:
    """Plain gtsam LM from the file's guess (gtsam's default parameters, a prior on the first
    id at its file pose), as gtsam's error of the edges."""
    graph = to_factor_graph(g)
    edges = to_factor_graph(g)
    k = int(g.ids[0])
    if g.dim == 2:
        graph.add(gtsam.PriorFactorPose2(k, to_values(g).atPose2(k), gtsam.noiseModel.Unit.Create(3)))
    else:
        graph.add(gtsam.PriorFactorPose3(k, to_values(g).atPose3(k), gtsam.noiseModel.Unit.Create(6)))
    return edges.error(gtsam.LevenbergMarquardtOptimizer(graph, to_values(g)).optimize())


def _edges_error_of_file(g, path) -> float:
    h = read_g2o(path)
    np.testing.assert_array_equal(h.ids, g.ids)
    return to_factor_graph(g).error(to_values(g, h.rotations, h.translations))


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("kind", KINDS)
def test_graph_optimize_takes_every_layout(tmp_path, kind, dim):
    src, out = tmp_path / "in.g2o", tmp_path / "out.g2o"
    src.write_text(_case(kind, dim, np.random.default_rng(KINDS.index(kind))))
    res = runner.invoke(app, ["graph", "optimize", str(src), str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "internal error" not in res.output
    g = read_g2o(src)
    ours = _edges_error_of_file(g, out)
    plain = _plain_lm_error(g)
    # LM's relative tolerance (1e-6) is the resolution of "equal"
    assert ours <= plain * (1 + 1e-6) + 1e-9, (kind, ours, plain, res.output)
    if "components" in kind:
        assert "2 connected components" in res.output
    if kind in ("undeclared vertex", "repeated vertex"):
        assert "note:" in res.output


@pytest.mark.parametrize("dim", [2, 3])
def test_two_components_are_each_solved_as_alone(tmp_path, dim):
    # One graph of two rings = the two rings solved apart (their errors add up).
    rng = np.random.default_rng(7)
    v1, e1 = _ring(dim, rng, guess="identity")
    v2, e2 = _ring(dim, rng, ids=range(30, 60), shift=20.0, guess="identity")
    paths = []
    for name, lines in (("both", v1 + v2 + e1 + e2), ("one", v1 + e1), ("two", v2 + e2)):
        paths.append(tmp_path / f"{name}.g2o")
        paths[-1].write_text("\n".join(lines) + "\n")
    both, one, two = (solve(read_g2o(p)) for p in paths)
    assert both.components == 2 and both.init == "chordal"
    assert both.error == pytest.approx(one.error + two.error, rel=1e-5)


@pytest.mark.parametrize("dim", [2, 3])
def test_many_small_components(tmp_path, dim):
    # 200 pieces of 3 poses (ids with gaps between pieces) and 50 lone vertices: one anchor each.
    rng = np.random.default_rng(2)
    lines = []
    for piece in range(200):
        v, e = _ring(dim, rng, n=3, ids=[10 * piece + k for k in range(3)], loops=0, shift=piece)
        lines += v + e
    lines += [_vertex(dim, 5000 + k, _truth(1, dim, k)[0]) for k in range(50)]
    p = tmp_path / "pieces.g2o"
    p.write_text("\n".join(lines) + "\n")
    g = read_g2o(p)
    r = solve(g)
    assert r.components == 250 and r.init == "chordal"
    assert r.error <= _plain_lm_error(g) * (1 + 1e-6) + 1e-9
    # lone vertices stay as in the file, up to one rigid motion (the chordal gauge: row 0 at the identity)
    def dist(t):
        return np.linalg.norm(t[-50:] - t[-50], axis=1)

    np.testing.assert_allclose(dist(r.translations), dist(g.translations), atol=1e-9)


# ---------------------------------------------------------------- the gtsam failures, pinned down

def _single_prior_graph(g):
    graph = to_factor_graph(g)
    k = int(g.ids[0])
    if g.dim == 2:
        graph.add(gtsam.PriorFactorPose2(k, gtsam.Pose2(), gtsam.noiseModel.Unit.Create(3)))
    else:
        graph.add(gtsam.PriorFactorPose3(k, gtsam.Pose3(), gtsam.noiseModel.Unit.Create(6)))
    return graph


@pytest.mark.parametrize("kind", ["gapped ids", "two components", "vertex without edges", "broken odometry chain"])
def test_lago_default_tree_raises_map_at_and_ours_does_not(tmp_path, kind):
    p = tmp_path / "g.g2o"
    p.write_text(_case(kind, 2, np.random.default_rng(0)))
    g = read_g2o(p)
    graph = _single_prior_graph(g)
    if kind == "vertex without edges":             # the vertex is only in the prior's key set
        graph.add(gtsam.PriorFactorPose2(int(g.ids[-1]), gtsam.Pose2(), gtsam.noiseModel.Unit.Create(3)))
    with pytest.raises(IndexError, match="map::at"):
        gtsam.lago.initialize(graph)              # what the old chordal_initial called
    values = chordal_initial(g, _priors(g, _gauge(g, "chordal")))
    assert values.size() == g.num_poses


def test_initialize_pose3_with_one_prior_for_two_components_is_indeterminate(tmp_path):
    p = tmp_path / "g.g2o"
    p.write_text(_case("two components, identity guess", 3, np.random.default_rng(0)))
    g = read_g2o(p)
    with pytest.raises(RuntimeError, match="Indeterminate"):
        gtsam.InitializePose3.initialize(_single_prior_graph(g))
    priors = _priors(g, _gauge(g, "chordal"))
    assert len(priors) == 2
    assert chordal_initial(g, priors).size() == g.num_poses


# ---------------------------------------------------------------- fallbacks

@pytest.fixture
def ring2d(tmp_path):
    p = tmp_path / "ring.g2o"
    p.write_text(_case("edges before vertices", 2, np.random.default_rng(3)))
    return read_g2o(p)


def test_a_failing_initialization_falls_back_to_the_file_guess(ring2d, monkeypatch):
    from graph import batch

    def broken(*args, **kwargs):
        raise IndexError("map::at")

    monkeypatch.setattr(batch, "chordal_initial", broken)
    r = solve(ring2d)
    assert r.init == "file" and r.attempts[0].failure == "IndexError: map::at"
    assert r.init_summary() == "file (chordal failed: IndexError: map::at)"
    assert r.error == pytest.approx(_plain_lm_error(ring2d), rel=1e-5)


def test_when_nothing_converges_the_cli_says_why(tmp_path, ring2d, monkeypatch):
    class Failing:
        def __init__(self, *args):
            pass

        def error(self):
            return 1.0

        def optimize(self):
            raise RuntimeError("Indeterminate linear system detected while working near variable 3")

    monkeypatch.setattr(gtsam, "LevenbergMarquardtOptimizer", Failing)
    with pytest.raises(SolveError, match="chordal: RuntimeError: Indeterminate.*file: .*odometry: "):
        solve(ring2d)
    src = tmp_path / "ring.g2o"
    res = runner.invoke(app, ["graph", "optimize", str(src), str(tmp_path / "o.g2o"), "--no-progress"])
    assert res.exit_code == 6, res.output
    assert "cannot optimize" in res.output and "no initialization converged" in res.output
    assert "internal error" not in res.output


def test_a_file_guess_better_than_chordal_is_tried_and_kept(tmp_path):
    # The file's guess is the truth: LM from it starts below the chordal result's error, so it
    # runs too (even on a graph too big to be "cheap") and the lower error wins.
    rng = np.random.default_rng(11)
    v, e = _ring(2, rng, n=400, loops=40, guess="truth")
    p = tmp_path / "truth.g2o"
    p.write_text("\n".join(v + e) + "\n")
    g = read_g2o(p)
    r = solve(g, BatchConfig(compare_dof=0))
    assert [a.init for a in r.attempts] == ["chordal", "file"]
    assert r.error == min(a.error for a in r.attempts)
    assert r.error <= _plain_lm_error(g) * (1 + 1e-6)
    only = solve(g, BatchConfig(compare_file="never"))
    assert [a.init for a in only.attempts] == ["chordal"]


@pytest.mark.parametrize("text, line", [("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0\n", "line 2: EDGE_SE2 needs 11"),
                                        ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 0 0 x\n", "line 2: VERTEX_SE2: 'x'"),
                                        ("EDGE_SE2 0 1 1 0 0 1 0 0 1 0 -1\n", "line 1 (EDGE_SE2): the information")])
def test_a_broken_file_is_a_data_error_naming_its_line(tmp_path, text, line):
    p = tmp_path / "bad.g2o"
    p.write_text(text)
    res = runner.invoke(app, ["graph", "optimize", str(p), str(tmp_path / "o.g2o"), "--no-progress"])
    assert res.exit_code == 6 and "cannot read" in res.output and line in res.output, res.output
    assert "internal error" not in res.output


def test_vertices_only_file_is_returned_as_it_is(tmp_path):
    p = tmp_path / "v.g2o"
    p.write_text("VERTEX_SE2 4 1 2 0.5\nVERTEX_SE2 9 3 4 -0.5\n")
    res = runner.invoke(app, ["graph", "optimize", str(p), str(tmp_path / "o.g2o"), "--no-progress"])
    assert res.exit_code == 0, res.output
    out = read_g2o(tmp_path / "o.g2o")
    np.testing.assert_allclose(out.translations, [[1, 2], [3, 4]])


def test_robust_mode_takes_two_components_with_gapped_ids(tmp_path):
    rng = np.random.default_rng(5)
    v1, e1 = _ring(2, rng, n=60, loops=12, ids=[3 * k for k in range(60)])
    v2, e2 = _ring(2, rng, n=60, loops=12, ids=[1000 + 3 * k for k in range(60)], shift=20.0)
    p = tmp_path / "g.g2o"
    p.write_text("\n".join(v1 + v2 + e1 + e2) + "\n")
    res = runner.invoke(app, ["graph", "optimize", str(p), str(tmp_path / "o.g2o"), "--robust", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "internal error" not in res.output
    g = read_g2o(p)
    r = solve(g, BatchConfig(robust=True))
    assert r.components == 2
    assert r.kept[g.odometry].all() and g.odometry.sum() == 2 * 59   # rows, not ids, make the chain


# ---------------------------------------------------------------- gtsam's own Data graphs

# The pose graphs among gtsam's Data files (the rest are landmarks, bundle adjustment, IMU, QP).
GTSAM_POSEGRAPHS = ["w100.graph", "example.graph", "noisyToyGraph.txt", "pose2example.txt", "w100_30.g2o",
                    "victoriaPark_reduced_1k.g2o", "cityTrees_reduced_1k.g2o", "Klaus3.g2o", "toyExample.g2o",
                    "pose3example.txt", "pose3example-grid.txt", "pose3example-offdiagonal.txt",
                    "simpleGraph10gradIter.txt", "pose3Localizationexample.txt",
                    "known_landmark_localization_20.g2o", "sphere2500.txt"]


@pytest.mark.parametrize("name", GTSAM_POSEGRAPHS)
def test_gtsam_data_graphs_solve_no_worse_than_plain_lm(name):
    g = read_g2o(os.path.join(GTSAM_DATA, name))
    r = solve(g)
    assert np.isfinite(r.error) and r.rotations.shape[0] == g.num_poses
    assert r.error <= _plain_lm_error(g) * (1 + 1e-6) + 1e-9, r.init_summary()


def test_w10000_with_gapped_ids_reaches_the_same_optimum():
    # The held-out map::at on a real graph: w10000 with its ids spread out (k -> 3k + 7) has no
    # two consecutive keys, so LAGO's default tree cannot be built.
    g = read_g2o(os.path.join(GTSAM_DATA, "w10000.graph"))
    spread = replace(g, ids=3 * g.ids + 7)
    with pytest.raises(IndexError, match="map::at"):
        gtsam.lago.initialize(_single_prior_graph(spread))
    a, b = solve(g), solve(spread)
    assert b.init == a.init == "chordal"
    assert b.error == pytest.approx(a.error, rel=1e-6)


def test_victoria_park_ids_have_gaps_and_its_chain_survives():
    # Landmark ids were taken out of this file: 1000 poses with ids up to 1054. LAGO's default
    # tree fails on it (map::at, the held-out failure); rows keep the odometry chain.
    g = read_g2o(os.path.join(GTSAM_DATA, "victoriaPark_reduced_1k.g2o"))
    assert g.ids[-1] == 1054 and g.num_poses == 1000 and g.odometry.all()
    with pytest.raises(IndexError):
        gtsam.lago.initialize(_single_prior_graph(g))
    r = solve(g, BatchConfig(compare_file="never"))
    assert r.init == "chordal" and r.error < 1e-12           # a tree: every edge met exactly


# ---------------------------------------------------------------- the shared benchmark graphs

SHARED = ["intel", "MIT", "FR079", "M3500", "manhattan", "kitti_00", "smallGrid3D", "tinyGrid3D", "sphere2500",
          "parking-garage", "city10000"]


@pytest.mark.realdata
@pytest.mark.parametrize("name", SHARED)
def test_shared_graphs_no_worse_than_plain_gtsam_lm_from_the_file(data_dir, name):
    """gtsam's own reader and LM (default parameters, a prior on the first key at its file
    pose) from the file's guess (manhattan, kitti_00: no vertices, gtsam composes the edges in
    file order), against our result, both as gtsam's error of gtsam's factors."""
    path = data_dir / "posegraphs" / f"{name}.g2o"
    g = read_g2o(path)
    graph, initial = gtsam.readG2o(str(path), g.dim == 3)
    edges = gtsam.NonlinearFactorGraph(graph)
    k = min(graph.keys())
    if g.dim == 2:
        graph.add(gtsam.PriorFactorPose2(k, initial.atPose2(k), gtsam.noiseModel.Unit.Create(3)))
    else:
        graph.add(gtsam.PriorFactorPose3(k, initial.atPose3(k), gtsam.noiseModel.Unit.Create(6)))
    plain = edges.error(gtsam.LevenbergMarquardtOptimizer(graph, initial).optimize())
    r = solve(g)
    ours = edges.error(r.values)
    assert ours == pytest.approx(r.error, rel=1e-9)
    assert ours <= plain * (1 + 1e-6), (ours, plain, r.init_summary())
