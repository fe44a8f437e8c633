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
from typing import Any, Protocol, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from proto.se2 import tangent_to_world

# What a match that says nothing reports: metres and radians far beyond any room.
UNINFORMATIVE = np.diag([1e2, 1e2, 1e1])


class MatchNoise(BaseModel):
    """A range finder's error model, as a match covariance sees it (every matcher has one).

    A real laser's residuals are not independent (a wall's texture, range bias
    with incidence, the reference's own noise): on ground-truth relations the
    bare sigma2 H^-1 is 50-300x overconfident, so a match counts as
    ``effective_points`` independent residuals at most; the Hessian still gives
    the shape (a corridor stays long). ``floor`` is what no match beats.
    Calibrated on the Intel and FR079 relations (tests/test_matchers_realdata.py).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    effective_points: float | None = Field(4.0, gt=0, description="None: independent residuals")
    floor: tuple[float, float, float] = Field((2.5e-5, 2.5e-5, 3e-6), description="x, y (m^2), theta (rad^2)")

    def scale(self, count: float) -> float:
        """How much wider than the bare sigma2 H^-1 a fit of ``count`` residuals is."""
        return 1.0 if self.effective_points is None else max(1.0, count / self.effective_points)


# A simulated range finder: independent Gaussian range noise and nothing else.
IDEAL_SENSOR = MatchNoise(effective_points=None, floor=(0.0, 0.0, 0.0))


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


def hessian_covariance(H: np.ndarray, sigma2: float, count: float, noise: MatchNoise) -> np.ndarray:
    """World-additive covariance of a least-squares fit: sigma2 H^-1, widened by the noise model.

    An H that cannot be inverted gives the uninformative covariance.
    """
    scale = noise.scale(count)
    try:
        cov = max(sigma2, 1e-8) * np.linalg.inv(H) * scale
    except np.linalg.LinAlgError:
        return UNINFORMATIVE.copy()
    if not np.all(np.isfinite(cov)):
        return UNINFORMATIVE.copy()
    return cov


def is_degenerate(cov: np.ndarray, max_sigma_xy: float = 0.1, max_sigma_theta: float = 0.05) -> bool:
    """A match whose covariance leaves a direction (a corridor's length) or the heading open."""
    lam = np.linalg.eigvalsh(0.5 * (cov[:2, :2] + cov[:2, :2].T))
    return bool(np.sqrt(max(lam[-1], 0.0)) > max_sigma_xy or np.sqrt(max(cov[2, 2], 0.0)) > max_sigma_theta)
