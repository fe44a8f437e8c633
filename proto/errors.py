"""Exceptions raised by the wire contract.

All derive from ProtoError (itself a ValueError), so a service loop can catch
one type for "the peer sent us something bad" and still tell causes apart via
the stable ``code`` attribute, which is what goes into ErrorReply.code.
"""

from __future__ import annotations

__all__ = [
    "ProtoError",
    "DecodeError",
    "MessageTooLarge",
    "EncodeError",
    "ValidationFailed",
    "InvalidName",
    "InvalidKey",
]


class ProtoError(ValueError):
    """Base class: a message, name or key violates the contract."""

    code: str = "proto"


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
