"""Compact, versioned binary framing for the models in proto.models.

Layout (all integers little-endian)::

    offset 0   b"ZL"             magic
           2   u8   version      WIRE_VERSION (1)
           3   u8   type id      TYPE_IDS below; never renumber, only append
           4   u32  H            length of the JSON header
           8   H bytes           UTF-8 JSON object: the model's fields
           ..  zero padding      to the next multiple of 8 (only if the header
                                 has array descriptors, even empty ones)
           P   array bytes       P is a multiple of 8 and each array starts at an
                                 8-aligned offset from P (so np.frombuffer views
                                 are aligned); zero padding in between, nothing
                                 after the last array

In the header every numpy array field is replaced by
``{"$nd": {"dtype": "<f4"|"<f8", "shape": [...], "offset": k, "nbytes": m}}``
with ``offset`` relative to P. Nested models are nested JSON objects (and may
hold array descriptors themselves). Arrays never travel as JSON lists: a
1,081-beam scan stays a 4 KiB memcpy instead of a 15 KiB number parse.
The "$nd" tag cannot collide with a real field: field and dict keys are names
(no "$").

Decoding is strict and canonical (arrays in header order, tightly packed,
zero padding, no trailing bytes) so one logical message has one encoding and
anything else is a DecodeError. Field-level problems raise ValidationFailed.
No other exception type escapes decode() for any input bytes.
"""

from __future__ import annotations

import json
import math
import struct
from typing import Any, Optional, Union

import numpy as np
from pydantic import BaseModel, ValidationError

from proto.errors import DecodeError, EncodeError, MessageTooLarge, ProtoError, ValidationFailed
from proto.models import WIRE_CONTEXT
from proto.registry import BY_ID as _BY_ID
from proto.registry import TYPE_IDS

__all__ = ["MAGIC", "WIRE_VERSION", "MAX_MESSAGE_BYTES", "TYPE_IDS", "encode", "decode", "peek"]

MAGIC = b"ZL"
WIRE_VERSION = 1
MAX_MESSAGE_BYTES = 64 * 1024 * 1024  # fits a full MAX_TRAJECTORY (64 MB of arrays)

# TYPE_IDS (model -> type id) and its inverse come from proto.registry: never renumber, only append.

_PREFIX = struct.Struct("<2sBBI")
_ALIGN = 8
_TAG = "$nd"
_DESC_KEYS = frozenset(("dtype", "shape", "offset", "nbytes"))
_DTYPES = {"<f4": np.dtype("<f4"), "<f8": np.dtype("<f8"), "|u1": np.dtype("|u1")}  # u1: images, PNG bytes
_MAX_NDIM = 4
_MAX_PEEK_HEADER = 64 * 1024  # peek() reads a header this long at most

Expected = Union[type, tuple[type, ...], None]


