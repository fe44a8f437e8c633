from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="session")
def data_dir() -> Path:
    if not DATA.is_dir():
        pytest.skip(f"shared data not found at {DATA}")
    return DATA


@pytest.fixture(scope="session")
def intel_head(data_dir):
    """The first 400 s of the real Intel Research Lab log (its first loop relations start near 360 s)."""
    from formats.carmen import read_carmen
    return read_carmen(data_dir / "carmen" / "intel.clf.bz2", max_seconds=400)
