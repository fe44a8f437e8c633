"""``zenloc serve --data-dir``: every robot's pipeline journaled to, and restored from, its store.

    scan ─► pipeline ─► journal: ScanBatch ─► store.append (COMMIT) ─► the scan is acked
"""

from __future__ import annotations

import logging
from pathlib import Path

from pipelines.durable import PipelineJournal, restore
from pipelines.mapping2d import PipelineConfig, RobotPipeline
from service.store import SQLiteStore, robot_store_path

log = logging.getLogger("zenloc.store")


def durable_pipeline(config: PipelineConfig, data_dir: str, name: str) -> RobotPipeline:
    """The pipeline factory of ``zenloc serve --data-dir``: restored from, and journaled to,
    DATA_DIR/<robot>.zlmap (picklable through functools.partial, for process workers)."""
    path = robot_store_path(data_dir, name)
    Path(data_dir).mkdir(parents=True, exist_ok=True)
    store = SQLiteStore(path, name)
    pipe = RobotPipeline(name, config)
    stored = store.load()
    if stored.scans:
        restore(pipe, stored)
        log.warning("robot %s: resumed from %s (%d keyframes, %d factors, %d scans)", name, path,
                    len(stored.keyframes), len(stored.factors), len(stored.scans))
    pipe.journal = PipelineJournal(pipe, store)
    pipe.store = store
    return pipe
