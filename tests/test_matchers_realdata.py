"""Every 2D matcher on real scan pairs: its error and its covariance against the
ground-truth relations of the Intel and FR079 logs (first 300 s of each), and the
covariance fitted on one log checked on the other (benchmarks/bench_covariance.py has
the full logs)."""

import numpy as np
import pytest

from frontends.icp2d import ROUGHNESS_NOISE
from frontends.laser2d import MATCHERS, Laser2DConfig, make_matcher
from formats.carmen import read_carmen
from evaluation.relations import load_relations
from evaluation.pairs import calibrate, evaluate_matcher, nees_summary, relation_pairs

pytestmark = pytest.mark.realdata
LOGS = ("intel", "fr079")
# Measured on the first 300 s: icp 0.99 / 0.99, cox 0.76 / 0.78, ccf 0.23 / 0.17, idc 0.98 / 0.82, combined 0.85 / 0.86.
STANDS_BY = {"icp": 0.9, "cox": 0.65, "ccf": 0.1, "idc": 0.75, "combined": 0.75}
# Cox (and combined, through it) stands by a few wrong matches with a covariance of
# millimetres (on Intel's first 300 s: mean NEES 76 from one pair): the mean says nothing
# of the rest, so theirs is judged by the median and the share inside the 95 % ellipsoid.
BY_MEDIAN = {"cox", "combined"}
# Outside the 99 % ellipsoid (1 % if honest) on the first 300 s: icp 0 % / 9.2 % (its default, the
# residual model), 2.4 % / 7.8 % (ROUGHNESS_NOISE); ccf's few pairs: 2 of 39 on Intel, so at
# least 3 pairs are allowed.
TAIL = {"intel": 0.05, "fr079": 0.10}


@pytest.fixture(scope="module")
def segments(data_dir):
    out = {}
    for name in LOGS:
        log = read_carmen(data_dir / "carmen" / f"{name}.clf.bz2", max_seconds=300)
        out[name] = relation_pairs(log, load_relations(data_dir / "carmen" / f"{name}.relations"))
    return out


@pytest.mark.parametrize("name", LOGS)
@pytest.mark.parametrize("matcher", MATCHERS)
def test_matcher_on_real_pairs(segments, name, matcher):
    scan_pairs = segments[name]
    assert len(scan_pairs) > 150
    r = evaluate_matcher(make_matcher(matcher, Laser2DConfig(matcher=matcher)), scan_pairs)
    # It stands by its share of the pairs (the line-based ones refuse corridors and
    # clutter, ccf most: it needs two main directions), and those are right to a few cm.
    assert r.accepted >= STANDS_BY[matcher] * r.total, f"{r.accepted} / {r.total}"
    trans = np.hypot(r.errors[:, 0], r.errors[:, 1])
    assert np.median(trans) < 0.03
    assert np.median(np.degrees(np.abs(r.errors[:, 2]))) < 0.5
    # Its covariance is honest, both ways: neither overconfident nor inflated. The defaults
    # are fitted on Intel (all of it): FR079 is out of sample.
    s = nees_summary(r)
    if matcher in BY_MEDIAN:
        assert 1.0 <= s.median <= 4.0 and s.inside95 >= 0.85, f"{name}/{matcher}: {s.row()}"
    else:
        assert 1.5 <= s.mean <= 6.0, f"{name}/{matcher}: {s.row()}"
        assert 1 - s.inside99 < max(TAIL[name], 3 / s.accepted), f"{name}/{matcher}: {s.row()}"


@pytest.mark.parametrize("name", LOGS)
def test_icp_roughness_model_on_real_pairs(segments, name):
    """ICP with ROUGHNESS_NOISE (the frontend's default; fitted on all of Intel): first 300 s,
    NEES mean 3.3 on Intel, 3.9 on FR079."""
    cfg = Laser2DConfig()
    cfg = cfg.model_copy(update={"icp": cfg.icp.model_copy(update={"noise": ROUGHNESS_NOISE})})
    s = nees_summary(evaluate_matcher(make_matcher("icp", cfg), segments[name]))
    assert 1.5 <= s.mean <= 6.0, f"{name}: {s.row()}"
    assert 1 - s.inside99 < TAIL[name], f"{name}: {s.row()}"


def _make(name: str, effective_points: float):
    """The matcher with the roughness noise model (ICP's ROUGHNESS_NOISE, IDC's default)."""
    cfg = Laser2DConfig(matcher=name)
    part = getattr(cfg, name)
    noise = ROUGHNESS_NOISE if name == "icp" else part.noise
    cfg = cfg.model_copy(update={name: part.model_copy(update={
        "noise": noise.model_copy(update={"effective_points": effective_points})})})
    return make_matcher(name, cfg)


@pytest.mark.parametrize("fitted_on, checked_on", [("intel", "fr079"), ("fr079", "intel")])
@pytest.mark.parametrize("matcher", ["icp", "idc"])
def test_covariance_fitted_on_one_log_holds_on_the_other(segments, matcher, fitted_on, checked_on):
    """Out of sample, both ways: the one scale fitted on a log (95 % of its errors inside its
    95 % ellipsoid) must keep the other log's NEES mean within 0.5x-2x of 3 and its 99 %
    tail within 10x of 1 %. Measured on the first 300 s: icp 3.1 on FR079 (fitted on Intel),
    1.9 on Intel (fitted on FR079); idc 2.6 and 2.0. (The full logs are further apart:
    5.7 and 1.1 for icp, bench_covariance.py.)"""
    start = (ROUGHNESS_NOISE if matcher == "icp" else getattr(Laser2DConfig(), matcher).noise).effective_points
    n, fit = calibrate(lambda k: _make(matcher, k), segments[fitted_on], start)
    assert np.quantile(fit.nees, 0.95) == pytest.approx(7.815, rel=0.05)
    s = nees_summary(evaluate_matcher(_make(matcher, n), segments[checked_on]))
    assert 1.5 <= s.mean <= 6.0, f"{matcher} fitted on {fitted_on} (effective_points {n:.3g}), on {checked_on}: {s.row()}"
    assert 1 - s.inside99 < 0.10, s.row()
    assert s.inside95 >= 0.85, s.row()
