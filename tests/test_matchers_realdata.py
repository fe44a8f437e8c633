"""Every 2D matcher on real scan pairs: its error and its covariance against the
ground-truth relations of the Intel and FR079 logs (first 300 s of each)."""

import numpy as np
import pytest

from frontends.laser2d import MATCHERS, Laser2DConfig, make_matcher
from formats.carmen import read_carmen
from evaluation.relations import load_relations
from evaluation.pairs import evaluate_matcher, relation_pairs

pytestmark = pytest.mark.realdata
CHI2_3_99 = 11.34
TAIL = {"intel": 0.05, "fr079": 0.15}
# Measured on the first 300 s: icp 0.99 / 0.99, cox 0.77 / 0.80, ccf 0.2, idc 0.99 / 0.83, combined 0.85.
STANDS_BY = {"icp": 0.9, "cox": 0.65, "ccf": 0.1, "idc": 0.75, "combined": 0.75}


@pytest.fixture(scope="module", params=["intel", "fr079"])
def pairs(request, data_dir):
    name = request.param
    log = read_carmen(data_dir / "carmen" / f"{name}.clf.bz2", max_seconds=300)
    return name, relation_pairs(log, load_relations(data_dir / "carmen" / f"{name}.relations"))


@pytest.mark.parametrize("matcher", MATCHERS)
def test_matcher_on_real_pairs(pairs, matcher):
    name, scan_pairs = pairs
    assert len(scan_pairs) > 150
    r = evaluate_matcher(make_matcher(matcher, Laser2DConfig(matcher=matcher)), scan_pairs)
    # It stands by its share of the pairs (the line-based ones refuse corridors and
    # clutter, ccf most: it needs two main directions), and those are right to a few cm.
    assert r.accepted >= STANDS_BY[matcher] * r.total, f"{r.accepted} / {r.total}"
    trans = np.hypot(r.errors[:, 0], r.errors[:, 1])
    assert np.median(trans) < 0.03
    assert np.median(np.degrees(np.abs(r.errors[:, 2]))) < 0.5
    # Its covariance is honest: NEES averages 0.5x-2x the 3 degrees of freedom,
    # and few errors fall outside the 99 % ellipse (FR079's tail is heavier: one
    # covariance scale serves both logs, and FR079's errors run larger for the same fit).
    assert 1.5 <= r.nees.mean() <= 6.0, f"{name}/{matcher}: NEES mean {r.nees.mean():.2f}"
    assert np.mean(r.nees > CHI2_3_99) < TAIL[name]
