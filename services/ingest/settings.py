"""`kinestream ingest` settings: flags > KINESTREAM_INGEST_* > clinic file [ingest] > defaults."""

from __future__ import annotations

from typing import Annotated, ClassVar

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from schemas.settings import ServiceSettings
from services.ingest.tracker import DEFAULT_MAX_SENSORS, DEFAULT_WINDOW


class IngestSettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="KINESTREAM_INGEST_", extra="forbid", frozen=True)
    section: ClassVar[str] = "ingest"

    host: str = "0.0.0.0"  # address to bind: 0.0.0.0 receives unicast and broadcast
    port: Annotated[int, Field(ge=0, le=65535)] = 7700  # 0: any free port (printed)
    rcvbuf: Annotated[int, Field(ge=65536)] = 4 * 1024 * 1024  # SO_RCVBUF request, bytes
    flush_ms: Annotated[float, Field(gt=0, le=1000)] = 5.0  # longest drain before publishing
    max_drain: Annotated[int, Field(ge=1, le=65536)] = 512  # datagrams per drain at most
    max_batch: Annotated[int, Field(ge=1, le=1_000_000)] = 4096  # samples per batch message
    window: Annotated[int, Field(ge=16, le=1 << 20)] = DEFAULT_WINDOW  # dup/late memory, records
    max_sensors: Annotated[int, Field(ge=1, le=1 << 20)] = DEFAULT_MAX_SENSORS  # tracked at most
    health_period_s: Annotated[float, Field(gt=0, le=3600)] = 1.0
    reject_log_period_s: Annotated[float, Field(gt=0, le=3600)] = 10.0
    block_on_congestion: bool = True  # Zenoh: wait rather than drop when a link is congested
