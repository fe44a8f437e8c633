"""``zenloc certs``: a private CA and a router certificate for zenoh's ``tls/`` links.

A LAN deployment rarely has a PKI; this makes the minimum with the ``openssl`` command
(present on any host that runs a TLS stack): ``ca.pem`` (give it to every robot and the
service), ``router.pem`` + ``router.key`` (the router's, valid for the names and
addresses it is reached by). The CA key stays in the directory to sign more later.
"""

from __future__ import annotations

import ipaddress
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

from proto.errors import BadInput, DataError

__all__ = ["Certificates", "make_certificates"]


@dataclass(frozen=True)
class Certificates:
    ca: Path
    certificate: Path
    private_key: Path


def _san(hosts: list[str]) -> str:
    out = []
    for h in hosts:
        try:
            ipaddress.ip_address(h)
            out.append(f"IP:{h}")
        except ValueError:
            if not h or any(c in h for c in ",= \t\n/"):
                raise BadInput(f"not a host name or address: {h!r}") from None
            out.append(f"DNS:{h}")
    return ",".join(out)


def _openssl(*args: str, cwd: Path) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise DataError("the openssl command is needed to make certificates (apt install openssl)")
    done = subprocess.run([exe, *args], cwd=cwd, capture_output=True, text=True)
    if done.returncode != 0:
        raise DataError(f"openssl {args[0]} failed: {done.stderr.strip()[-400:]}")


def make_certificates(directory: Path, hosts: list[str], days: int = 825, name: str = "router") -> Certificates:
    """CA (made once, reused) + a certificate for ``hosts`` signed by it, in ``directory``."""
    if not hosts:
        raise BadInput("at least one host name or address is needed for the certificate")
    if days < 1:
        raise BadInput("days must be >= 1")
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    ca, ca_key = d / "ca.pem", d / "ca.key"
    if not ca.exists():
        _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout", ca_key.name, "-out", ca.name,
                 "-days", str(days), "-subj", "/CN=zenloc deployment CA", cwd=d)
        ca_key.chmod(0o600)
    cert, key, csr, ext = d / f"{name}.pem", d / f"{name}.key", d / f"{name}.csr", d / f"{name}.ext"
    ext.write_text(f"subjectAltName={_san(hosts)}\nextendedKeyUsage=serverAuth\n")
    try:
        _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout", key.name, "-out", csr.name,
                 "-subj", f"/CN={hosts[0]}", cwd=d)
        key.chmod(0o600)
        _openssl("x509", "-req", "-in", csr.name, "-CA", ca.name, "-CAkey", ca_key.name, "-CAcreateserial",
                 "-out", cert.name, "-days", str(days), "-extfile", ext.name, cwd=d)
    finally:
        csr.unlink(missing_ok=True)
        ext.unlink(missing_ok=True)
    return Certificates(ca=ca, certificate=cert, private_key=key)
