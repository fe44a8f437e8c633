"""The AMOS combined matcher: extended Cox where the scans are polygonal, extended IDC elsewhere.

"If there are enough scan points lying on line segments then the extended Cox
algorithm is used, otherwise the extended idc algorithm is used" (AMOS, sec.
3.4). Both scans are judged: the current one by its own line extraction, the
reference by the share of its points on segments. A Cox match that fails
outright (too few assignments) is retried with IDC rather than given up. The
choice is reported in MatchResult.matcher ("combined/cox" or "combined/idc").
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from frontends.cox import ExtendedCox, SegmentModel
from frontends.idc import ExtendedIDC, IDCReference
from frontends.lines import Lines, extract_lines
from frontends.matching import MatchResult
from frontends.reduce import ReducedScan


class CombinedConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    min_line_fraction: float = Field(0.6, ge=0, le=1, description="share of points on segments for Cox, in both scans")
    idc_on_cox_failure: bool = Field(True, description="retry with IDC when Cox cannot make a match")


@dataclass(frozen=True)
class CombinedFeatures:
    lines: Lines
    reduced: ReducedScan
    line_points: int   # scan points on a segment
    points: int


@dataclass(frozen=True)
class CombinedReference:
    segments: SegmentModel
    points: IDCReference
    line_fraction: float


def line_fraction(lines: Lines) -> float:
    n = len(lines.point_segment)
    return float((lines.point_segment >= 0).sum()) / n if n else 0.0


class CombinedMatcher:
    name = "combined"

    def __init__(self, cox: ExtendedCox, idc: ExtendedIDC, config: CombinedConfig | None = None):
        self.cox, self.idc = cox, idc
        self.config = config or CombinedConfig()

    def describe(self, points: np.ndarray) -> CombinedFeatures:
        lines = self.cox.describe(points)
        return CombinedFeatures(lines, self.idc.describe(points), int((lines.point_segment >= 0).sum()), len(points))

    def build_reference(self, placed) -> CombinedReference:
        placed = list(placed)
        on_lines = sum(f.line_points for _, f in placed)
        total = sum(f.points for _, f in placed)
        return CombinedReference(self.cox.build_reference([(p, f.lines) for p, f in placed]),
                                 self.idc.build_reference([(p, f.reduced) for p, f in placed]),
                                 on_lines / total if total else 0.0)

    def choose(self, reference: CombinedReference, own: Lines) -> str:
        share = min(line_fraction(own), reference.line_fraction)
        return "cox" if share >= self.config.min_line_fraction else "idc"

    def match(self, reference: CombinedReference, points: np.ndarray, guess, prior_covariance=None) -> MatchResult:
        points = np.asarray(points, float).reshape(-1, 2)
        own = extract_lines(points, self.cox.config.lines)
        if self.choose(reference, own) == "cox":
            result = self.cox.match(reference.segments, points, guess, prior_covariance, own_lines=own)
            if not (self.config.idc_on_cox_failure and result.degenerate and not np.isfinite(result.rmse)):
                return replace(result, matcher="combined/cox")
        result = self.idc.match(reference.points, points, guess, prior_covariance)
        return replace(result, matcher="combined/idc")
