"""Typed settings of `kinestream kinematics` (env KINESTREAM_KINEMATICS_*, clinic [kinematics])."""

from __future__ import annotations

from typing import Annotated, Any, ClassVar

from pydantic import Field, field_validator, model_validator
from pydantic_settings import NoDecode, SettingsConfigDict

from schemas.settings import ServiceSettings


class KinematicsSettings(ServiceSettings):
    model_config = SettingsConfigDict(
        env_prefix="KINESTREAM_KINEMATICS_", extra="forbid", frozen=True
    )
    section: ClassVar[str] = "kinematics"

    # --- alignment (align.py) ----------------------------------------------------------------
    stale_ms: float = Field(100.0, gt=0)  # a segment with no sample this close is stale
    tolerance_ms: float = Field(10.0, ge=0)  # a segment sample may be held this long, no more
    max_wait_ms: float = Field(250.0, gt=0)  # a distal sample waits this long for the other
    # --- functional calibration (functional.py) ----------------------------------------------
    functional: bool = True
    functional_period_s: float = Field(2.0, gt=0)  # how often an estimate is attempted
    # --- analytics (analytics.py) ------------------------------------------------------------
    analytics_period_s: float = Field(1.0, gt=0)  # live Analytics per joint this often
    idle_summary_s: float = Field(10.0, gt=0)  # no data this long ends the session (summary)
    health_interval_s: float = Field(1.0, gt=0)
    # --- which beds: a list (empty = all), and/or a share of `workers` by a stable hash ------
    beds: Annotated[list[str], NoDecode] = []
    workers: int = Field(1, ge=1)
    worker: int = Field(0, ge=0)

    @field_validator("beds", mode="before")
    @classmethod
    def _split(cls, v: Any) -> Any:
        if isinstance(v, str):  # environment: comma-separated
            return [b.strip() for b in v.split(",") if b.strip()]
        return v

    @model_validator(mode="after")
    def _worker_in_range(self) -> KinematicsSettings:
        if self.worker >= self.workers:
            raise ValueError(f"worker {self.worker} must be < workers {self.workers}")
        return self
