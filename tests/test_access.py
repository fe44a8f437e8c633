"""Accounts, access-control rules and the login/TLS settings (no network here; the
router end to end is tests/test_topology.py)."""

from __future__ import annotations

import json

import pytest
from pydantic import ValidationError
from typer.testing import CliRunner

from client.access import AccessControl, acl_rules, read_users
from service.cli import app
from proto.errors import BadInput, DataError
from client.session import TlsSettings, ZenohSettings, make_config


def _users(tmp_path, text: str):
    p = tmp_path / "users.txt"
    p.write_text(text)
    return p


def test_users_file_gives_the_robot_list(tmp_path):
    p = _users(tmp_path, "# accounts\nzenloc:s3cret\nr1:a:b:c\n\nr2:x\n")
    assert read_users(p) == {"zenloc": "s3cret", "r1": "a:b:c", "r2": "x"}
    ac = AccessControl.from_users(p)
    assert ac.service_user == "zenloc" and ac.robots == ["r1", "r2"]
    with pytest.raises(BadInput, match="'ops' is not in"):
        AccessControl.from_users(p, service_user="ops")


@pytest.mark.parametrize("text, problem", [
    ("r*:pw\n", "character '\\*'"),        # a wildcard would widen the robot's rules
    ("a/b:pw\n", "character '/'"),         # a separator would reach into another prefix
    ("r1?x=1:pw\n", "character '\\?'"),
    ("r1\n", "expected 'user:password'"),
    ("r1:\n", "expected 'user:password'"),
    ("r1:a\nr1:b\n", "appears twice"),
    ("# nothing\n", "no accounts"),
])
def test_bad_users_files_are_refused_with_their_line(tmp_path, text, problem):
    with pytest.raises(BadInput, match=problem):
        read_users(_users(tmp_path, text))


def test_missing_users_file_is_a_data_error(tmp_path):
    with pytest.raises(DataError):
        read_users(tmp_path / "nope.txt")


@pytest.mark.parametrize("name", ["**", "a/b", "r 1", "", "x" * 65])
def test_robot_names_that_would_inject_into_keys_are_refused(name):
    with pytest.raises(ValidationError):
        AccessControl(robots=[name])


def test_rules_confine_each_robot_to_its_prefix():
    rules = acl_rules(AccessControl(robots=["r1", "r2"]))
    assert rules["enabled"] and rules["default_permission"] == "deny"
    by_id = {r["id"]: r for r in rules["rules"]}
    assert by_id["r1-inputs"]["messages"] == ["put"]
    assert by_id["r1-inputs"]["key_exprs"] == ["zenloc/r1/odom", "zenloc/r1/scan/*"]
    assert by_id["r1-inputs"]["flows"] == ["ingress"]
    # everything r1 may send or be sent names r1's prefix: not zenloc/status, which names every robot
    for rid in ("r1-inputs", "r1-asks", "r1-answers"):
        assert all(k.startswith("zenloc/r1/") for k in by_id[rid]["key_exprs"])
    assert "operator-asks" not in by_id  # no operator account, no operator rules
    assert by_id["service"]["key_exprs"] == ["zenloc/**"]
    subjects = {s["id"]: s for s in rules["subjects"]}
    assert subjects["robot-r2"]["usernames"] == ["r2"] and subjects["service"]["usernames"] == ["zenloc"]
    policies = {tuple(p["subjects"]): p["rules"] for p in rules["policies"]}
    assert "r2-inputs" not in policies[("robot-r1",)]


def test_operators_read_everything_and_publish_nothing(tmp_path):
    p = _users(tmp_path, "zenloc:s\nr1:a\noperator:o\nops2:p\n")
    ac = AccessControl.from_users(p)
    assert ac.operators == ["operator"] and ac.robots == ["ops2", "r1"]
    ac = AccessControl.from_users(p, operators=["operator", "ops2"])
    assert ac.operators == ["operator", "ops2"] and ac.robots == ["r1"]
    rules = acl_rules(ac)
    by_id = {r["id"]: r for r in rules["rules"]}
    assert by_id["operator-asks"]["key_exprs"] == ["zenloc/**"] and by_id["operator-asks"]["flows"] == ["ingress"]
    assert "put" not in by_id["operator-asks"]["messages"]                   # nothing in: no inputs, no outputs
    assert set(by_id["operator-asks"]["messages"]) >= {"query", "declare_subscriber"}
    assert by_id["operator-answers"]["flows"] == ["egress"]
    policies = {tuple(x["subjects"]): x["rules"] for x in rules["policies"]}
    assert policies[("operators",)] == ["operator-asks", "operator-answers", "robot-sees-declarations"]
    assert {s["id"]: s for s in rules["subjects"]}["operators"]["usernames"] == ["operator", "ops2"]
    with pytest.raises(ValidationError, match="one role"):
        AccessControl(robots=["r1"], operators=["r1"])


