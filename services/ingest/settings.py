"""`kinestream ingest` settings: flags > KINESTREAM_INGEST_* > clinic file [ingest] > defaults."""

from __future__ import annotations

from ipaddress import IPv4Network, IPv6Network
from typing import Annotated, ClassVar, Literal

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from runtime.settings import ServiceSettings
from schemas.config import UnitId
from services.ingest.tracker import DEFAULT_EVICT_IDLE_S, DEFAULT_MAX_SENSORS, DEFAULT_WINDOW


class IngestSettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="KINESTREAM_INGEST_", extra="forbid", frozen=True)
    section: ClassVar[str] = "ingest"

    host: str = "0.0.0.0"  # address to bind: 0.0.0.0 receives unicast and broadcast
    port: Annotated[int, Field(ge=0, le=65535)] = 7700  # 0: any free port (printed)
    rcvbuf: Annotated[int, Field(ge=65536)] = 16 * 1024 * 1024  # SO_RCVBUF request, bytes
    flush_ms: Annotated[float, Field(gt=0, le=1000)] = 25.0  # longest drain before publishing
    # After a drain's first datagram, keep receiving for batch_ms, or batch_per_sensor_ms per
    # sensor streaming if longer (unless max_drain or flush_ms come first): one parse and one
    # message for several datagrams, and a few samples per stream in a big clinic's bundles.
    batch_ms: Annotated[float, Field(ge=0, le=100)] = 2.0
    batch_per_sensor_ms: Annotated[float, Field(ge=0, le=10)] = 0.04
    max_drain: Annotated[int, Field(ge=1, le=65536)] = 2048  # datagrams per drain at most
    max_batch: Annotated[int, Field(ge=1, le=1_000_000)] = 4096  # samples per batch message
    window: Annotated[int, Field(ge=16, le=1 << 20)] = DEFAULT_WINDOW  # dup/late memory, records
    max_sensors: Annotated[int, Field(ge=1, le=1 << 20)] = DEFAULT_MAX_SENSORS  # tracked at most
    # A full sensor table makes room for a new sensor by forgetting the least recently seen one
    # idle at least this long.
    evict_idle_s: Annotated[float, Field(gt=0, le=86400)] = DEFAULT_EVICT_IDLE_S
    # Units whose records are accepted: None = any; "assigned" = the clinic file's units; or a
    # list. Others are rejected as unit_not_allowed.
    allow_units: Literal["assigned"] | list[UnitId] | None = None
    # Sender networks accepted (CIDR, e.g. ["10.0.0.0/8"]); None = any. Datagrams from other
    # addresses are rejected whole as source_not_allowed.
    allow_sources: list[IPv4Network | IPv6Network] | None = None
    health_period_s: Annotated[float, Field(gt=0, le=3600)] = 1.0
    reject_log_period_s: Annotated[float, Field(gt=0, le=3600)] = 10.0
    block_on_congestion: bool = True  # Zenoh: wait rather than drop when a link is congested
    # Several ingest processes on one port (SO_REUSEPORT): the kernel gives each sender (its
    # address and port) to one of them, so a unit's records all meet in one tracker.
    reuse_port: bool = False
