"""Every error code the service can send maps back to one class of the hierarchy on the client."""

from __future__ import annotations

import pytest

from proto.models import KNOWN_ERROR_CODES, ErrorReply
from proto.errors import BadInput, Backpressure, NotReady, StampJump, ZenlocError
from client.robot import error_from_reply


@pytest.mark.parametrize("code", KNOWN_ERROR_CODES)
def test_each_known_code_is_raised_as_its_class(code):
    exc = error_from_reply(ErrorReply(code=code, message="m", key="zenloc/r1/odom", stamp=1.0))
    assert isinstance(exc, ZenlocError) and f"[{code}]" in str(exc)
    assert exc.code == code or (isinstance(exc, BadInput) and type(exc) is BadInput)


def test_codes_keep_their_exit_codes():
    reply = lambda code: ErrorReply(code=code, message="m", key="k", stamp=1.0)  # noqa: E731
    assert type(error_from_reply(reply("stamp_jump"))) is StampJump
    assert error_from_reply(reply("backpressure")).exit_code == Backpressure.exit_code == 3
    assert isinstance(error_from_reply(reply("not_ready")), NotReady)
    assert isinstance(error_from_reply(reply("decode")), BadInput)
    assert error_from_reply(reply("something_new")).code == "unavailable"  # newer service, older client
