"""The pipeline contract: what every robot's pipeline offers, whatever its sensor.

    odometry ─► add_odometry(stamp, pose) ─► OdometryOutcome   (the motion model: the fused pose)
    scan     ─► add(message)              ─► Outcome           (the sensor model: frontend, graph,
                                                                  correction)
    status   ─► counters()                ─► Counters
    queries  ─► trajectory(), and what ``capabilities`` declares (maps, plans, relocalization)
    durable  ─► snapshot() / restore(stored) / changes()        (Capability.DURABLE)

One implementation per sensor kind (the ``kind`` each declares, named in proto's message
registry): 2D laser mapping (``pipelines.mapping2d``), 2D localization on a frozen map
(``pipelines.localization2d``), spinning-laser sweeps (``pipelines.sweeps``) and turntable
frames (``pipelines.turntable``). The service picks one when a robot's first scan says
which sensor it has (``service.workers``); odometry that came before it is carried over
(``OdometryFusion.continue_from``). Outcomes are plain data, so they cross a process
boundary as they are.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import ClassVar, NamedTuple, Optional, Protocol, runtime_checkable

import numpy as np

__all__ = ["Capability", "Counters", "FusedPose", "OdometryOutcome", "Outcome", "Pipeline"]


class Capability(str, Enum):
    """A query a pipeline can answer (beyond pose, trajectory and status, which every one does)."""

    MAP_FILE = "map_file"              # snapshot(): a zenloc map file (zenloc map save)
    OCCUPANCY = "occupancy"            # occupancy(): the occupancy grid of its keyframe scans
    CLOUD = "cloud"                    # world_points(): a 3D robot's cloud
    TRAVERSABILITY = "traversability"  # grid(): the traversability grid
    EXPLORE = "explore"                # explore(): the next scan position
    PLAN = "plan"                      # plan(x, y): a path on the grid
    RELOCALIZE = "relocalize"          # relocalize(hint, cov): where the latest scan is on a map
    DURABLE = "durable"                # snapshot() / restore() / changes(): kept by a store


class OdometryOutcome(NamedTuple):
    """The published pose after one odometry message."""

    pose: np.ndarray        # map frame once ``in_map``; before the first correction, the filter's state
    covariance: np.ndarray  # world-additive (x, y, theta)
    in_map: bool            # False until a scan placed the robot: then odometry is all there is


@dataclass(frozen=True)
class FusedPose:
    """The published pose right after a scan's correction."""

    stamp: float
    pose: np.ndarray
    covariance: np.ndarray


@dataclass(frozen=True)
class Outcome:
    """What one measurement did."""

    stamp: float
    pose: np.ndarray          # graph pose of the scan (map frame)
    covariance: np.ndarray    # world-additive (x, y, theta)
    keyframe: Optional[int]   # key if this scan became (or completed) a keyframe
    loops_accepted: int       # by this scan
    loops_rejected: int
    matched: bool
    processing_ms: float
    fused: Optional[FusedPose] = None   # None before the filter has a map pose


@dataclass(frozen=True)
class Counters:
    """What the robot's status shows of its pipeline."""

    scans_processed: int = 0
    keyframes: int = 0
    loops_accepted: int = 0
    loops_rejected: int = 0
    last_scan_stamp: Optional[float] = None
    mode: str = "mapping"
    loops_pending: int = 0
    loop_precision: Optional[float] = None
    loops_violated: int = 0
    localized: bool = False
    relocalizations: int = 0
    degenerate_scans: int = 0
    sparse_scans: int = 0


@runtime_checkable
class Pipeline(Protocol):
    """One robot's pipeline (see the module docstring)."""

    kind: ClassVar[str]
    capabilities: ClassVar[frozenset[Capability]]
    name: str

    def add_odometry(self, stamp: float, pose) -> OdometryOutcome: ...

    def add(self, message) -> Outcome: ...

    def counters(self) -> Counters: ...

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]: ...
