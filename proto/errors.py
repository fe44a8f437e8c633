"""zenloc's one exception hierarchy: every error has a stable wire ``code`` and a CLI ``exit_code``.

    ZenlocError                    internal       1   a bug, or a pipeline that died
    ├── InternalError              internal       1
    │   └── GraphFailed            graph_failed   1   a scan the graph could not take, rolled back
    ├── BadInput                   validation     2   a message or request that cannot be taken
    │   ├── ProtoError             proto          2   it breaks the wire contract (also a ValueError)
    │   │   ├── DecodeError        decode             not a well-formed zenloc frame
    │   │   │   └── MessageTooLarge oversized
    │   │   ├── EncodeError        encode
    │   │   ├── ValidationFailed   validation         fields break the model's constraints
    │   │   ├── InvalidName        invalid_name
    │   │   └── InvalidKey         invalid_key
    │   ├── TimeBackwards          time_backwards
    │   ├── StampJump              stamp_jump
    │   └── UnknownRobot           unknown_robot
    ├── Backpressure               backpressure   3
    ├── NotReady                   not_ready      4   a query with no answer yet
    ├── ServiceUnavailable         unavailable    5   no service, no session
    └── DataError                  data           6   a file that cannot be read or written

``error_class(code)`` maps a code back to its class (the most general class that carries
it), so a client raises what the service refused with; ``KNOWN_ERROR_CODES`` lists the
codes. The wire model ``ErrorReply`` carries ``code`` and the message.
"""

from __future__ import annotations

__all__ = [
    "ZenlocError",
    "InternalError",
    "GraphFailed",
    "BadInput",
    "ProtoError",
    "DecodeError",
    "MessageTooLarge",
    "EncodeError",
    "ValidationFailed",
    "InvalidName",
    "InvalidKey",
    "TimeBackwards",
    "StampJump",
    "UnknownRobot",
    "Backpressure",
    "NotReady",
    "ServiceUnavailable",
    "DataError",
    "KNOWN_ERROR_CODES",
    "error_class",
    "first_problem",
]


class ZenlocError(Exception):
    """Base class of every error zenloc raises on purpose."""

    code: str = "internal"
    exit_code: int = 1


class InternalError(ZenlocError):
    """Something that is not the sender's fault: a bug, a pipeline process that died."""

    code = "internal"


class GraphFailed(InternalError):
    """A step of a scan failed (a graph update the solver could not take): the robot was put
    back as it was before the scan, which is refused; the next scan goes on."""

    code = "graph_failed"


class BadInput(ZenlocError):
    """A message or request that cannot enter the pipeline (it never reaches the graph)."""

    code = "validation"
    exit_code = 2


class ProtoError(BadInput, ValueError):
    """A message, name or key violates the wire contract."""

    code = "proto"


class DecodeError(ProtoError):
    """Bytes are not a well-formed zenloc wire message."""

    code = "decode"


class MessageTooLarge(DecodeError):
    """Message exceeds MAX_MESSAGE_BYTES; refused before any parsing."""

    code = "oversized"


class EncodeError(ProtoError):
    """A valid model could not be framed (e.g. result exceeds MAX_MESSAGE_BYTES)."""

    code = "encode"


class InvalidName(ProtoError):
    """A robot/sensor/frame name is not usable as a key-expression chunk."""

    code = "invalid_name"


class InvalidKey(ProtoError):
    """A key expression is not part of the zenloc key space."""

    code = "invalid_key"


class ValidationFailed(ProtoError):
    """Well-formed message whose fields break the model's constraints.

    Wraps pydantic.ValidationError so callers never need to import pydantic
    and so the message stays short enough to ship back in an ErrorReply.
    """

    code = "validation"

    def __init__(self, message: str, problems: list[tuple[str, str]] | None = None):
        super().__init__(message)
        #: (dotted field path, problem) pairs, for programmatic use
        self.problems: list[tuple[str, str]] = problems or []

    @classmethod
    def from_pydantic(cls, exc, model: str, limit: int = 5) -> "ValidationFailed":
        problems = []
        for err in exc.errors(include_url=False, include_input=False):
            loc = ".".join(str(p) for p in err.get("loc", ())) or "<root>"
            msg = str(err.get("msg", "invalid"))
            # pydantic prefixes our own ValueErrors with "Value error, "; noise on the wire
            problems.append((loc, msg.removeprefix("Value error, ")))
        shown = "; ".join(f"{loc}: {msg}" for loc, msg in problems[:limit])
        more = f" (+{len(problems) - limit} more)" if len(problems) > limit else ""
        return cls(f"invalid {model}: {shown}{more}", problems)


class TimeBackwards(BadInput):
    code = "time_backwards"


class StampJump(BadInput):
    """A stamp too far ahead of the robot's stream: accepted, it would refuse all that follows."""

    code = "stamp_jump"


class UnknownRobot(BadInput):
    code = "unknown_robot"


class Backpressure(ZenlocError):
    """A robot's queue is full (or the service has as many robots as it takes)."""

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
    """A log, map or trajectory file that cannot be read or written."""

    code = "data"
    exit_code = 6


def _by_code() -> dict[str, type[ZenlocError]]:
    """Each code -> the most general class carrying it (breadth-first over the hierarchy)."""
    out: dict[str, type[ZenlocError]] = {}
    todo: list[type] = [ZenlocError]
    while todo:
        cls = todo.pop(0)
        out.setdefault(cls.code, cls)
        todo.extend(cls.__subclasses__())
    return out


_BY_CODE = _by_code()

#: Codes the service emits in ErrorReply.code. Documentation, not an enum: the wire field
#: accepts any name so older clients survive new codes.
KNOWN_ERROR_CODES: tuple[str, ...] = tuple(c for c in _BY_CODE if c != "proto")


def error_class(code: str) -> type[ZenlocError]:
    """The class a service error ``code`` stands for; unknown codes are ServiceUnavailable
    (a newer service, or something between us and it)."""
    return _BY_CODE.get(code, ServiceUnavailable)


def first_problem(exc) -> str:
    """``where: what`` of a pydantic ValidationError's first error, for one-line messages."""
    first = exc.errors(include_url=False)[0]
    return f"{'.'.join(str(p) for p in first.get('loc', ())) or '<root>'}: {first.get('msg')}"
