"""Archive settings. Clinic side: env prefix KINESTREAM_ARCHIVE_; cloud side: KINESTREAM_CLOUD_.
(No clinic-file section: `ClinicConfig` has none for them yet; the site comes from the file.)"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from runtime.settings import EnvList, LayeredSettings, ServiceSettings


class ArchiveSettings(ServiceSettings):
    """`kinestream archive`: the clinic's sender."""

    model_config = SettingsConfigDict(env_prefix="KINESTREAM_ARCHIVE_", extra="forbid", frozen=True)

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


class CloudSettings(LayeredSettings):
    """`kinestream cloud`: the cloud's receiver."""

    model_config = SettingsConfigDict(env_prefix="KINESTREAM_CLOUD_", extra="forbid", frozen=True)

    archive_dir: Path = Path("archive")
    # Catalogue database URL (sqlite:///FILE, postgresql://...); default <archive>/catalogue.sqlite
    catalogue_url: str | None = None
    # Archive only these sites (empty: every site that offers).
    sites: EnvList = []
    instance: str = "cloud"
    # Ask every site for its waiting files this often (s): catches up after a link drop.
    poll_every_s: Annotated[float, Field(gt=0)] = 5.0
    # Bytes per query; one transfer resumes at a multiple of what it had.
    chunk_bytes: Annotated[int, Field(gt=0, le=8 << 20)] = 1 << 20
    # A chunk (or a confirmation) not answered within this long: the link is down (s).
    query_timeout_s: Annotated[float, Field(gt=0)] = 10.0
    # Files transferred at once.
    workers: Annotated[int, Field(ge=1, le=64)] = 2
