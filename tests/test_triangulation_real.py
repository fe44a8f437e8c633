"""Real turntable scanner images (shared/data/triangulation): a subset of steps -> one cloud whose
bare turntable surface is a plane (see benchmarks/bench_triangulation_real.py for the pipeline)."""

import numpy as np
import pytest

from benchmarks.bench_triangulation_real import STEP_DEG, reconstruct, setup, surface_plane  # noqa: E402

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def scan(data_dir):
    tri = data_dir / "triangulation"
    if not (tri / "scan_subset").is_dir():
        pytest.fail(f"no triangulation data in {tri}", pytrace=False)
    steps = tuple(range(1, 320, 32))                      # 10 of the 80 steps, 36 deg apart
    scanner, table, info = setup(steps, tri)
    cloud, _, _ = reconstruct(steps, scanner, table, data=tri)
    return table, info, cloud


def test_turntable_from_markers(scan):
    table, info, _ = scan
    assert abs(table.deg_per_step) == pytest.approx(STEP_DEG, abs=0.01)
    assert table.centre_rms < 0.003
    assert info["line_rms_m"] < 0.001                         # the laser on the bare table is a line
    assert abs(info["axis_to_sheet_m"]) < 0.01                 # the sheet passes by the axis


def test_shipped_laser_plane_does_not_fit(scan):
    _, info, _ = scan
    assert info["shipped"]["best_offset_m"] > 0.01 and info["shipped"]["rays_in_front"] < 0.2


def test_turntable_surface_is_a_plane(scan):
    _, _, cloud = scan
    sp = surface_plane(cloud)
    assert sp["points"] > 300
    assert sp["rms_m"] <= 0.002
    assert sp["tilt_deg"] < 1.0 and abs(sp["offset_m"]) < 0.002
    r = np.hypot(cloud[:, 0], cloud[:, 1])
    assert ((r < 0.1) & (cloud[:, 2] > 0.02)).sum() > 1000     # the object stands on it
