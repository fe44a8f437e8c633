from __future__ import annotations

import dataclasses

import pytest

from proto import InvalidKey, InvalidName, ParsedKey, keys, validate_name

BAD_NAMES = ["a*", "**", "a/b", "$*", "a$b", "a#b", "a?b", "a b", " ", "", "x" * 65, "a\n", "é", "a;b", "a=b", None, 5]
GOOD_NAMES = ["r1", "R2-D2", "robot_7", "x" * 64, "-", "_", "0"]


@pytest.mark.parametrize("name", GOOD_NAMES)
def test_validate_name_accepts(name):
    assert validate_name(name) == name


@pytest.mark.parametrize("name", BAD_NAMES, ids=repr)
def test_validate_name_rejects(name):
    with pytest.raises(InvalidName) as ei:
        validate_name(name, what="sensor")
    assert isinstance(ei.value, ValueError)
    assert "sensor" in str(ei.value)


def test_validate_name_messages_say_what_is_wrong():
    with pytest.raises(InvalidName, match="empty"):
        validate_name("")
    with pytest.raises(InvalidName, match="65 characters"):
        validate_name("x" * 65)
    with pytest.raises(InvalidName, match=r"character '\*'"):
        validate_name("r*")


def test_builders():
    assert keys.PREFIX == "zenloc"
    assert keys.odom("r1") == "zenloc/r1/odom"
    assert keys.scan("r1", "front") == "zenloc/r1/scan/front"
    assert keys.pose("r1") == "zenloc/r1/pose"
    assert keys.trajectory("r1") == "zenloc/r1/trajectory"
    assert keys.errors("r1") == "zenloc/r1/errors"
    assert keys.ack("r1") == "zenloc/r1/ack"
    assert keys.status() == "zenloc/status"
    assert keys.robot_status("r1") == "zenloc/r1/status"


def test_wildcards():
    assert keys.ODOM_ALL == "zenloc/*/odom"
    assert keys.SCAN_ALL == "zenloc/*/scan/*"
    assert keys.POSE_QUERY_ALL == "zenloc/*/pose"
    assert keys.TRAJECTORY_QUERY_ALL == "zenloc/*/trajectory"
    assert keys.ROBOT_STATUS_ALL == "zenloc/*/status"


ROBOT_BUILDERS = [keys.odom, keys.pose, keys.trajectory, keys.errors, keys.ack, keys.robot_status]


@pytest.mark.parametrize("build", ROBOT_BUILDERS + [lambda r: keys.scan(r, "s")], ids=lambda f: f.__name__)
@pytest.mark.parametrize("name", BAD_NAMES, ids=repr)
def test_builders_reject_bad_robot(build, name):
    with pytest.raises(InvalidName):
        build(name)


@pytest.mark.parametrize("name", BAD_NAMES, ids=repr)
def test_scan_rejects_bad_sensor(name):
    with pytest.raises(InvalidName, match="sensor"):
        keys.scan("r1", name)


@pytest.mark.parametrize(
    "key,expected",
    [
        ("zenloc/r1/odom", ParsedKey("r1", "odom")),
        ("zenloc/r1/scan/front", ParsedKey("r1", "scan", "front")),
        ("zenloc/r1/pose", ParsedKey("r1", "pose")),
        ("zenloc/r1/trajectory", ParsedKey("r1", "trajectory")),
        ("zenloc/r1/errors", ParsedKey("r1", "errors")),
        ("zenloc/r1/ack", ParsedKey("r1", "ack")),
        ("zenloc/r1/status", ParsedKey("r1", "status")),
        ("zenloc/status", ParsedKey(None, "status")),
        ("zenloc/status/status", ParsedKey("status", "status")),  # a robot may be called "status"
    ],
)
def test_parse(key, expected):
    assert keys.parse(key) == expected


def test_parse_inverts_builders():
    for build in ROBOT_BUILDERS:
        p = keys.parse(build("robot-9"))
        assert p.robot == "robot-9" and p.sensor is None and p.kind in keys.KINDS
    assert keys.parse(keys.scan("robot-9", "rear")) == ParsedKey("robot-9", "scan", "rear")


@pytest.mark.parametrize(
    "key",
    [
        "",
        "zenloc",
        "zenloc/",
        "zenloc/r1",
        "zenloc/r1/",
        "/zenloc/r1/odom",
        "zenloc/r1/odom/",
        "zenloc//odom",
        "other/r1/odom",
        "Zenloc/r1/odom",
        "zenloc/r1/imu",
        "zenloc/r1/scan",
        "zenloc/r1/scan/",
        "zenloc/r1/scan/a/b",
        "zenloc/r1/odom/extra",
        "zenloc/*/odom",
        "zenloc/**",
        "zenloc/r1/scan/*",
        "zenloc/$*/odom",
        "zenloc/r 1/odom",
        "zenloc/" + "x" * 65 + "/odom",
        "zenloc/status/extra/more/parts",
        "zenloc/r1/pose?stamp=1",
        "zenloc/r1/odom#frag",
        None,
        b"zenloc/r1/odom",
    ],
    ids=repr,
)
def test_parse_rejects(key):
    with pytest.raises(InvalidKey) as ei:
        keys.parse(key)
    assert isinstance(ei.value, ValueError)


def test_parse_invalid_name_reports_as_invalid_key():
    with pytest.raises(InvalidKey, match="robot"):
        keys.parse("zenloc/a$b/odom")
    with pytest.raises(InvalidKey, match="sensor"):
        keys.parse("zenloc/r1/scan/a*")


def test_parsed_key_is_frozen():
    p = keys.parse("zenloc/r1/odom")
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.robot = "r2"


def test_keys_agree_with_zenoh():
    # zenoh is not a proto dependency; only used here to check the key space semantics
    import zenoh
    K = zenoh.KeyExpr
    pairs = [
        (keys.ODOM_ALL, keys.odom("r1")),
        (keys.SCAN_ALL, keys.scan("r1", "front")),
        (keys.POSE_QUERY_ALL, keys.pose("r1")),
        (keys.TRAJECTORY_QUERY_ALL, keys.trajectory("r1")),
        (keys.ROBOT_STATUS_ALL, keys.robot_status("r1")),
    ]
    for wild, concrete in pairs:
        assert K(wild).includes(K(concrete))
        assert K.autocanonize(concrete) == K(concrete)
    assert not K(keys.ROBOT_STATUS_ALL).intersects(K(keys.status()))
    assert not K(keys.ODOM_ALL).intersects(K(keys.scan("r1", "odom")))
