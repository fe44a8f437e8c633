"""ZenohSettings -> zenoh.Config, and opening sessions."""

from __future__ import annotations

import json
import time

import pytest
from pydantic import ValidationError

from proto.errors import DataError, ServiceUnavailable
from client.session import (DEFAULT_SERVE_LISTEN, ZenohSettings, free_port, loopback_pair, make_config,
    open_session)

pytestmark = pytest.mark.timeout(30)


def _get(conf, key):
    return json.loads(conf.get_json(key))


def test_make_config_sets_mode_endpoints_and_scouting():
    s = ZenohSettings(mode="client", connect=["tcp/10.0.0.5:7447"], listen=[])
    conf = make_config(s)
    assert _get(conf, "mode") == "client"
    assert _get(conf, "connect/endpoints") == ["tcp/10.0.0.5:7447"]
    assert _get(conf, "listen/endpoints") == []
    assert _get(conf, "scouting/multicast/enabled") is False
    assert _get(make_config(ZenohSettings(multicast_scouting=True)), "scouting/multicast/enabled") is True


def test_serve_default_listens_on_every_interface():
    assert DEFAULT_SERVE_LISTEN == ["tcp/0.0.0.0:7447"]


@pytest.mark.parametrize("bad", [{"mode": "server"}, {"listen": ["7447"]}, {"connect": ["tcp/ 1.2.3.4:1"]},
                                 {"bogus": 1}])
def test_settings_are_validated(bad):
    with pytest.raises(ValidationError):
        ZenohSettings(**bad)


def test_native_config_file_is_applied_first(tmp_path):
    native = tmp_path / "zenoh.json5"
    native.write_text('{ mode: "router", scouting: { multicast: { enabled: true } }, '
                      'timestamping: { enabled: { router: true, peer: true, client: true } } }')
    conf = make_config(ZenohSettings(config_file=native))
    assert _get(conf, "mode") == "peer"  # our fields override the file
    assert _get(conf, "scouting/multicast/enabled") is False
    assert _get(conf, "timestamping/enabled")["peer"] is True  # the rest of the file is kept
    with pytest.raises(DataError):
        make_config(ZenohSettings(config_file=tmp_path / "missing.json5"))


def test_open_session_on_a_busy_port_is_service_unavailable():
    service, _ = loopback_pair()
    with open_session(service):
        with pytest.raises(ServiceUnavailable, match="cannot open zenoh session"):
            with open_session(service):
                pass


def test_loopback_pair_sessions_talk():
    service, robot = loopback_pair(free_port())
    assert service.listen == robot.connect and service.listen[0].startswith("tcp/127.0.0.1:")
    got = []
    with open_session(service) as a, open_session(robot) as b:
        sub = a.declare_subscriber("zenloc/test/ping", lambda s: got.append(s.payload.to_bytes()))
        try:
            pub = b.declare_publisher("zenloc/test/ping")
            for _ in range(100):
                if pub.matching_status.matching:
                    break
                time.sleep(0.02)
            pub.put(b"ping")
            for _ in range(100):
                if got:
                    break
                time.sleep(0.02)
        finally:
            sub.undeclare()
    assert got == [b"ping"]
