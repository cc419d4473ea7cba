"""Settings of the clinic's archive sender: env prefix KINESTREAM_ARCHIVE_, clinic-file section
[archive] (the site comes from the file). The cloud's receiver has its own
(services/catalogue/settings.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, ClassVar

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from runtime.settings import SINK_NICE, Nice, ServiceSettings


class ArchiveSettings(ServiceSettings):
    """`kinestream archive`: the clinic's sender."""

    model_config = SettingsConfigDict(env_prefix="KINESTREAM_ARCHIVE_", extra="forbid", frozen=True)
    section: ClassVar[str] = "archive"
    cpu_nice: Nice = SINK_NICE  # a sink (runtime.service.yield_cpu)

    # `kinestream run` starts the sender too (also `run --archive`). Off by default: a clinic
    # without a cloud sends nothing.
    enabled: bool = False
    # The recorder's data directory (<data>/<site>/<bed>/<session>.mcap).
    data_dir: Path = Path("data")
    # Look for newly closed files this often (s).
    scan_every_s: Annotated[float, Field(gt=0)] = 5.0
    # A torn file is recovered (then sent) once it has not changed for this long (s).
    settle_s: Annotated[float, Field(ge=0)] = 10.0
    # Announce the files still waiting for the cloud this often (s), besides each new one.
    offer_every_s: Annotated[float, Field(gt=0)] = 30.0
    # Delete a file this many days after the cloud confirmed it. 0: never (the default).
    retention_days: Annotated[float, Field(ge=0)] = 0.0
    # The largest byte range served per query.
    max_chunk_bytes: Annotated[int, Field(gt=0)] = 8 << 20
