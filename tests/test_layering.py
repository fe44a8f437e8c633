"""The architecture's import rules: only service/ imports zenoh, only graph/ imports gtsam."""

import subprocess
import sys

import pytest

RULES = {
    "proto": ("zenoh", "gtsam", "scipy", "filterpy", "frontends", "graph", "service"),
    "frontends": ("zenoh", "gtsam", "filterpy", "service"),
    "graph": ("zenoh", "service"),
}


@pytest.mark.parametrize("package", sorted(RULES))
def test_package_does_not_import_what_it_must_not(package):
    modules = {"proto": ["proto"],
               "frontends": ["frontends.laser2d", "frontends.loop_closure", "frontends.correlative"],
               "graph": ["graph.pose_graph", "graph.fuser", "graph.loops"]}[package]
    code = ("import sys\n" + "".join(f"import {m}\n" for m in modules)
            + f"bad = [m for m in {RULES[package]!r} if m in sys.modules]\n"
            + "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True)
