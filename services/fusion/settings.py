"""Typed settings of `kinestream fusion` (env KINESTREAM_FUSION_*, clinic section [fusion])."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar, Literal

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from runtime.settings import ShardedSettings


class FusionSettings(ShardedSettings):
    model_config = SettingsConfigDict(env_prefix="KINESTREAM_FUSION_", extra="forbid", frozen=True)
    section: ClassVar[str] = "fusion"

    # --- filter ------------------------------------------------------------------------------
    mode: Literal["9d", "6d"] = "9d"  # 9D uses the magnetometer for heading; 6D ignores it
    resync_gap_s: float = Field(0.5, gt=0)  # longer gaps re-synchronise the filter
    reorder_window_s: float = Field(0.05, ge=0)  # late samples within this are sorted in
    # Inboxes are processed this often; under load a pass takes longer and batches grow.
    process_interval_s: float = Field(0.02, gt=0)  # timers (stale buffers, calibrations)
    # After a pass over N sensors the next waits N x this, at most max_pass_wait_s: passes of
    # a big clinic carry several samples per sensor (a pass costs mostly per sensor).
    pass_wait_per_sensor_s: float = Field(40e-6, ge=0, le=0.01)
    max_pass_wait_s: float = Field(0.025, ge=0, le=1.0)
    max_queue: int = Field(20_000, ge=100)  # input messages waiting at most (more: lost)
    stale_flush_s: float = Field(0.25, gt=0)  # a sensor silent this long: release its buffer
    # Load sharing (`workers`, `worker`): beds split by runtime.settings.worker_of.
    # --- clock ---------------------------------------------------------------------------------
    clock_window_s: float = Field(60.0, gt=1)  # drift fit window
    clock_slew_s: float = Field(2.0, gt=0)  # model corrections are slewed over this, not stepped
    # --- calibration (docs/calibration.md) --------------------------------------------------
    auto_calibrate: bool | None = None  # None: the clinic file's `auto_calibrate`
    auto_window_s: float = Field(2.0, gt=0.2)  # stillness needed for auto-calibration
    settle_s: float = Field(1.0, ge=0)  # filter settling after a start/reset, not used
    still_gyr_rad_s: float = Field(0.1, gt=0)  # max |gyro - bias| in the window (5.7 °/s)
    still_acc_std: float = Field(0.15, gt=0)  # max per-axis accelerometer std, m/s²
    still_spread_deg: float = Field(3.0, gt=0)  # max orientation deviation from the window mean
    max_gap_s: float = Field(0.25, gt=0)  # a longer hole in the window refuses calibration
    max_tilt_deg: float = Field(45.0, gt=0, le=90)  # reference segment's Y axis vs. vertical
    # CPU the timers spend on auto-calibration windows at most, all beds together, per
    # process_interval_s (a late tick has the intervals it missed, up to 4; a window costs
    # milliseconds; one is always evaluated): ms.
    auto_calibration_ms_per_tick: float = Field(10.0, ge=0, le=1000)
    recent_s: float = Field(1.0, ge=0)  # a command may use a still window ending this recently
    session_idle_s: float = Field(5.0, gt=0)  # no data this long: the next data is a new session
    # Calibrations kept here survive a restart of this process within a session (state.py).
    state_dir: Path | None = None
    health_interval_s: float = Field(1.0, gt=0)
