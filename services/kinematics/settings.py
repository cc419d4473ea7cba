"""Typed settings of `kinestream kinematics` (env KINESTREAM_KINEMATICS_*, clinic [kinematics])."""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from runtime.settings import EnvList, ShardedSettings


class KinematicsSettings(ShardedSettings):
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
    # --- analytics (analytics.py) ------------------------------------------------------------
    analytics_period_s: float = Field(1.0, gt=0)  # live Analytics per joint this often
    idle_summary_s: float = Field(10.0, gt=0)  # no data this long ends the session (summary)
    health_interval_s: float = Field(1.0, gt=0)
    # --- load: input messages waiting at most (more are lost, counted), and the backlog above
    # which live analytics (derived) are skipped until the joint angles have caught up: more
    # messages waiting than `shed_analytics_above`, or a message taken after waiting longer
    # than `shed_analytics_after_ms` (the backlog in time: one bundle per fusion pass).
    max_queue: int = Field(20_000, ge=100)
    shed_analytics_above: int = Field(200, ge=1)
    shed_analytics_after_ms: float = Field(100.0, gt=0)
    # --- rounds: an idle service computes each fusion bundle at once; once a round carried
    # more than `gather_above_streams` (bed, segment) streams, rounds are `round_period_ms`
    # apart or more: a bundle sooner waits for the next (at most that long), so a round takes
    # two passes of a big clinic at little more than the cost of one. 0: never gather.
    gather_above_streams: int = Field(100, ge=0)
    round_period_ms: float = Field(30.0, ge=0, le=1000)
    # --- bed tables: ids come from the network; past this many beds the one fed longest ago
    # is forgotten (counted in health), so made-up bed ids cannot exhaust memory.
    max_beds: int = Field(1_000, ge=1)
    # --- which beds: a list (empty = all), and/or a share of `workers` by a stable hash ------
    beds: EnvList = []  # plus `workers`/`worker` (ShardedSettings)
