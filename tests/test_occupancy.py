"""The occupancy grid from 2D scans: exact cells for one beam, a simulated room, a real
Intel segment (walls where the scans end, free space along the beams, unknown beyond and
outside), and the PNG decoding to the grid."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from maps.occupancy import FREE, OCCUPIED, PNG_KEY, UNKNOWN, OccupancyConfig, occupancy_grid, place_scans
from tests.intel_segment import intel_segment


def _room_scan(at, theta=0.0, half=(4.0, 3.0), n=360):
    """Points (robot frame) of a 360-deg scan from pose (at, theta) in a room of half-size ``half``."""
    b = -np.pi + 2 * np.pi * np.arange(n) / n                 # bearings in the robot frame
    d = np.column_stack([np.cos(b + theta), np.sin(b + theta)])
    with np.errstate(divide="ignore"):
        t = (np.where(d > 0, half, -np.asarray(half)) - np.asarray(at)) / d
    return np.abs(t).min(1)[:, None] * np.column_stack([np.cos(b), np.sin(b)])


def _states_at(g, xy):
    rc = g.cell_of(xy)
    return g.states()[rc[..., 0], rc[..., 1]]


def test_one_beam_marks_exact_cells():
    cfg = OccupancyConfig(resolution=0.1, end_gap=0.0, margin=0.3)
    g = occupancy_grid(np.array([[0.05, 0.05, 0.0]]), [np.array([[1.0, 0.0]])], cfg)
    row = g.cell_of([0.05, 0.05])[0]
    s = g.states()
    c0, c_end = g.cell_of([0.05, 0.05])[1], g.cell_of([1.05, 0.05])[1]
    assert c_end - c0 == 10
    assert np.all(s[row, c0:c_end] == FREE) and s[row, c_end] == OCCUPIED
    assert np.all(s[row, c_end + 1:] == UNKNOWN) and np.all(s[row, :c0] == UNKNOWN)
    assert np.all(np.delete(s, row, axis=0) == UNKNOWN)      # nothing off the beam's row
    assert g.passes.sum() == 10 and g.hits.sum() == 1        # one sample per crossed cell


def test_simulated_room_walls_free_inside_unknown_outside():
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.3], [-2.0, -1.0, -1.2]])
    scans = [_room_scan(p[:2], p[2]) for p in poses]
    g = occupancy_grid(poses, scans)
    ends, _ = place_scans(poses, scans)
    assert np.mean(_states_at(g, ends) == OCCUPIED) > 0.97
    xs, ys = np.meshgrid(np.arange(-3.6, 3.6, 0.05), np.arange(-2.6, 2.6, 0.05))
    inside = np.column_stack([xs.ravel(), ys.ravel()])
    assert np.mean(_states_at(g, inside) == FREE) > 0.97
    x0, y0, x1, y1 = g.extent
    cx, cy = np.meshgrid(np.arange(x0 + 0.01, x1, 0.05), np.arange(y0 + 0.01, y1, 0.05))
    centres = np.column_stack([cx.ravel(), cy.ravel()])
    outside = centres[(np.abs(centres[:, 0]) > 4.15) | (np.abs(centres[:, 1]) > 3.15)]
    assert len(outside) and np.all(_states_at(g, outside) == UNKNOWN)
    # the evidence is a sum: any order of the scans gives the same grid
    h = occupancy_grid(poses[::-1], scans[::-1])
    np.testing.assert_array_equal(h.log_odds, g.log_odds)
    # and chunking (a memory bound) changes nothing
    c = occupancy_grid(poses, scans, OccupancyConfig(chunk_samples=1000))
    np.testing.assert_array_equal(c.log_odds, g.log_odds)


@pytest.mark.realdata
def test_intel_segment(data_dir):
    from pipelines.records import map_occupancy

    _, m, _ = intel_segment(data_dir)
    g = map_occupancy(m)
    assert g.resolution == 0.05
    poses = m.poses()
    ends, counts = place_scans(poses, [k.points for k in m.keyframes])
    start = np.repeat(poses[:, :2], counts, axis=0)
    d = ends - start
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    # walls where the scans end (94 %), free space along the beams (99.9 %)
    assert np.mean(_states_at(g, ends) == OCCUPIED) > 0.9
    assert np.mean(_states_at(g, start + 0.5 * d) == FREE) > 0.99
    # behind the returns mostly unknown (89 % at 30 cm: the rest is seen from elsewhere)
    behind = g.cell_of(ends + 0.3 * u)
    ok = (behind >= 0).all(1) & (behind[:, 0] < g.shape[0]) & (behind[:, 1] < g.shape[1])
    assert np.mean(g.states()[behind[ok, 0], behind[ok, 1]] == UNKNOWN) > 0.8
    # unobserved cells are unknown, and most of the lab's bounding box is
    s = g.states()
    assert np.all(s[(g.hits == 0) & (g.passes == 0)] == UNKNOWN)
    assert np.mean(s == UNKNOWN) > 0.5 and (s == OCCUPIED).sum() > 1000


def test_png_decodes_to_the_grid(tmp_path):
    from PIL import Image

    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.3]])
    g = occupancy_grid(poses, [_room_scan(p[:2], p[2]) for p in poses])
    data = g.to_png(tmp_path / "m.png")
    assert (tmp_path / "m.png").read_bytes() == data
    with Image.open(io.BytesIO(data)) as im:
        assert im.size == (g.shape[1], g.shape[0])
        grey = np.asarray(im.convert("L"))
        ref = json.loads(im.text[PNG_KEY])
    expect = {FREE: 254, OCCUPIED: 0, UNKNOWN: 205}
    s = g.states()
    np.testing.assert_array_equal(grey[::-1], np.vectorize(expect.get)(s).astype(np.uint8))   # north up
    assert ref == {"origin": list(g.origin), "resolution": 0.05, "width": g.shape[1], "height": g.shape[0]}
    yaml = g.map_server_yaml("m.png")
    assert "image: m.png" in yaml and f"origin: [{g.origin[0]:.6f}, {g.origin[1]:.6f}, 0.0]" in yaml
