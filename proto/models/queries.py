"""Query parameters (parsed from a zenoh selector) and the relocalization result."""

from __future__ import annotations

from typing import Literal, Optional

from pydantic import (
    Field,
    ValidationError,
    model_validator,
)

from proto.errors import ValidationFailed
from proto.models.common import Count, Finite, _Model
from proto.models.estimates import PoseEstimate2D
from proto.models.status import _MAX_MESSAGE

__all__ = ['MapQuery', 'PlanQuery', 'PoseQuery', 'RelocalizeQuery', 'RelocalizeResult2D', 'parse_map_query', 'parse_plan_query', 'parse_pose_query', 'parse_relocalize_query']


class PoseQuery(_Model):
    stamp: Optional[Finite] = Field(None, gt=0, description="seconds; None = latest pose")

    def to_parameters(self) -> str:
        """Selector parameter string for a get(); repr() round-trips the float exactly."""
        return "" if self.stamp is None else f"stamp={self.stamp!r}"


def parse_pose_query(parameters: str) -> PoseQuery:
    """Parse selector parameters ("stamp=976052883.08", "" = latest).

    Accepts ';' (zenoh >= 0.10) and '&' as separators. Unknown or repeated
    parameters raise ValidationFailed rather than being ignored: a typo like
    "stmap=..." must not silently return the latest pose.
    """
    return _parse_parameters(PoseQuery, parameters)


class RelocalizeQuery(_Model):
    """Where to search: nothing = the whole map; x, y, theta (+ sigmas) = a start prior."""

    x: Optional[Finite] = None
    y: Optional[Finite] = None
    theta: Optional[Finite] = None
    sigma_xy: Finite = Field(1.0, gt=0, le=1e3, description="m, of the prior")
    sigma_theta: Finite = Field(0.35, gt=0, le=10.0, description="rad, of the prior")

    @model_validator(mode="after")
    def _all_or_none(self) -> "RelocalizeQuery":
        given = [v is not None for v in (self.x, self.y, self.theta)]
        if any(given) and not all(given):
            raise ValueError("give x, y and theta together (or none of them: the whole map)")
        return self

    @property
    def hint(self):
        return None if self.x is None else (self.x, self.y, self.theta)

    def to_parameters(self) -> str:
        if self.x is None:
            return ""
        return (f"x={self.x!r};y={self.y!r};theta={self.theta!r};sigma_xy={self.sigma_xy!r};"
                f"sigma_theta={self.sigma_theta!r}")


class RelocalizeResult2D(_Model):
    success: bool
    pose: Optional[PoseEstimate2D] = Field(None, description="the pose found (map frame), when success")
    score: Finite = Field(ge=0, description="how well the scan fits the map there, 0..1")
    confidence: Finite = Field(ge=0, le=1, description="how clearly it beats the next distinct place")
    reason: str = Field(max_length=_MAX_MESSAGE, description='"ok" or why it failed')
    seconds: Finite = Field(ge=0, description="search time")
    candidates: Count = 0


def _parse_parameters(model: type, parameters: str):
    """A query's "a=..;b=.." (or "&"-separated) parameters as ``model``; strict: unknown,
    empty or repeated names are refused (names starting with "_" are zenoh's own)."""
    what = model.__name__
    if not isinstance(parameters, str):
        raise ValidationFailed(f"invalid {what}: parameters must be str")
    fields: dict[str, str] = {}
    for item in parameters.removeprefix("?").replace("&", ";").split(";"):
        if not item:
            continue
        name, eq, value = item.partition("=")
        if name.startswith("_"):
            continue
        if name not in model.model_fields:
            raise ValidationFailed(f"invalid {what}: unknown parameter {name[:64]!r}",
                                   [(name[:64], "unknown parameter")])
        if not eq or not value.strip():
            raise ValidationFailed(f"invalid {what}: {name} needs a value", [(name, "missing value")])
        if name in fields:
            raise ValidationFailed(f"invalid {what}: {name} given twice", [(name, "repeated")])
        fields[name] = value.strip()
    try:
        return model.model_validate(fields)
    except ValidationError as exc:
        raise ValidationFailed.from_pydantic(exc, what) from None


def parse_relocalize_query(parameters: str) -> RelocalizeQuery:
    """Parse "x=..;y=..;theta=..[;sigma_xy=..;sigma_theta=..]" ("" = the whole map); strict."""
    return _parse_parameters(RelocalizeQuery, parameters)
class PlanQuery(_Model):
    x: Finite = Field(description="goal, m (map frame)")
    y: Finite = Field(description="goal, m (map frame)")
class MapQuery(_Model):
    format: Optional[Literal["file", "grid", "png", "ply"]] = Field(
        None, description="file: the 2D laser map file; grid: TraversabilityMap; png: PNG bytes (a 2D laser's "
                          "occupancy grid, the turntable scanner's traversability grid); ply: a 3D robot's "
                          "cloud (binary PLY); none: the robot's own kind (file for 2D lasers, grid for the "
                          "turntable scanner)")


def parse_plan_query(parameters: str) -> PlanQuery:
    """Parse "x=..;y=.." (the goal)."""
    return _parse_parameters(PlanQuery, parameters)


def parse_map_query(parameters: str) -> MapQuery:
    """Parse "[format=file|grid|png|ply]"."""
    return _parse_parameters(MapQuery, parameters)
