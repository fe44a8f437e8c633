"""One exception hierarchy for the service; each maps to a wire error code and a CLI exit code."""

from __future__ import annotations


class ZenlocError(Exception):
    code = "internal"
    exit_code = 1


class BadInput(ZenlocError):
    """A message that cannot enter the pipeline (it never reaches the graph)."""
    code = "validation"
    exit_code = 2


class TimeBackwards(BadInput):
    code = "time_backwards"


class StampJump(BadInput):
    """A stamp too far ahead of the robot's stream: accepted, it would refuse all that follows."""
    code = "stamp_jump"


class UnknownRobot(BadInput):
    code = "unknown_robot"


class Backpressure(ZenlocError):
    code = "backpressure"
    exit_code = 3


class NotReady(ZenlocError):
    """A query that has no answer yet (no pose before the first odometry)."""
    code = "not_ready"
    exit_code = 4


class ServiceUnavailable(ZenlocError):
    code = "unavailable"
    exit_code = 5


class DataError(ZenlocError):
    """A log or trajectory file that cannot be read."""
    code = "data"
    exit_code = 6


def first_problem(exc) -> str:
    """``where: what`` of a pydantic ValidationError's first error, for one-line messages."""
    first = exc.errors(include_url=False)[0]
    return f"{'.'.join(str(p) for p in first.get('loc', ())) or '<root>'}: {first.get('msg')}"
