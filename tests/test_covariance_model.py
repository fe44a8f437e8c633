"""The match covariance model (frontends/matching.py MatchNoise) on simulated lasers whose
noise is known: the statistics honest for an ideal sensor whatever the laser, the real-laser
model as wide for 180 beams as for 720 on the same walls, the corridor still long."""

import numpy as np
import pytest

from frontends.icp2d import ROUGHNESS_NOISE
from frontends.laser2d import Laser2DConfig, ideal_sensor, make_matcher
from frontends.matching import IDEAL_SENSOR, MatchNoise, scan_roughness
from proto.se2 import compose, tangent_error
from tests.sim2d import AMOS_REFERENCE, AMOS_TRUTH, box_room, corridor, scan_points

ROOM = box_room(10.0, 10.0)
CURRENT = compose(AMOS_REFERENCE, AMOS_TRUTH)
LASERS = {
    "sick180": (np.radians(-90.0) + np.radians(1.0) * np.arange(180), 30.0, 0.010),
    "amos720": (-np.pi + np.radians(0.5) * np.arange(720), 30.0, 0.025),
    "short682": (np.radians(-120.0) + np.radians(240.0 / 681) * np.arange(682), 5.6, 0.010),
}


def _pairs(laser: str, n: int, seed: int = 3):
    angles, max_range, sigma = LASERS[laser]
    rng = np.random.default_rng(seed)
    return [(scan_points(ROOM, AMOS_REFERENCE, angles, max_range, sigma, rng),
             scan_points(ROOM, CURRENT, angles, max_range, sigma, rng)) for _ in range(n)]


def _real(name: str) -> Laser2DConfig:
    """The real-laser roughness model: IDC's default, ICP's ROUGHNESS_NOISE."""
    cfg = Laser2DConfig(matcher=name)
    return cfg.model_copy(update={"icp": cfg.icp.model_copy(update={"noise": ROUGHNESS_NOISE})})


def _run(matcher, pairs, truth=AMOS_TRUTH, guess=np.zeros(3)):
    nees, covs = [], []
    for a, b in pairs:
        m = matcher.match(matcher.build_reference([(np.zeros(3), matcher.describe(a))]), b, guess)
        assert m.usable(0.25)
        e = tangent_error(m.pose, truth)
        nees.append(float(e @ np.linalg.solve(m.covariance, e)))
        covs.append(m.covariance)
    return np.array(nees), np.array(covs)


@pytest.mark.parametrize("sigma", [0.005, 0.02])
def test_roughness_of_a_noisy_wall_is_its_noise(sigma):
    rng = np.random.default_rng(0)
    x = np.arange(0.0, 6.0, 0.03)
    est = [scan_roughness(np.column_stack([x, sigma * rng.normal(size=len(x))])) for _ in range(20)]
    assert np.sqrt(np.mean(est)) == pytest.approx(sigma, rel=0.1)
    # A wall at 30 deg to the axes is the same wall.
    c, s = np.cos(0.5), np.sin(0.5)
    p = np.column_stack([x, sigma * rng.normal(size=len(x))]) @ np.array([[c, s], [-s, c]])
    assert np.sqrt(scan_roughness(p)) == pytest.approx(sigma, rel=0.25)
    assert np.isnan(scan_roughness(p[:5]))


def test_residual_model_is_the_model_before():
    noise = MatchNoise(model="residual", effective_points=4.0)
    assert noise.variance(1e-4, 200.0, 5e-5) == pytest.approx(1e-4 * 200 / 4)
    assert noise.variance(1e-4, 2.0, 5e-5) == pytest.approx(1e-4)
    rough = MatchNoise(effective_points=2.0)
    # the statistics (the larger of the residuals' and both scans' noise) + the systematic part
    assert rough.variance(1e-4, 200.0, 3e-5) == pytest.approx(1e-4 + 6e-5 * 200 / 2)
    # a scan smoother than its range quantum is not believed
    assert rough.variance(1e-6, 10.0, 0.0) == pytest.approx(max(1e-6, 2 * 1e-4 / 12) * (1 + 10 / 2))
    # no roughness: the residual model
    assert rough.variance(1e-4, 200.0, float("nan")) == pytest.approx(1e-4 * 100)
    assert IDEAL_SENSOR.variance(1e-4, 200.0, 3e-5) == pytest.approx(1e-4)


