"""Shared fixtures, and the rules that keep the suite honest.

* The shared real recordings (``../shared/data``) are read through ``data_dir``; every test
  that needs them (directly or through another fixture) carries ``@pytest.mark.realdata``,
  checked at collection.
* Under ``CI=true`` (``.ci/run``) a missing ``../shared/data`` is an error, not a skip: the
  suite cannot go green by skipping its real-data tests. The same holds for PostgreSQL
  (``pg_cluster``, ``pg_url``: a throwaway cluster of the tests' own, tests/pg.py).
"""

import os
from pathlib import Path

import pytest

from tests.pg import pg_cluster, pg_url  # noqa: F401 (fixtures: a throwaway PostgreSQL, tests/pg.py)

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _in_ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


def pytest_collection_modifyitems(config, items):
    unmarked = [item.nodeid for item in items
                if "data_dir" in getattr(item, "fixturenames", ()) and item.get_closest_marker("realdata") is None]
    if unmarked:
        raise pytest.UsageError("tests that read the shared data need @pytest.mark.realdata: " + ", ".join(unmarked))


@pytest.fixture(scope="session")
def data_dir() -> Path:
    if not DATA.is_dir():
        if _in_ci():
            pytest.fail(f"shared data not found at {DATA} (CI=true: the real-data tests must run)", pytrace=False)
        pytest.skip(f"shared data not found at {DATA}")
    return DATA


@pytest.fixture(scope="session")
def intel_head(data_dir):
    """The first 400 s of the real Intel Research Lab log (its first loop relations start near 360 s)."""
    from formats.carmen import read_carmen
    return read_carmen(data_dir / "carmen" / "intel.clf.bz2", max_seconds=400)
