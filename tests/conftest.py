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
    """The first three minutes of the real Intel Research Lab log."""
    from service.carmen import read_carmen
    return read_carmen(data_dir / "carmen" / "intel.clf.bz2", max_seconds=180)
