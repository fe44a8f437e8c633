"""The contract every 2D scan matcher keeps, and what they share.

A matcher is used in three steps, so the frontend can swap one for another:

    features = matcher.describe(points)            # once per keyframe (beam-ordered points)
    reference = matcher.build_reference([(pose, features), ...])   # scans placed in one frame
    result = matcher.match(reference, points, guess)                # a new scan against it

``guess`` and ``result.pose`` are the scan's (x, y, theta) in the reference frame;
``result.covariance`` is in the scan's local tangent (gtsam Pose2 convention), so
it is the noise model of the factor reference -> scan as it stands.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, Protocol, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree
from scipy.special import gammaincinv

from proto.se2 import tangent_to_world

# What a match that says nothing reports: metres and radians far beyond any room.
UNINFORMATIVE = np.diag([1e2, 1e2, 1e1])


# A SICK LMS/PLS as the CARMEN logs write it: ranges in whole centimetres.
SICK_RANGE_QUANTUM = 0.01


class MatchNoise(BaseModel):
    """A range finder's error model, as a match covariance sees it (every matcher has one).

    The covariance is the fit's H^-1 (its shape: a corridor stays long) times one variance:

    * ``model="roughness"`` (default): ``max(sigma2, 2 rho2) + 2 rho2 * count / effective_points``.
      ``sigma2`` is the fit's residual variance, ``rho2`` the scan's own roughness (the median
      across-line variance of its points about the lines through their neighbours: range
      noise, surface texture and clutter at the scale of the normals, ``scan_roughness``),
      twice for the two scans of a match. The first term is the statistics of independent
      residuals (what a simulated laser has). The second is what a real match carries beyond
      them: errors no count of beams averages away (a wall seen from two places is not
      seen the same), which the residuals do not show (on the Intel and FR079 relations the
      residuals' own correlation explains 2-4x of the 50-300x by which sigma2 H^-1 is too
      small, benchmarks/bench_covariance.py). They are counted as ``effective_points``
      independent errors of the scan's roughness, whatever its beam count: ``count`` (the
      fit's residual weight) cancels the H^-1 ~ 1/count, so 360 beams are not trusted twice
      as much as 180 on the same walls.
    * ``model="residual"`` (the model before): ``sigma2 * max(1, count / effective_points)``.

    ``effective_points`` is the one number the scans cannot give; it is fitted on one log's
    ground-truth relations and checked on the other's (``bench_covariance.py --calibrate``).
    ``None``: independent residuals only (a simulated laser). ``range_quantum`` q bounds rho2
    from below by the quantization's own variance q^2 / 12 (a wall whose ranges round to the
    same centimetre looks smoother than the sensor is). ``floor`` is added in the scan's
    tangent; by default only a numerical guard (1 mm, 0.006 deg): an absolute floor near the
    size of a match's error carries much of a smooth log's covariance and little of a rough
    one's, so a fit on Intel is more overconfident on FR079 (ICP, roughness model fitted to
    mean NEES 3 on Intel: 9.1 on FR079 with a 4.1 mm / 0.1 deg floor, 7.2 without).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    model: Literal["roughness", "residual"] = "roughness"
    effective_points: float | None = Field(4.0, gt=0, description="None: independent residuals")
    range_quantum: float = Field(SICK_RANGE_QUANTUM, ge=0, description="m: the sensor's range resolution")
    floor: tuple[float, float, float] = Field((1e-6, 1e-6, 1e-8), description="x, y (m^2), theta (rad^2)")

    def scale(self, count: float) -> float:
        """The residual model's widening of the bare sigma2 H^-1 for a fit of ``count`` residuals."""
        return 1.0 if self.effective_points is None else max(1.0, count / self.effective_points)

    @property
    def needs_roughness(self) -> bool:
        return self.model == "roughness"

    def variance(self, sigma2: float, count: float, roughness2: float | None = None) -> float:
        """The variance that multiplies H^-1 (see the class): from the fit's residual variance,
        its residual weight and the scan's roughness (None or NaN: the residual model)."""
        sigma2 = max(float(sigma2), 1e-8)
        if self.model == "residual" or roughness2 is None or not np.isfinite(roughness2):
            return sigma2 * self.scale(count)
        rho2 = 2.0 * max(float(roughness2), self.range_quantum ** 2 / 12.0)
        core = max(sigma2, rho2)
        return core if self.effective_points is None else core + rho2 * count / self.effective_points


# A simulated range finder: independent Gaussian range noise and nothing else.
IDEAL_SENSOR = MatchNoise(effective_points=None, range_quantum=0.0, floor=(0.0, 0.0, 0.0))


def _chi2_median(dof: int) -> float:
    return float(2.0 * gammaincinv(dof / 2.0, 0.5))


