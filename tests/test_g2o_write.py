"""write_g2o: the real pose graphs round-trip through read_g2o; `zenloc graph optimize`
loads a g2o file into the batch solver and writes the optimized graph."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from graph.batch import BatchConfig, ate_rmse, solve
from evaluation.posegraphs import inject_false_loops
from formats.g2o import read_g2o, write_g2o
from graph.g2o import to_factor_graph, to_values
from service.cli import app

runner = CliRunner()
pytestmark = pytest.mark.realdata


def _same(a, b, poses=True):
    assert (a.dim, a.num_poses, a.num_edges) == (b.dim, b.num_poses, b.num_edges)
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_array_equal(a.i, b.i)
    np.testing.assert_array_equal(a.j, b.j)
    np.testing.assert_allclose(a.rel_translations, b.rel_translations, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(a.rel_rotations, b.rel_rotations, atol=1e-13)
    np.testing.assert_array_equal(a.information, b.information)
    if poses:
        np.testing.assert_allclose(a.translations, b.translations, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(a.rotations, b.rotations, atol=1e-13)


@pytest.mark.parametrize("name", ["intel", "manhattan", "tinyGrid3D", "parking-garage"])
def test_real_files_round_trip(tmp_path, data_dir, name):
    g = read_g2o(data_dir / "posegraphs" / f"{name}.g2o")
    write_g2o(tmp_path / "out.g2o", g)
    h = read_g2o(tmp_path / "out.g2o")
    _same(g, h)          # manhattan has no vertices: its odometry chain is written and read back
    assert h.has_initial
    tags = {line.split(maxsplit=1)[0] for line in (tmp_path / "out.g2o").read_text().splitlines()}
    assert tags == ({"VERTEX_SE2", "EDGE_SE2"} if g.dim == 2 else {"VERTEX_SE3:QUAT", "EDGE_SE3:QUAT"})


def test_intel_lines_are_written_as_they_were_read(tmp_path, data_dir):
    src = data_dir / "posegraphs" / "intel.g2o"
    write_g2o(tmp_path / "out.g2o", read_g2o(src))
    # 15 significant digits give back the file's own numbers: the same text, line for line
    assert (tmp_path / "out.g2o").read_text().split() == src.read_text().split()


def _error(g, graph_file):
    """gtsam's error of g's edges at the poses of graph_file."""
    h = read_g2o(graph_file)
    return to_factor_graph(g).error(to_values(g, h.rotations, h.translations))


def test_graph_optimize_intel(tmp_path, data_dir):
    src = data_dir / "posegraphs" / "intel.g2o"
    res = runner.invoke(app, ["graph", "optimize", str(src), str(tmp_path / "opt.g2o"), "--no-progress"])
    assert res.exit_code == 0, res.output
    g, out = read_g2o(src), read_g2o(tmp_path / "opt.g2o")
    _same(g, out, poses=False)
    r = solve(g)
    np.testing.assert_allclose(out.translations, r.translations, atol=1e-9)
    before, after = _error(g, src), _error(g, tmp_path / "opt.g2o")
    assert after == pytest.approx(r.error, rel=1e-6) and after < 0.1 * before   # 22.5 from 277
    assert "1728 poses, 2512 edges (2D)" in res.output


def test_graph_optimize_3d_and_robust(tmp_path, data_dir):
    src = data_dir / "posegraphs" / "tinyGrid3D.g2o"
    assert runner.invoke(app, ["graph", "optimize", str(src), str(tmp_path / "o3.g2o"), "--no-progress"]).exit_code == 0
    g = read_g2o(src)
    assert _error(g, tmp_path / "o3.g2o") <= _error(g, src) + 1e-9
    # false loops written with write_g2o, solved robustly: OUT keeps (nearly) only true edges
    g = read_g2o(data_dir / "posegraphs" / "intel.g2o")
    bad, false = inject_false_loops(g, 0.2, np.random.default_rng(3))
    write_g2o(tmp_path / "bad.g2o", bad)
    res = runner.invoke(app, ["graph", "optimize", str(tmp_path / "bad.g2o"), str(tmp_path / "fixed.g2o"),
                              "--robust", "--no-progress"])
    assert res.exit_code == 0, res.output
    fixed = read_g2o(tmp_path / "fixed.g2o")
    kept = {(a, b) for a, b in zip(fixed.ids[fixed.i].tolist(), fixed.ids[fixed.j].tolist())}
    false_pairs = {(a, b) for a, b in zip(bad.ids[bad.i[false]].tolist(), bad.ids[bad.j[false]].tolist())}
    assert len(kept & false_pairs) <= 2 and fixed.num_edges >= 0.95 * g.num_edges
    assert ate_rmse(solve(g, BatchConfig()).translations, fixed.translations) < 0.05   # 0.028 m


def test_graph_optimize_errors(tmp_path):
    assert runner.invoke(app, ["graph", "optimize", str(tmp_path / "none.g2o"), str(tmp_path / "o.g2o")]).exit_code == 6
    (tmp_path / "junk.g2o").write_text("hello\n")
    res = runner.invoke(app, ["graph", "optimize", str(tmp_path / "junk.g2o"), str(tmp_path / "o.g2o")])
    assert res.exit_code == 6 and "cannot read" in res.output
