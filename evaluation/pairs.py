"""Scan matchers judged on pairs of real scans whose relative pose is known.

The pairs come from a log's ground-truth relations (Kümmerle et al. 2009): two
scan stamps and the relative pose between them. Only pairs close in time are
used, with the odometry between them as the guess: the situation of the local
matcher, which is what these matchers are for (loop pairs, minutes apart, are
the loop closer's job).

The covariance is judged by the NEES of each accepted match against its relation (3 on
average for an honest 3x3 covariance, chi-square with 3 degrees of freedom): its mean, and
the shares inside the 95 % and 99 % ellipsoids (``nees_summary``). ``calibrate`` fits a
matcher's one covariance scale (MatchNoise.effective_points) on one log's pairs (95 % of
its errors inside its 95 % ellipsoid), so that it can be checked on another log's
(benchmarks/bench_covariance.py).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from frontends.scan2d import ranges_to_points
from proto.se2 import between, tangent_error


@dataclass(frozen=True)
class ScanPair:
    a: np.ndarray       # reference points (base_link of scan a)
    b: np.ndarray       # current points
    guess: np.ndarray   # odometry: pose of b in a's frame
    truth: np.ndarray   # ground-truth relation: pose of b in a's frame


# chi-square quantiles, 3 degrees of freedom
CHI2_3_95 = 7.815
CHI2_3_99 = 11.345


@dataclass(frozen=True)
class PairResults:
    errors: np.ndarray     # (n, 3) tangent errors of the accepted matches
    nees: np.ndarray       # (n,) of the accepted matches
    ms: np.ndarray         # (all,) match times
    accepted: int
    total: int
    covariances: np.ndarray | None = None  # (n, 3, 3) of the accepted matches
    index: np.ndarray | None = None        # (n,) which pairs were accepted


@dataclass(frozen=True)
class NeesSummary:
    """A covariance against the errors: mean NEES (3 = honest), the shares inside the 95 %
    and 99 % chi-square ellipsoids (0.95 and 0.99 = honest), the median errors."""

    accepted: int
    total: int
    mean: float
    median: float
    inside95: float
    inside99: float
    trans_median: float      # m
    rot_median_deg: float

    def row(self) -> str:
        return (f"NEES mean {self.mean:.2f} median {self.median:.2f}, inside 95 % {self.inside95:.3f}, "
                f"99 % {self.inside99:.3f} ({self.accepted} / {self.total})")


def nees_summary(r: PairResults) -> NeesSummary:
    if not len(r.nees):
        return NeesSummary(0, r.total, float("nan"), float("nan"), float("nan"), float("nan"), float("nan"), float("nan"))
    return NeesSummary(r.accepted, r.total, float(r.nees.mean()), float(np.median(r.nees)),
                       float(np.mean(r.nees <= CHI2_3_95)), float(np.mean(r.nees <= CHI2_3_99)),
                       float(np.median(np.hypot(r.errors[:, 0], r.errors[:, 1]))),
                       float(np.degrees(np.median(np.abs(r.errors[:, 2])))))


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
    errors, nees, ms, covs, index = [], [], [], [], []
    for i, p in enumerate(pairs):
        reference = matcher.build_reference([(np.zeros(3), matcher.describe(p.a))])
        t0 = time.perf_counter()
        m = matcher.match(reference, p.b, p.guess)
        ms.append((time.perf_counter() - t0) * 1e3)
        if not m.usable(min_inlier_ratio):
            continue
        e = tangent_error(m.pose, p.truth)
        errors.append(e)
        nees.append(float(e @ np.linalg.solve(m.covariance, e)))
        covs.append(m.covariance)
        index.append(i)
    return PairResults(np.array(errors).reshape(-1, 3), np.array(nees), np.array(ms), len(nees), len(pairs),
                       np.array(covs).reshape(-1, 3, 3), np.array(index, int))


def calibrate(make: Callable[[float], object], pairs: list[ScanPair], start: float, inside: float = 0.95,
              min_inlier_ratio: float = 0.25, tolerance: float = 0.02, max_rounds: int = 10) -> tuple[float, PairResults]:
    """The effective_points that puts ``inside`` of a matcher's errors on these pairs inside its
    own ``inside`` chi-square ellipsoid (95 %: the NEES' 95th percentile is 7.815).

    A quantile rather than the mean: a matcher that stands by a few wrong matches (NEES
    1e3-1e5) would otherwise set everyone's covariance by them. ``make(effective_points)``
    builds the matcher. Every round matches all pairs again (the covariance decides which
    matches are degenerate, and so which count); the NEES is close to proportional to
    effective_points (the covariance to its inverse), so a few rounds of
    n <- n * quantile / observed converge. Returns (effective_points, the last round's results)."""
    from scipy.stats import chi2
    want = float(chi2.ppf(inside, 3))
    n = float(start)
    r = evaluate_matcher(make(n), pairs, min_inlier_ratio)
    for _ in range(max_rounds):
        got = float(np.quantile(r.nees, inside)) if len(r.nees) else float("nan")
        if not np.isfinite(got) or abs(got / want - 1.0) <= tolerance:
            break
        n = float(np.clip(n * want / got, 1e-3, 1e6))
        r = evaluate_matcher(make(n), pairs, min_inlier_ratio)
    return n, r