def scan_roughness(points: np.ndarray, neighbours: int = 7, radius: float = 0.5) -> float:
    """A scan's roughness (m^2): the median across-line variance of its points about the line
    through their ``neighbours`` nearest (all within ``radius``; the neighbourhoods the
    normals are fitted on), scaled so that Gaussian noise across a straight wall gives its
    variance (the smallest scatter eigenvalue of k points about their line is sigma2 chi2(k-2) / k).
    The median keeps corners and clutter from ruling it. NaN when fewer than 10 neighbourhoods."""
    points = np.asarray(points, float).reshape(-1, 2)
    k = int(neighbours)
    if len(points) < max(k, 10) or k < 3:
        return float("nan")
    dist, idx = cKDTree(points).query(points, k=k, distance_upper_bound=radius)
    full = np.isfinite(dist[:, -1])
    if full.sum() < 10:
        return float("nan")
    nb = points[idx[full]]
    d = nb - nb.mean(axis=1, keepdims=True)
    sxx = (d[..., 0] ** 2).mean(1)
    syy = (d[..., 1] ** 2).mean(1)
    sxy = (d[..., 0] * d[..., 1]).mean(1)
    tr, det = sxx + syy, sxx * syy - sxy * sxy
    lmin = tr / 2 - np.sqrt(np.maximum(tr * tr / 4 - det, 0.0))
    return float(np.median(lmin)) * k / _chi2_median(k - 2)


@dataclass(frozen=True)
class MatchResult:
    pose: np.ndarray          # (x, y, theta) of the scan in the reference frame
    covariance: np.ndarray    # 3x3 in the scan's local tangent (gtsam Pose2 convention)
    inliers: int
    points: int
    rmse: float
    iterations: int
    converged: bool
    matcher: str = "icp"      # for the combined matcher: the one it chose, e.g. "combined/cox"
    degenerate: bool = False  # the scan pins down less than (x, y, theta): trust the covariance, not the pose

    @property
    def inlier_ratio(self) -> float:
        return self.inliers / max(self.points, 1)

    def usable(self, min_inlier_ratio: float, degenerate_ok: bool = False) -> bool:
        """Whether the matcher stands by this pose: converged on enough of the scan
        (and, unless degenerate_ok, pins down every direction)."""
        return (self.converged and (degenerate_ok or not self.degenerate) and np.isfinite(self.rmse)
                and self.inlier_ratio >= min_inlier_ratio)


class ScanMatcher(Protocol):
    name: str

    def describe(self, points: np.ndarray) -> Any:
        """Per-scan precomputation (normals, lines, reduced points) from beam-ordered points."""

    def build_reference(self, placed: Sequence[tuple[np.ndarray, Any]]) -> Any:
        """A matching reference from (pose, features) pairs, all in one frame."""

    def match(self, reference: Any, points: np.ndarray, guess, prior_covariance=None) -> MatchResult:
        """Place beam-ordered points (scan frame) in the reference frame, from guess."""


def failed_match(guess, points: int, matcher: str, inliers: int = 0, iterations: int = 0) -> MatchResult:
    """A match that could not be made: the guess, flagged, with a covariance that says so."""
    return MatchResult(np.asarray(guess, float).copy(), UNINFORMATIVE.copy(), inliers, points,
                       float("inf"), iterations, False, matcher, degenerate=True)


def tangent_covariance(cov_world: np.ndarray, theta: float, floor) -> np.ndarray:
    """World-additive (x, y, theta) covariance at heading theta -> local tangent, plus a floor.

    Always a valid covariance: symmetric, eigenvalues clipped at zero before the
    floor (sums of estimated terms can go slightly negative), non-finite -> uninformative.
    """
    if not np.all(np.isfinite(cov_world)):
        return UNINFORMATIVE.copy()
    B = tangent_to_world(theta).T
    cov = B @ cov_world @ B.T
    lam, vec = np.linalg.eigh(0.5 * (cov + cov.T))
    cov = (vec * np.minimum(np.maximum(lam, 0.0), UNINFORMATIVE[0, 0])) @ vec.T + np.diag(floor)
    return 0.5 * (cov + cov.T)


def hessian_covariance(H: np.ndarray, sigma2: float, count: float, noise: MatchNoise,
                       roughness2: float | None = None) -> np.ndarray:
    """World-additive covariance of a least-squares fit: H^-1 times the noise model's variance
    (MatchNoise.variance: from the residual variance sigma2, the residual weight count and
    the scan's roughness). An H that cannot be inverted gives the uninformative covariance.
    """
    try:
        cov = np.linalg.inv(H) * noise.variance(sigma2, count, roughness2)
    except np.linalg.LinAlgError:
        return UNINFORMATIVE.copy()
    if not np.all(np.isfinite(cov)):
        return UNINFORMATIVE.copy()
    return cov


def is_degenerate(cov: np.ndarray, max_sigma_xy: float = 0.1, max_sigma_theta: float = 0.05) -> bool:
    """A match whose covariance leaves a direction (a corridor's length) or the heading open."""
    lam = np.linalg.eigvalsh(0.5 * (cov[:2, :2] + cov[:2, :2].T))
    return bool(np.sqrt(max(lam[-1], 0.0)) > max_sigma_xy or np.sqrt(max(cov[2, 2], 0.0)) > max_sigma_theta)
