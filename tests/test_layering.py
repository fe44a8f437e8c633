"""The architecture's import rules: only service/ imports zenoh, only graph/ imports gtsam."""

import subprocess
import sys
from pathlib import Path

import pytest

RULES = {
    "proto": ("zenoh", "gtsam", "scipy", "filterpy", "frontends", "graph", "service"),
    "frontends": ("zenoh", "gtsam", "filterpy", "service"),
    "graph": ("zenoh", "service"),
}


@pytest.mark.parametrize("package", sorted(RULES))
def test_package_does_not_import_what_it_must_not(package):
    # Every module of the package, so a new one cannot slip past the rule.
    root = Path(__file__).resolve().parents[1] / package
    modules = sorted(f"{package}.{p.stem}" for p in root.glob("*.py") if p.stem != "__init__") or [package]
    code = ("import sys\n" + "".join(f"import {m}\n" for m in modules)
            + f"bad = [m for m in {RULES[package]!r} if m in sys.modules]\n"
            + "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True)
