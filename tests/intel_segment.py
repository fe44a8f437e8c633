"""A real map for the output tests: the 2D pipeline run on the first 120 s of the Intel log
(transport-free, ~2 s), built once per test process and shared by the files that need it."""

from __future__ import annotations

import functools
from pathlib import Path

SECONDS = 120.0


@functools.lru_cache(maxsize=None)
def intel_segment(data_dir: Path, seconds: float = SECONDS):
    """(pipeline, snapshot StoredMap, zlmap bytes) after feeding the log's first ``seconds``."""
    import tempfile

    from evaluation.offline import feed
    from formats.carmen import read_carmen
    from pipelines.mapping2d import LaserMapping
    from service.store import SQLiteStore

    log = read_carmen(data_dir / "carmen" / "intel.clf.bz2", max_seconds=seconds)
    pipe = LaserMapping("intel")
    for _ in feed(pipe, log.records):
        pass
    m = pipe.snapshot()
    with tempfile.TemporaryDirectory(prefix="zenloc-test-") as d:
        path = Path(d) / "intel.zlmap"
        with SQLiteStore(path, "intel") as store:
            store.write_map(m)
        data = path.read_bytes()
    return pipe, m, data


def write_segment_map(data_dir: Path, path: Path) -> Path:
    path.write_bytes(intel_segment(data_dir)[2])
    return path
