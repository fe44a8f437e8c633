"""Scan matchers judged on pairs of real scans whose relative pose is known.

The pairs come from a log's ground-truth relations (Kümmerle et al. 2009): two
scan stamps and the relative pose between them. Only pairs close in time are
used, with the odometry between them as the guess: the situation of the local
matcher, which is what these matchers are for (loop pairs, minutes apart, are
the loop closer's job).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from frontends.scan2d import ranges_to_points
from proto.se2 import between, tangent_error


@dataclass(frozen=True)
class ScanPair:
    a: np.ndarray       # reference points (base_link of scan a)
    b: np.ndarray       # current points
    guess: np.ndarray   # odometry: pose of b in a's frame
    truth: np.ndarray   # ground-truth relation: pose of b in a's frame


@dataclass(frozen=True)
class PairResults:
    errors: np.ndarray     # (n, 3) tangent errors of the accepted matches
    nees: np.ndarray       # (n,) of the accepted matches
    ms: np.ndarray         # (all,) match times
    accepted: int
    total: int


def relation_pairs(log, relations: np.ndarray, max_gap_s: float = 20.0, max_range: float = 40.0) -> list[ScanPair]:
    by_stamp = {round(s.stamp_written, 6): s for s in log.scans}
    out = []
    for t1, t2, x, y, th in relations:
        if abs(t2 - t1) > max_gap_s:
            continue
        a, b = by_stamp.get(round(t1, 6)), by_stamp.get(round(t2, 6))
        if a is None or b is None:
            continue
        pa, pb = (ranges_to_points(s.ranges, s.angle_min, s.angle_increment, 0.0, s.range_max, s.mount, max_range)
                  for s in (a, b))
        out.append(ScanPair(pa, pb, between(np.array(a.odom), np.array(b.odom)), np.array([x, y, th])))
    return out


def evaluate_matcher(matcher, pairs: list[ScanPair], min_inlier_ratio: float = 0.25) -> PairResults:
    """Match every pair from its odometry guess; a match counts when the matcher itself
    stands by it (MatchResult.usable: converged, not degenerate, enough inliers); the
    frontend falls back to odometry on the others."""
    errors, nees, ms = [], [], []
    for p in pairs:
        reference = matcher.build_reference([(np.zeros(3), matcher.describe(p.a))])
        t0 = time.perf_counter()
        m = matcher.match(reference, p.b, p.guess)
        ms.append((time.perf_counter() - t0) * 1e3)
        if not m.usable(min_inlier_ratio):
            continue
        e = tangent_error(m.pose, p.truth)
        errors.append(e)
        nees.append(float(e @ np.linalg.solve(m.covariance, e)))
    return PairResults(np.array(errors).reshape(-1, 3), np.array(nees), np.array(ms), len(nees), len(pairs))
