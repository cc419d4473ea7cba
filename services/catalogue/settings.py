"""Catalogue settings: env prefix KINESTREAM_CATALOGUE_, clinic-file section [catalogue]."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

from pydantic_settings import SettingsConfigDict

from runtime.settings import LayeredSettings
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
