"""The architecture's import rules: imports point downward only, no circle, small modules.

    proto/          the contract: pydantic + numpy only
    frontends/      local (raw sensor data -> factors)      on proto
    graph/          global (factors -> poses; gtsam)        on proto
    maps/           maps derived from the graph             on proto
    formats/        readers and writers of recorded data    on proto
    pipelines/      one robot's pipeline per sensor kind    on frontends, graph, maps, proto
    evaluation/     metrics, pair evaluation, plots         on pipelines, formats, ... (no transport)
    client/         the robot side: zenoh + proto only
    service/        transport and orchestration             on everything; the only place
                    importing psycopg (the PostgreSQL store, service/store_pg.py)
"""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = ("proto", "frontends", "graph", "maps", "formats", "pipelines", "evaluation", "client", "service")
HEAVY = ("gtsam", "scipy", "filterpy", "open3d", "matplotlib", "cv2")

DATABASE = ("psycopg", "psycopg_pool")

RULES = {
    "proto": ("zenoh", *HEAVY, *(p for p in PROJECT if p != "proto")),
    "frontends": ("zenoh", "gtsam", "filterpy", "graph", "maps", "formats", "pipelines", "evaluation", "client",
                  "service"),
    "graph": ("zenoh", "open3d", "frontends", "maps", "formats", "pipelines", "evaluation", "client", "service"),
    "maps": ("zenoh", "gtsam", "filterpy", "open3d", "frontends", "graph", "formats", "pipelines", "evaluation",
             "client", "service"),
    "formats": ("zenoh", "gtsam", "filterpy", "frontends", "graph", "maps", "pipelines", "evaluation", "client",
                "service"),
    "pipelines": ("zenoh", "formats", "evaluation", "client", "service"),
    "evaluation": ("zenoh", "client", "service"),
    "client": (*HEAVY, *(p for p in PROJECT if p not in ("client", "proto"))),
}
RULES = {package: (*rule, *DATABASE) for package, rule in RULES.items()}


def _modules(package: str) -> list[str]:
    root = ROOT / package
    out = []
    for p in sorted(root.rglob("*.py")):
        rel = p.relative_to(ROOT).with_suffix("")
        parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
        out.append(".".join(parts))
    return out


@pytest.mark.parametrize("package", sorted(RULES))
def test_package_does_not_import_what_it_must_not(package):
    # Every module of the package, so a new one cannot slip past the rule.
    modules = _modules(package)
    assert modules, package
    code = ("import sys\n" + "".join(f"import {m}\n" for m in modules)
            + f"bad = sorted(m for m in {RULES[package]!r} if m in sys.modules)\n"
            + "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


def test_the_store_imports_psycopg_only_for_a_postgresql_store():
    code = ("import sys, service.store, service.workers, service.server\n"
            "assert 'psycopg' not in sys.modules\n"
            "import service.store_pg\n"
            "assert 'psycopg' in sys.modules\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


def test_rules_cover_every_package_and_leave_no_circle():
    """Every project package has a rule (service: the top, may use all), and the allowed
    dependencies form no cycle."""
    assert set(RULES) | {"service"} == set(PROJECT)
    allowed = {p: {q for q in PROJECT if q != p and q not in RULES.get(p, ())} for p in PROJECT}
    state: dict[str, int] = {}

    def visit(p, path):
        if state.get(p) == 1:
            raise AssertionError(f"possible import circle: {' -> '.join(path + [p])}")
        if state.get(p) == 2:
            return
        state[p] = 1
        for q in sorted(allowed[p]):
            visit(q, path + [p])
        state[p] = 2

    # the rules allow a DAG only if, ignoring the top (service), no package may reach itself
    for p in PROJECT:
        visit(p, [])


def test_no_module_over_40_kB():
    big = [(str(p.relative_to(ROOT)), p.stat().st_size) for pkg in PROJECT for p in (ROOT / pkg).rglob("*.py")
           if p.stat().st_size > 40_000]
    assert not big, big
