"""The cloud side's settings: the receiver (`kinestream cloud`, env prefix KINESTREAM_CLOUD_) and
the catalogue's readers (`sessions`, `progress`: KINESTREAM_CATALOGUE_)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, ClassVar

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from runtime.settings import EnvList, LayeredSettings, ServiceSettings
from services.catalogue.db import default_url


class CatalogueSettings(LayeredSettings):
    model_config = SettingsConfigDict(
        env_prefix="KINESTREAM_CATALOGUE_", extra="forbid", frozen=True
    )
    section: ClassVar[str] = "catalogue"

    # The cloud archive (<archive>/<site>/<bed>/<session>.mcap).
    archive_dir: Path = Path("archive")
    # SQLAlchemy URL: `sqlite:///path` or `postgresql://user:pass@host/db`; default the SQLite
    # file `<archive>/catalogue.sqlite`.
    url: str | None = None

    def database_url(self) -> str:
        return self.url or default_url(self.archive_dir)


class CloudSettings(ServiceSettings):
    """`kinestream cloud`: the cloud's receiver."""

    model_config = SettingsConfigDict(env_prefix="KINESTREAM_CLOUD_", extra="forbid", frozen=True)

    archive_dir: Path = Path("archive")
    # Catalogue database URL (sqlite:///FILE, postgresql://...); default <archive>/catalogue.sqlite
    catalogue_url: str | None = None
    # Archive only these sites (empty: every site that offers).
    sites: EnvList = []
    # The cloud's own site id: its health goes to kinestream/<site>/health/cloud/<instance>.
    site: str = "cloud"
    instance: str = "cloud"
    # Ask every site for its waiting files this often (s): catches up after a link drop.
    poll_every_s: Annotated[float, Field(gt=0)] = 5.0
    # Bytes per query; one transfer resumes at a multiple of what it had.
    chunk_bytes: Annotated[int, Field(gt=0, le=8 << 20)] = 1 << 20
    # A chunk (or a confirmation) not answered within this long: the link is down (s).
    query_timeout_s: Annotated[float, Field(gt=0)] = 10.0
    # Files transferred at once.
    workers: Annotated[int, Field(ge=1, le=64)] = 2