def _get(conf, key):
    return json.loads(conf.get_json(key))


def test_login_tls_and_rules_reach_the_zenoh_config(tmp_path):
    users = _users(tmp_path, "zenloc:s\nr1:p\n")
    pw = tmp_path / "pw"
    pw.write_text("hunter2\nignored\n")
    for f in ("ca.pem", "c.pem", "c.key"):
        (tmp_path / f).write_text("x")
    conf = make_config(ZenohSettings(mode="router", listen=["tls/0.0.0.0:7447"], users_file=users,
                                     access=AccessControl.from_users(users), user="zenloc", password_file=pw,
                                     tls=TlsSettings(root_ca=tmp_path / "ca.pem", certificate=tmp_path / "c.pem",
                                                     private_key=tmp_path / "c.key")))
    assert _get(conf, "transport/auth/usrpwd/user") == "zenloc"
    assert _get(conf, "transport/auth/usrpwd/password") == "hunter2"
    assert _get(conf, "transport/auth/usrpwd/dictionary_file") == str(users.resolve())
    assert _get(conf, "transport/link/tls/listen_certificate") == str((tmp_path / "c.pem").resolve())
    assert _get(conf, "access_control/enabled") is True


@pytest.mark.parametrize("kwargs, problem", [
    ({"user": "r1"}, "go together"),
    ({"listen": ["tls/0.0.0.0:7447"]}, "tls.certificate"),
    ({"connect": ["tls/host:7447"]}, "tls.root_ca"),
    ({"access": AccessControl()}, "needs users_file"),
])
def test_inconsistent_security_settings_are_refused(kwargs, problem):
    with pytest.raises(ValidationError, match=problem):
        ZenohSettings(**kwargs)
    with pytest.raises(ValidationError, match="private key"):
        TlsSettings(certificate="c.pem")


def test_unreadable_password_and_certificate_files(tmp_path):
    with pytest.raises(DataError, match="password file"):
        make_config(ZenohSettings(user="r1", password_file=tmp_path / "none"))
    (tmp_path / "empty").write_text("")
    with pytest.raises(DataError, match="empty"):
        make_config(ZenohSettings(user="r1", password_file=tmp_path / "empty"))
    with pytest.raises(DataError, match="CA certificate not found"):
        make_config(ZenohSettings(connect=["tls/h:1"], tls=TlsSettings(root_ca=tmp_path / "ca.pem")))


@pytest.mark.realdata
def test_cli_refuses_bad_accounts_and_mismatched_robot(tmp_path, data_dir):
    runner = CliRunner()
    r = runner.invoke(app, ["router", "--users", str(_users(tmp_path, "zenloc:s\nr*:p\n"))])
    assert r.exit_code == 2 and "character '*'" in r.output
    pw = tmp_path / "pw"
    pw.write_text("p\n")
    r = runner.invoke(app, ["replay", str(data_dir / "carmen" / "intel.clf.bz2"), "--seconds", "1", "--robot", "r2",
                            "--user", "r1", "--password-file", str(pw)])
    assert r.exit_code == 2 and "--robot r1" in r.output


def test_zenohd_config_is_the_same_configuration(tmp_path):
    """`zenloc router --print-config` for zenoh's own zenohd: read back by zenoh, it sets what
    the router command sets."""
    import zenoh

    users = _users(tmp_path, "zenloc:s\nr1:p\n")
    r = CliRunner().invoke(app, ["router", "--users", str(users), "--listen", "tcp/0.0.0.0:7999", "--print-config"])
    assert r.exit_code == 0, r.output
    (tmp_path / "zenohd.json5").write_text(r.stdout)
    conf = zenoh.Config.from_file(str(tmp_path / "zenohd.json5"))
    expected = make_config(ZenohSettings(mode="router", listen=["tcp/0.0.0.0:7999"], users_file=users,
                                         access=AccessControl.from_users(users)))
    for key in ("mode", "listen/endpoints", "transport/auth/usrpwd/dictionary_file", "access_control"):
        assert _get(conf, key) == _get(expected, key), key
    assert _get(conf, "access_control/rules")[2]["key_exprs"] == ["zenloc/r1/odom", "zenloc/r1/scan/*"]