IDC_SHORT = pytest.mark.xfail(strict=True, reason="IDC with the 5.6 m laser in the 10 m room: NEES 6.5 "
                               "(6.8 with the residual model): its errors exceed its statistics there")


@pytest.mark.parametrize("name, laser", [(n, laser) for n in ("icp", "cox") for laser in sorted(LASERS)]
                         + [("idc", "amos720"), ("idc", "sick180"), pytest.param("idc", "short682", marks=IDC_SHORT)])
def test_ideal_sensor_covariance_is_honest_for_every_laser(name, laser):
    """Independent range noise of a known sigma: NEES 3 (neither over- nor underconfident)."""
    nees, _ = _run(make_matcher(name, ideal_sensor(Laser2DConfig(matcher=name))), _pairs(laser, 40))
    assert 1.8 <= nees.mean() <= 5.0, f"{name} on {laser}: NEES mean {nees.mean():.2f}"
    assert np.mean(nees <= 11.345) >= 0.9


@pytest.mark.parametrize("name", ["icp", "idc"])
def test_real_laser_covariance_does_not_shrink_with_the_beam_count(name):
    """The same walls seen with 180 or 720 beams at the same noise: the systematic part of a
    real match does not average away, so the covariance is about the same (the bare
    statistics would be 4x smaller with 4x the beams)."""
    angles180 = np.radians(-90.0) + np.radians(1.0) * np.arange(180)
    angles720 = np.radians(-90.0) + np.radians(0.25) * np.arange(720)
    rng = np.random.default_rng(5)
    traces = {}
    for label, angles in (("180", angles180), ("720", angles720)):
        pairs = [(scan_points(ROOM, AMOS_REFERENCE, angles, 30.0, 0.01, rng),
                  scan_points(ROOM, CURRENT, angles, 30.0, 0.01, rng)) for _ in range(10)]
        _, covs = _run(make_matcher(name, _real(name)), pairs)
        traces[label] = np.median([np.trace(c[:2, :2]) for c in covs]), np.median(covs[:, 2, 2])
        _, bare = _run(make_matcher(name, ideal_sensor(Laser2DConfig(matcher=name))), pairs)
        traces["bare" + label] = np.median([np.trace(c[:2, :2]) for c in bare]), np.median(bare[:, 2, 2])
    for k in (0, 1):
        assert 0.6 <= traces["720"][k] / traces["180"][k] <= 1.6, traces
        if name == "icp":   # (IDC merges each 10 cm of surface into one point: its count grows less)
            assert traces["bare720"][k] / traces["bare180"][k] < 0.45, traces


@pytest.mark.parametrize("name", ["icp", "idc"])
def test_corridor_stays_long_with_the_real_laser_model(name):
    walls = corridor(200.0, 2.0)
    angles = -np.pi + np.radians(0.5) * np.arange(720)
    ref, truth = np.array([0.0, 1.0, 0.0]), np.array([0.5, 0.05, np.radians(2.0)])
    rng = np.random.default_rng(2)
    a = scan_points(walls, ref, angles, 30.0, 0.01, rng)
    b = scan_points(walls, compose(ref, truth), angles, 30.0, 0.01, rng)
    matcher = make_matcher(name, _real(name))
    m = matcher.match(matcher.build_reference([(np.zeros(3), matcher.describe(a))]), b, truth + [-0.2, 0, 0])
    lam, vec = np.linalg.eigh(m.covariance[:2, :2])
    assert abs(vec[0, 1]) > 0.99          # the major axis along the corridor (x)
    assert lam[1] > 25 * lam[0]