def _align(n: int) -> int:
    return -(-n // _ALIGN) * _ALIGN


# --------------------------------------------------------------------------- encode


class _Packer:
    """Turns a model into a JSON-able tree, collecting array bytes on the side."""

    __slots__ = ("chunks", "size", "count")

    def __init__(self) -> None:
        self.chunks: list[bytes | memoryview] = []
        self.size = 0  # bytes of payload so far, relative to P
        self.count = 0

    def value(self, v: Any) -> Any:
        if isinstance(v, BaseModel):
            return {f: self.value(getattr(v, f)) for f in type(v).model_fields}
        if isinstance(v, np.ndarray):
            return {_TAG: self.array(v)}
        if isinstance(v, (list, tuple)):
            return [self.value(x) for x in v]
        if isinstance(v, dict):
            return {k: self.value(x) for k, x in v.items()}
        return v

    def array(self, a: np.ndarray) -> dict:
        le = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
        if le.dtype.str not in _DTYPES:
            raise EncodeError(f"unsupported array dtype {a.dtype}")
        start = _align(self.size)
        if start > self.size:
            self.chunks.append(bytes(start - self.size))
        if le.nbytes:  # memoryview refuses to cast empty shapes
            self.chunks.append(memoryview(le).cast("B"))
        self.size = start + le.nbytes
        self.count += 1
        return {"dtype": le.dtype.str, "shape": list(le.shape), "offset": start, "nbytes": le.nbytes}


def encode(model: BaseModel) -> bytes:
    """Serialise a proto model. Raises TypeError for non-proto objects."""
    type_id = TYPE_IDS.get(type(model))
    if type_id is None:
        raise TypeError(f"cannot encode {type(model).__name__}: not a registered proto model")
    packer = _Packer()
    header = json.dumps(packer.value(model), separators=(",", ":"), allow_nan=False).encode()
    head_end = _PREFIX.size + len(header)
    parts: list[bytes | memoryview] = [_PREFIX.pack(MAGIC, WIRE_VERSION, type_id, len(header)), header]
    total = head_end
    if packer.count:  # even empty arrays: their offsets are relative to aligned P
        parts.append(bytes(_align(head_end) - head_end))
        parts.extend(packer.chunks)
        total = _align(head_end) + packer.size
    if total > MAX_MESSAGE_BYTES:
        raise EncodeError(f"{type(model).__name__} encodes to {total} bytes > MAX_MESSAGE_BYTES ({MAX_MESSAGE_BYTES})")
    return b"".join(parts)


# --------------------------------------------------------------------------- decode


def _json_object(pairs: list[tuple[str, Any]]) -> dict:
    d = dict(pairs)
    if len(d) != len(pairs):
        raise DecodeError("header has duplicate keys")
    return d


def _json_constant(name: str) -> Any:
    raise DecodeError(f"header contains non-finite number {name}")


class _Unpacker:
    """Replaces array descriptors with read-only views into the message."""

    __slots__ = ("buf", "base", "cursor", "count")

    def __init__(self, buf: bytes, base: int) -> None:
        self.buf = buf
        self.base = base  # absolute position of P
        self.cursor = 0  # end of the previous array, relative to P
        self.count = 0

    def value(self, v: Any) -> Any:
        if isinstance(v, dict):
            if _TAG in v:
                if len(v) != 1:
                    raise DecodeError(f"array marker {_TAG!r} mixed with other keys")
                return self.array(v[_TAG])
            return {k: self.value(x) for k, x in v.items()}
        if isinstance(v, list):
            return [self.value(x) for x in v]
        return v

    def array(self, d: Any) -> np.ndarray:
        n = self.count
        if not isinstance(d, dict) or d.keys() != _DESC_KEYS:
            raise DecodeError(f"array #{n}: descriptor must have exactly {sorted(_DESC_KEYS)}")
        dtype = _DTYPES.get(d["dtype"]) if isinstance(d["dtype"], str) else None
        if dtype is None:
            raise DecodeError(f"array #{n}: unsupported dtype {d['dtype']!r} (want one of {sorted(_DTYPES)})")
        shape, offset, nbytes = d["shape"], d["offset"], d["nbytes"]
        # type() is int, not isinstance: JSON true/false must not pass as 1/0
        if (
            not isinstance(shape, list)
            or not 1 <= len(shape) <= _MAX_NDIM
            or not all(type(s) is int and s >= 0 for s in shape)
        ):
            raise DecodeError(f"array #{n}: bad shape {shape!r}")
        if type(offset) is not int or type(nbytes) is not int:
            raise DecodeError(f"array #{n}: offset and nbytes must be integers")
        count = math.prod(shape)
        if count * dtype.itemsize != nbytes:
            raise DecodeError(f"array #{n}: shape {shape} of {dtype.str} needs {count * dtype.itemsize} bytes, nbytes says {nbytes}")
        expected = _align(self.cursor)
        if offset != expected:
            raise DecodeError(f"array #{n}: offset {offset}, expected {expected} (arrays must be packed in header order)")
        start, end = self.base + offset, self.base + offset + nbytes
        if end > len(self.buf):
            raise DecodeError(f"array #{n}: bytes [{start}, {end}) out of bounds of {len(self.buf)}-byte message (truncated?)")
        if any(self.buf[self.base + self.cursor : start]):
            raise DecodeError(f"array #{n}: non-zero padding before array")
        self.cursor = offset + nbytes
        self.count += 1
        if count == 0:
            a = np.empty(shape, dtype=dtype)
            a.flags.writeable = False
            return a
        return np.frombuffer(self.buf, dtype=dtype, count=count, offset=start).reshape(shape)


def _expected_types(expected: Expected) -> tuple[type, ...] | None:
    if expected is None:
        return None
    types = (expected,) if isinstance(expected, type) else tuple(expected)
    for t in types:
        if t not in TYPE_IDS:
            raise TypeError(f"expected type {t!r} is not a registered proto model")
    return types


def _names(types: tuple[type, ...]) -> str:
    return types[0].__name__ if len(types) == 1 else "one of (" + ", ".join(t.__name__ for t in types) + ")"


def _decode(buf: bytes, expected: tuple[type, ...] | None) -> BaseModel:
    size = len(buf)
    if size > MAX_MESSAGE_BYTES:
        raise MessageTooLarge(f"message of {size} bytes exceeds MAX_MESSAGE_BYTES ({MAX_MESSAGE_BYTES})")
    if size < _PREFIX.size:
        raise DecodeError(f"truncated: {size} bytes, the fixed prefix alone is {_PREFIX.size}")
    magic, version, type_id, hlen = _PREFIX.unpack_from(buf)
    if magic != MAGIC:
        raise DecodeError(f"bad magic {magic!r} (want {MAGIC!r}); not a zenloc message")
    if version != WIRE_VERSION:
        raise DecodeError(f"unsupported wire version {version} (this build speaks {WIRE_VERSION})")
    cls = _BY_ID.get(type_id)
    if cls is None:
        raise DecodeError(f"unknown message type id {type_id}")
    if expected is not None and cls not in expected:
        raise DecodeError(f"expected {_names(expected)}, got {cls.__name__}")
    head_end = _PREFIX.size + hlen
    if head_end > size:
        raise DecodeError(f"truncated: header claims {hlen} bytes, only {size - _PREFIX.size} follow the prefix")
    try:
        header = json.loads(
            buf[_PREFIX.size : head_end].decode("utf-8"),
            object_pairs_hook=_json_object,
            parse_constant=_json_constant,
        )
    except ProtoError:
        raise
    except (UnicodeDecodeError, ValueError) as exc:
        raise DecodeError(f"header is not valid UTF-8 JSON: {exc}") from None
    if not isinstance(header, dict):
        raise DecodeError(f"header must be a JSON object, got {type(header).__name__}")

    unpacker = _Unpacker(buf, _align(head_end))
    fields = unpacker.value(header)
    if unpacker.count:
        if any(buf[head_end : _align(head_end)]):
            raise DecodeError("non-zero padding after header")
        end = unpacker.base + unpacker.cursor
    else:
        end = head_end
    if size != end:
        raise DecodeError(f"{size - end} bytes of trailing garbage after {cls.__name__}")
    try:
        # context tells array validators to refuse JSON lists (see models._coerce)
        return cls.model_validate(fields, context=WIRE_CONTEXT)
    except ValidationError as exc:
        raise ValidationFailed.from_pydantic(exc, cls.__name__) from None


def decode(data: bytes | bytearray | memoryview, expected: Expected = None) -> BaseModel:
    """Parse and validate one message.

    ``expected`` (a model class or tuple of them) rejects other message types
    with DecodeError before the header is parsed. Raises only ProtoError
    subclasses for bad input; TypeError only for caller mistakes (wrong
    argument types).
    """
    types = _expected_types(expected)
    if isinstance(data, bytes):
        buf = data  # immutable: decoded arrays can safely be views into it
    elif isinstance(data, (bytearray, memoryview)):
        buf = None
    else:
        raise TypeError(f"decode() needs bytes, bytearray or memoryview, got {type(data).__name__}")
    try:
        if buf is None:
            nbytes = data.nbytes if isinstance(data, memoryview) else len(data)
            if nbytes > MAX_MESSAGE_BYTES:  # before copying
                raise MessageTooLarge(f"message of {nbytes} bytes exceeds MAX_MESSAGE_BYTES ({MAX_MESSAGE_BYTES})")
            buf = bytes(data)  # snapshot: the caller may reuse a mutable buffer
        return _decode(buf, types)
    except ProtoError:
        raise
    except Exception as exc:  # RecursionError on absurd nesting, MemoryError, ...
        raise DecodeError(f"malformed message ({type(exc).__name__}: {exc})") from None


def peek(data: bytes) -> tuple[Optional[type], Optional[int], Optional[float]]:
    """(message type, seq, stamp) from a frame's prefix and header alone, without its arrays
    or validation: enough to answer a message that is refused unread (backpressure).
    Whatever cannot be told is None; never raises for bad input."""
    try:
        magic, version, type_id, hlen = _PREFIX.unpack_from(data)
        if magic != MAGIC or version != WIRE_VERSION or hlen > _MAX_PEEK_HEADER:
            return None, None, None
        header = json.loads(bytes(data[_PREFIX.size : _PREFIX.size + hlen]))
    except (struct.error, TypeError, ValueError, RecursionError):
        return None, None, None
    cls = _BY_ID.get(type_id)
    if not isinstance(header, dict):
        return cls, None, None
    seq, stamp = header.get("seq"), header.get("stamp")
    seq = seq if isinstance(seq, int) and not isinstance(seq, bool) and 0 <= seq < 2**63 else None
    stamp = float(stamp) if isinstance(stamp, (int, float)) and not isinstance(stamp, bool) \
        and math.isfinite(stamp) else None
    return cls, seq, stamp
