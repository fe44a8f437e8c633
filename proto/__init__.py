"""zenloc wire contract: what robots, the service and clients exchange.

* ``proto.keys``     - every zenoh key expression (built and parsed in one place)
* ``proto.models``   - frozen pydantic models by topic (sensors, estimates, status, queries,
  maps); SI units; finite floats only
* ``proto.registry`` - every message type once: its wire type id, and what robots send it as
* ``proto.wire``     - ``encode(model) -> bytes`` / ``decode(bytes) -> model``: a versioned
  binary frame with a JSON header and raw numpy array payloads
* ``proto.errors``   - the one exception hierarchy, each class with a stable ``code``
* ``proto.se2``, ``proto.factors`` - the vocabulary frontends hand to the graph: SE(2)
  algebra and the relative-pose factor

Depends only on the standard library, numpy and pydantic, so any client can
use it without pulling in zenoh, gtsam or scipy.
"""

from proto import keys
from proto.errors import (
    DecodeError,
    EncodeError,
    InvalidKey,
    InvalidName,
    MessageTooLarge,
    ProtoError,
    ValidationFailed,
)
from proto.keys import ParsedKey
from proto.models import (
    GRID_CODES,
    KNOWN_ERROR_CODES,
    MAX_BEAMS,
    MAX_SWEEP_LINES,
    MAX_SWEEP_POINTS,
    MAX_SWEEP_SECONDS,
    MAX_TRAJECTORY,
    parse_map_query,
    parse_plan_query,
    parse_pose_query,
    parse_relocalize_query,
)
from proto.names import validate_name
from proto.registry import MESSAGES
from proto.wire import MAX_MESSAGE_BYTES, TYPE_IDS, WIRE_VERSION, decode, encode

# every registered message model, importable as proto.<Name>
globals().update({m.model.__name__: m.model for m in MESSAGES})

__all__ = [
    "keys",
    "ParsedKey",
    "validate_name",
    "ProtoError",
    "DecodeError",
    "MessageTooLarge",
    "EncodeError",
    "ValidationFailed",
    "InvalidName",
    "InvalidKey",
    "MAX_BEAMS",
    "MAX_TRAJECTORY",
    "MAX_SWEEP_LINES",
    "MAX_SWEEP_POINTS",
    "MAX_SWEEP_SECONDS",
    "MAX_MESSAGE_BYTES",
    "KNOWN_ERROR_CODES",
    "WIRE_VERSION",
    "TYPE_IDS",
    "GRID_CODES",
    "parse_pose_query",
    "parse_relocalize_query",
    "parse_plan_query",
    "parse_map_query",
    "encode",
    "decode",
    *(m.model.__name__ for m in MESSAGES),
]
