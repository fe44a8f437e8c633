"""Place recognition (frontends/place.py): descriptors, retrieval with a heading hypothesis,
and the loop closer's use of them (graph/loops.py place_gate, strict confirmation)."""

import time

import numpy as np
import pytest

from frontends.place import PlaceConfig, PlaceRecognizer, describe_place, ring_count
from graph.loops import ConsistencyConfig, LoopConsistency, place_gate
from proto.factors import RelativePoseFactor
from proto.se2 import between
from tests.sim2d import SICK_361, ring_building, scan_points

WALLS = ring_building()


def _scan(pose, seed=0, angles=SICK_361):
    return scan_points(WALLS, pose, angles, 20.0, 0.01, np.random.default_rng(seed))


def test_descriptor_shape_comes_from_the_sensor_range_and_is_fast():
    cfg = PlaceConfig()
    pts = _scan((12.0, -3.0, 0.3))
    d = describe_place(pts, cfg, 20.0)
    assert d.grid.shape == (ring_count(cfg, 20.0), cfg.sectors) == (20, 60)
    assert describe_place(pts, cfg, 5.6).grid.shape[0] == 8          # a short-range sensor: fewer rings
    # a 180-deg laser sees half the sectors; the rest are masked, not empty
    assert 0.4 < d.mask.mean() < 0.6
    assert np.all(d.grid[:, ~d.mask] == 0) and d.grid.max() <= 1.0
    times = []
    for i in range(30):
        t = time.perf_counter()
        describe_place(pts, cfg, 40.0)
        times.append(time.perf_counter() - t)
    assert np.median(times) < 2e-3, f"{np.median(times) * 1e3:.2f} ms per descriptor"


def test_the_hall_is_found_from_a_metre_away_with_its_heading():
    pr = PlaceRecognizer(PlaceConfig(), 20.0)
    stored = [(12.0, 1.2, 0.0), (30.0, 1.2, 0.0), (48.8, 15.0, np.pi / 2), (25.0, 28.6, np.pi), (1.1, 15.0, -np.pi / 2)]
    for i, p in enumerate(stored):
        pr.add(pr.describe(_scan(p, i)))
    query = np.array([12.8, 0.9, np.radians(-25.0)])
    found = pr.query(pr.describe(_scan(query, 9)), len(pr))
    assert found and found[0].row == 0
    truth = between(np.array(stored[0]), query)[2]
    assert abs(found[0].heading - truth) < found[0].heading_window
    assert found[0].similarity > 0.8


def test_queries_see_only_rows_below_end():
    pr = PlaceRecognizer(PlaceConfig(), 20.0)
    for i in range(5):
        pr.add(pr.describe(_scan((12.0 + 0.1 * i, 1.2, 0.0), i)))
    d = pr.describe(_scan((12.2, 1.2, 0.0), 7))
    assert all(m.row < 2 for m in pr.query(d, 2))
    assert pr.query(d, 0) == []
    with pytest.raises(ValueError):
        pr.max_range = 30.0            # the rings are fixed once descriptors are stored


def test_place_gate_allows_what_the_joint_marginal_allows():
    guess = np.array([20.0, 5.0, np.radians(60.0)])        # the graph: k 20 m from j, turned 60 deg
    tight = np.diag([0.5**2, 0.5**2, np.radians(3.0)**2])
    loose = np.diag([8.0**2, 8.0**2, np.radians(30.0)**2])
    # the place says: k within 2 m of j at heading 0 (+-9 deg)
    assert place_gate(guess, 0.0, np.radians(9.0), tight, 2.0) > 16.3
    assert place_gate(guess, 0.0, np.radians(9.0), loose, 2.0) < 16.3
    # a hypothesis the guess already satisfies costs nothing
    assert place_gate([1.0, 0.5, 0.05], 0.0, np.radians(9.0), tight, 2.0) == pytest.approx(0.0, abs=1e-6)


def test_a_strict_loop_needs_a_confirming_loop_from_further_along_the_path():
    truth = np.array([[0.3 * i, 0.0, 0.0] for i in range(60)])
    est = truth.copy()
    est[40:] += [3.0, 1.0, 0.0]                       # drifted: every loop to the start is a large correction
    cov = np.diag([1e-4, 1e-4, 1e-5])

    def loop(j, k):
        return RelativePoseFactor(j, k, between(truth[j], truth[k]), cov, "loop", True)

    c = LoopConsistency(ConsistencyConfig())
    assert c.offer(loop(2, 45), est, 45, path=13.5, separation=1.0) == []
    # the next keyframe, 0.3 m on: agrees, but is too close to count as a second view
    assert c.offer(loop(3, 46), est, 46, path=13.8, separation=1.0) == []
    out = c.offer(loop(6, 49), est, 49, path=14.7, separation=1.0)
    assert len(out) == 2 and out[-1].to_key == 49


def test_honest_normals_leave_a_corridor_match_unsure_along_it():
    """A scan 16.8 m further down a plain corridor, matched from a guess at the submap's
    place: ICP converges where it starts. Plain covariances claim ~2 cm along the corridor
    (the normals' own noise read as information); with honest normals the loop verifier
    sees a degenerate match and refuses it. A true match in the furnished hall keeps its
    covariance."""
    from frontends.icp2d import ICPConfig, PointToLineICP, build_reference
    from frontends.loop_closure import LoopVerifier
    from frontends.scan2d import make_scan_points

    rng = np.random.default_rng(0)
    ref = build_reference([(np.array([x - 20.0, 0.0, 0.0]), make_scan_points(scan_points(WALLS, (x, 1.2, 0.0), SICK_361, 20, 0.01, rng)))
                           for x in np.arange(18.0, 22.1, 0.25)])
    far = make_scan_points(scan_points(WALLS, (36.8, 1.2, 0.0), SICK_361, 20, 0.01, rng)).points
    plain = PointToLineICP(ICPConfig(max_correspondence=0.3, min_correspondence=0.08))
    honest = PointToLineICP(ICPConfig(max_correspondence=0.3, min_correspondence=0.08, honest_normals=True))
    a, b = plain.match(ref, far, np.zeros(3)), honest.match(ref, far, np.zeros(3))
    assert np.sqrt(a.covariance[0, 0]) < 0.025 < np.sqrt(b.covariance[0, 0])
    assert np.sqrt(b.covariance[1, 1]) < 0.01                            # across: as sure as before
    assert LoopVerifier().config.icp.honest_normals
    hall = build_reference([(np.zeros(3), make_scan_points(_scan((12.0, -3.0, 0.3), 1)))])
    near = _scan((12.4, -2.8, 0.35), 2)
    guess = between(np.array([12.0, -3.0, 0.3]), np.array([12.4, -2.8, 0.35]))
    a, b = plain.match(hall, near, guess), honest.match(hall, near, guess)
    assert np.allclose(a.pose, b.pose) and np.allclose(np.sqrt(np.diag(b.covariance)), np.sqrt(np.diag(a.covariance)), rtol=0.5)
