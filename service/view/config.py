"""The view's and the recorder's settings (typed, strict)."""

from __future__ import annotations

from typing import Optional

from pydantic import BaseModel, ConfigDict, Field

from client.session import DEFAULT_CONNECT, ZenohSettings

__all__ = ["SourceConfig", "ViewConfig", "RecordConfig"]


class SourceConfig(BaseModel):
    """How the view follows the service (what it may cost it)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    zenoh: ZenohSettings = ZenohSettings(connect=DEFAULT_CONNECT)
    status_every: float = Field(1.0, ge=0.1, le=60, description="seconds between status (and pose-latency) "
                                                                 "queries: one wildcard query each")
    map_min_interval: float = Field(2.0, ge=0.0, le=3600, description="at least this many seconds between two "
                                    "map queries of one robot (a map is queried only after its revision changed)")
    maps_per_s: float = Field(1.0, gt=0, le=100, description="map queries per second at most, all robots "
                              "together (the robot whose map waited longest goes first)")
    query_timeout: float = Field(10.0, gt=0, le=600)
    trail: int = Field(2000, ge=0, le=200_000, description="trajectory points kept per robot (thinned to "
                                                           "trail_step)")
    trail_step: float = Field(0.02, ge=0, description="m: a pose closer than this to the last trail point "
                                                      "is not added to the trail")
    max_robots: int = Field(1024, ge=1, description="robots followed at most (names come from the network)")


class ViewConfig(BaseModel):
    """``zenloc view``: the web page and the Foxglove WebSocket server."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    source: SourceConfig = SourceConfig()
    host: str = Field("127.0.0.1", description="the page's address: loopback unless told otherwise")
    port: int = Field(8080, ge=0, le=65535, description="the page's port (0: a free one)")
    foxglove_port: Optional[int] = Field(8765, ge=0, le=65535,
                                         description="Foxglove WebSocket port (0: a free one; None: off)")
    rate: float = Field(12.0, ge=10.0, le=100.0, description="frames per second to the page and Foxglove: "
                        "each carries the newest pose of every robot that moved since the last (12: 8 robots "
                        "cost ~9 % of a core with a page and Foxglove watching, 20: ~11 %; docs/view.md)")
    max_clients: int = Field(32, ge=1, description="page WebSocket clients at once")


class RecordConfig(BaseModel):
    """``zenloc record OUT.mcap``: the Foxglove channels into a file."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    source: SourceConfig = SourceConfig()
    rate: float = Field(20.0, ge=1.0, le=100.0, description="frames per second written")
