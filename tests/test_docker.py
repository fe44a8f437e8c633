"""docker/: no Docker engine runs here, so check what can be checked without one - every
zenloc command line in the compose file and the Dockerfile is one the CLI accepts, every
secret they mount is one docker/make-secrets.sh makes, and those secrets are valid
(the same topology runs live, without Docker, in tests/test_topology.py)."""

from __future__ import annotations

import re
import shlex
import tomllib
import subprocess
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from client.access import AccessControl, read_users
from service.cli import app

DOCKER = Path(__file__).resolve().parents[1] / "docker"


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


@pytest.fixture(scope="module")
def secrets(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("secrets")
    subprocess.run(["bash", str(DOCKER / "make-secrets.sh"), str(out), "r1"], check=True, capture_output=True,
                   timeout=60)
    return out


def _accepted(argv: list[str]) -> None:
    """The CLI parses ``argv`` (option names and values); --help stops before it runs."""
    r = CliRunner().invoke(app, [*argv, "--help"])
    assert r.exit_code == 0, f"zenloc {' '.join(argv)}: {r.output[-800:]}"


def _zenloc_services(compose) -> dict:
    return {n: s for n, s in compose["services"].items() if s.get("image") == "zenloc:latest"}


def test_every_compose_command_is_a_valid_zenloc_command(compose):
    services = compose["services"]
    assert set(services) == {"router", "postgres", "service-a", "service-b", "robot"}
    assert set(_zenloc_services(compose)) == set(services) - {"postgres"}
    for name, svc in _zenloc_services(compose).items():
        _accepted(svc["command"])
    assert services["robot"]["command"][0] == "replay"
    # two service hosts, clients of the router, one fleet on the PostgreSQL container
    hosts = set()
    for name in ("service-a", "service-b"):
        cmd = services[name]["command"]
        assert cmd[:3] == ["serve", "--mode", "client"] and "--fleet" in cmd
        assert cmd[cmd.index("--store") + 1].startswith("postgresql://zenloc@postgres:")
        hosts.add(cmd[cmd.index("--host-id") + 1])
        assert services[name]["environment"]["ZENLOC_STORE_PASSWORD_FILE"] == "/run/secrets/store.pw"
    assert len(hosts) == 2
    assert services["postgres"]["environment"]["POSTGRES_PASSWORD_FILE"] == "/run/secrets/store.pw"


def test_compose_mounts_only_secrets_that_make_secrets_makes(compose, secrets):
    declared = compose["secrets"]
    for name, svc in compose["services"].items():
        for s in svc.get("secrets", []):
            assert s in declared, f"{name} uses undeclared secret {s}"
    for s, spec in declared.items():
        assert spec["file"] == f"./secrets/{s}"
        assert (secrets / s).is_file(), f"make-secrets.sh does not make {s}"
    # and every /run/secrets path a command or the environment names is mounted for that service
    for name, svc in compose["services"].items():
        text = " ".join(svc.get("command", [])) + " " + " ".join(str(v) for v in svc.get("environment", {}).values())
        for used in re.findall(r"/run/secrets/([\w.]+)", text):
            assert used in svc.get("secrets", []), f"{name} reads {used} but does not mount it"


def test_made_secrets_are_consistent(secrets):
    users = read_users(secrets / "users.txt")
    access = AccessControl.from_users(secrets / "users.txt")
    assert access.robots == ["r1"] and access.operators == ["operator"]
    for account, password in users.items():
        assert (secrets / f"{account}.pw").read_text().strip() == password
        assert len(password) >= 32
    # the router's certificate is signed by the CA and valid for its compose name
    check = subprocess.run(["openssl", "verify", "-CAfile", str(secrets / "ca.pem"), str(secrets / "router.pem")],
                           capture_output=True, text=True)
    assert check.returncode == 0, check.stderr
    text = subprocess.run(["openssl", "x509", "-in", str(secrets / "router.pem"), "-noout", "-text"],
                          capture_output=True, text=True, check=True).stdout
    assert "DNS:router" in text and "DNS:localhost" in text


def test_compose_environment_names_are_the_cli_envvars(compose):
    cli = "".join(p.read_text() for p in (Path(__file__).resolve().parents[1] / "service" / "cli").glob("*.py"))
    dockerfile = (DOCKER / "Dockerfile").read_text()
    for name, svc in _zenloc_services(compose).items():
        for var in svc.get("environment", {}):
            assert f'envvar="{var}"' in cli or f"${var}" in dockerfile, f"{name}: {var} is read by nothing"


def test_dockerfile_is_slim_non_root_with_a_status_healthcheck():
    text = (DOCKER / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim", text, re.M)
    user = re.findall(r"^USER (\S+)", text, re.M)
    assert user and user[-1] not in ("root", "0")
    copied = re.findall(r"^COPY (\S+) \S+$", text, re.M)
    for src in copied:
        assert (DOCKER.parent / src).exists(), src
    # the image holds every package the project installs, with the service's extra
    packages = tomllib.loads((DOCKER.parent / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    assert {p.rstrip("*") for p in packages["find"]["include"]} <= set(copied)
    assert re.search(r'pip install [^\n]*"\.\[service\]"', text)
    health = re.search(r"HEALTHCHECK .*?CMD (.*?)(?:\|\||$)", text.replace("\\\n", " "), re.S).group(1)
    argv = shlex.split(health.replace('"$ZENLOC_HEALTH_CONNECT"', "tcp/127.0.0.1:7447"))
    assert argv[:2] == ["zenloc", "status"]
    _accepted([a for a in argv[1:] if a != ">" and a != "/dev/null"])
    cmd = re.search(r"^CMD (\[.*\])", text, re.M).group(1)
    _accepted(yaml.safe_load(cmd))
