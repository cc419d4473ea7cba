"""Typed settings for every service: flags > environment > clinic-file section > defaults.

Each service subclasses `ServiceSettings` with its own env prefix (KINESTREAM_INGEST_, ...) and
its clinic-file section (`[ingest]`, ...). `load_settings` fills `site` from the clinic file.
"""

from __future__ import annotations

import contextvars
import json
import zlib
from pathlib import Path
from typing import Annotated, Any, ClassVar, TypeVar

from pydantic import BeforeValidator, Field, ValidationError, model_validator
from pydantic_settings import (
    BaseSettings,
    InitSettingsSource,
    NoDecode,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

from schemas.config import format_validation_error, load_clinic_config
from schemas.errors import ConfigError

# The clinic-file section being applied by load_settings (None outside a load).
_FILE_VALUES: contextvars.ContextVar[dict[str, Any] | None] = contextvars.ContextVar(
    "_FILE_VALUES", default=None
)


class LayeredSettings(BaseSettings):
    """Settings read from flags, then the environment, then a clinic-file section."""

    model_config = SettingsConfigDict(extra="forbid", frozen=True)
    section: ClassVar[str] = ""

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        file_source = InitSettingsSource(settings_cls, init_kwargs=dict(_FILE_VALUES.get() or {}))
        return init_settings, env_settings, file_source


def split_list(v: Any) -> Any:
    """An environment value for a list: a JSON list or comma-separated items ("" = none)."""
    if isinstance(v, str):
        v = v.strip()
        if v.startswith("["):
            return json.loads(v)
        return [e.strip() for e in v.split(",") if e.strip()]
    return v


# A list[str] setting that the environment may give as "a,b" or '["a", "b"]'.
EnvList = Annotated[list[str], NoDecode, BeforeValidator(split_list)]


def worker_of(bed: str, workers: int) -> int:
    """Which of `workers` processes owns `bed`: a stable hash, the same in every process."""
    return zlib.crc32(bed.encode()) % workers


Nice = Annotated[int, Field(ge=0, le=19)]  # a Linux nice value a service may take
SINK_NICE = 10  # the recorder's, the console's and the archive sender's `cpu_nice`


class ServiceSettings(LayeredSettings):
    """Base of every service's settings."""

    site: str = "clinic"
    config: Path | None = None  # the clinic TOML file
    instance: str = "0"  # this process's id within its service (health keys, load sharing)
    # The process's nice value (runtime.service.yield_cpu): the sinks (`SINK_NICE`) yield the
    # CPU to the live path, whose latency is the clinic's, and catch up from their queues.
    cpu_nice: Nice = 0


class ShardedSettings(ServiceSettings):
    """A service whose beds are shared by `workers` processes (fusion, kinematics)."""

    workers: int = Field(1, ge=1)
    worker: int = Field(0, ge=0)

    @model_validator(mode="after")
    def _worker_in_range(self) -> ShardedSettings:
        if self.worker >= self.workers:
            raise ValueError(f"worker {self.worker} must be < workers {self.workers}")
        return self

    def owns(self, bed: str) -> bool:
        return worker_of(bed, self.workers) == self.worker


S = TypeVar("S", bound=BaseSettings)


def load_settings(cls: type[S], *, config: str | Path | None = None, **flags: Any) -> S:
    """Build `cls` from flags (None values are ignored), environment and the clinic file."""
    file_values: dict[str, Any] = {}
    if config is not None:
        clinic = load_clinic_config(config)
        section = getattr(cls, "section", "")
        file_values = dict(getattr(clinic, section)) if section else {}
        if "site" in cls.model_fields:
            file_values["site"] = clinic.site
        if "config" in cls.model_fields:
            flags["config"] = Path(config)
    token = _FILE_VALUES.set(file_values)
    try:
        return cls(**{k: v for k, v in flags.items() if v is not None})
    except ValidationError as err:
        prefix = cls.model_config.get("env_prefix", "")
        raise ConfigError(
            format_validation_error(err, source=f"settings {cls.__name__} (env prefix {prefix})")
        ) from None
    finally:
        _FILE_VALUES.reset(token)
