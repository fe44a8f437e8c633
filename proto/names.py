"""Name validation for anything that becomes a key-expression chunk.

Names are restricted to ``[A-Za-z0-9_-]{1,64}`` so that no zenoh wildcard
(``*``, ``**``, ``$*``), separator (``/``), selector syntax (``?``, ``#``,
``;``, ``=``) or whitespace can ever be smuggled into a key by a peer.
"""

from __future__ import annotations

import re

from proto.errors import InvalidName

__all__ = ["NAME_MAX_LEN", "NAME_PATTERN", "validate_name", "is_valid_name"]

NAME_MAX_LEN = 64
NAME_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
# fullmatch, not "$": "$" would also accept a trailing newline
_NAME_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
_BAD_CHAR_RE = re.compile(r"[^A-Za-z0-9_-]")


def validate_name(name: str, what: str = "robot") -> str:
    """Return ``name`` unchanged if it is a legal key chunk, else raise InvalidName."""
    if not isinstance(name, str):
        raise InvalidName(f"{what} name must be a string, got {type(name).__name__}")
    if _NAME_RE.fullmatch(name):
        return name
    if not name:
        raise InvalidName(f"{what} name must not be empty")
    if len(name) > NAME_MAX_LEN:
        raise InvalidName(f"{what} name is {len(name)} characters long (max {NAME_MAX_LEN})")
    bad = _BAD_CHAR_RE.search(name).group()  # must exist: length is fine, so a char is bad
    raise InvalidName(
        f"invalid {what} name {name[:80]!r}: character {bad!r} not allowed "
        "(use only letters, digits, '_' and '-')"
    )


def is_valid_name(name: object) -> bool:
    return isinstance(name, str) and _NAME_RE.fullmatch(name) is not None
