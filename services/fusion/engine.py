"""The fusion pipeline without I/O: ingest bundles in, orientation/segment batches and messages
out. A newcomer reads it in this order:

- `intake.Intake`: bundles into per-sensor inboxes (routes, counts of what is not kept);
- `passes.FusionPass`: a processing pass over them (`block`, `filters`: reorder buffer, VQF
  or device data; session clock; segment orientations), vectorised over all sensors;
- `beds.Beds`: sessions and calibrations (rings of recent output, windows, timers);
- `health`: the counters as `FusionHealth`.

`FusionEngine` ties them together: `handle_bundle` takes one bundle as published, `process`
runs a pass, `tick` runs a pass and the timers (stale reorder buffers, pending calibrations,
auto-calibration), `request_calibration` starts a command, `set_config` swaps the assignment at
run time. Everything produced goes to the outbox: `drain_batches()` gives it as the Zenoh edge
publishes it, one `BatchesOut` per pass (`outputs.expand` for one output per sensor).
"""

from __future__ import annotations

import logging
import time
from typing import Any

from runtime.rejects import Refusals
from schemas.config import ClinicConfig
from schemas.messages import CalibrateRequest, Calibration, FusionHealth
from services.fusion.assignment import Assignment
from services.fusion.beds import MAX_PENDING_CALIBRATIONS, Beds, BedState
from services.fusion.filters import FilterBank
from services.fusion.health import fusion_health
from services.fusion.intake import Intake, Route
from services.fusion.outputs import (
    BatchesOut,
    CalibrationOut,
    EventOut,
    OrientationOut,
    Out,
    SegmentOut,
    expand,
)
from services.fusion.passes import FusionPass
from services.fusion.settings import FusionSettings

__all__ = [
    "MAX_PENDING_CALIBRATIONS",
    "BatchesOut",
    "CalibrationOut",
    "EventOut",
    "FusionEngine",
    "OrientationOut",
    "SegmentOut",
    "expand",
]


class FusionEngine:
    """One fusion worker's state: filters, clocks, assignment, calibrations (no I/O)."""

    def __init__(self, config: ClinicConfig, settings: FusionSettings) -> None:
        self.settings = settings
        self.site = settings.site
        self.outbox: list[Out] = []
        self.bank = FilterBank(
            mode9d=settings.mode == "9d",
            resync_gap_s=settings.resync_gap_s,
            reorder_window_s=settings.reorder_window_s,
        )
        self.intake = Intake(worker=settings.worker)
        self.bed_sessions = Beds(settings, self.bank, self.outbox)
        self.fusion_pass = FusionPass(settings, self.bank, self.bed_sessions, self.outbox)
        self.assignment: Assignment | None = None
        # Control-plane input refused, by reason (health's `rejected`; logged at most once per
        # reason per 10 s): `command`, `calibrate_request`, `assignment` (control.py).
        self.refusals = Refusals(logging.getLogger("kinestream.fusion"), clock=time.monotonic)
        self._apply_config(config)

    # --- what the parts hold, by the names callers use ------------------------------------------
    @property
    def beds(self) -> dict[str, BedState]:
        return self.bed_sessions.beds

    @property
    def auto(self) -> bool:
        s = self.settings.auto_calibrate
        return self.config.auto_calibrate if s is None else s

    @property
    def has_input(self) -> bool:
        """Data waits for a pass."""
        return self.intake.has_input

    @property
    def samples_in(self) -> int:
        return self.intake.samples_in

    @property
    def samples_out(self) -> int:
        return self.fusion_pass.samples_out

    @property
    def unassigned(self) -> int:
        return self.intake.unassigned

    @property
    def unassigned_units(self) -> set[str]:
        return self.intake.unassigned_units

    @property
    def decode_errors(self) -> int:
        return self.intake.decode_errors

    @property
    def nonfinite(self) -> int:
        return self.fusion_pass.nonfinite

    # --- configuration -------------------------------------------------------------------------
    def _apply_config(self, config: ClinicConfig) -> set[str]:
        new = Assignment(config, workers=self.settings.workers, worker=self.settings.worker)
        old = self.assignment
        changed = set(new.beds) if old is None else old.diff(new)
        self.config = config
        self.assignment = new
        self.bed_sessions.follow(new, changed, auto=self.auto)
        rings, streams, clocks = self.bed_sessions.rings, self.bank.streams, self.fusion_pass.clocks
        routes = {
            key: Route(
                slot, self.beds[slot.bed], rings.get(key), streams.get(key), clocks.get(slot.unit)
            )
            for key, slot in new.slots.items()
        }
        self.fusion_pass.routes = routes
        self.intake.reroute(routes, set(config.sensor_map()))
        return changed

    def set_config(self, config: ClinicConfig, *, now_ns: int) -> set[str]:
        """Replace the assignment at run time; returns the bed ids whose setup changed (their
        calibration is dropped: segments go back to the nominal mounts until recalibrated)."""
        if config.site != self.site:
            raise ValueError(f"configuration is for site {config.site!r}, this is {self.site!r}")
        changed = self._apply_config(config)
        for bid in sorted(changed):
            if bid in self.assignment.beds:  # type: ignore[union-attr]
                self.bed_sessions.event(bid, "assignment", now_ns, "sensor assignment changed")
        return changed

    # --- data and timers -----------------------------------------------------------------------
    def handle_bundle(self, payload: bytes, *, now_ns: int) -> None:
        """One ingest bundle (imu, device_quat and device_euler streams of units), host receive
        time `now_ns`; it waits for the next pass. Bad input is counted, never raised."""
        self.intake.bundle(payload, now_ns=now_ns)

    def process(self, now_ns: int) -> int:
        """A pass over everything that waits; returns how many sensors it had."""
        return self.fusion_pass.run(self.intake.take(), now_ns)

    def tick(self, now_ns: int) -> int:
        """A pass, then the timers: stale reorder buffers, pending calibrations,
        auto-calibration; returns how many sensors the pass had."""
        sensors = self.process(now_ns)
        self.fusion_pass.flush_stale(now_ns)
        self.bed_sessions.tick(now_ns)
        return sensors

    # --- beds ----------------------------------------------------------------------------------
    def session_command(self, bed_id: str, action: str, *, now_ns: int) -> None:
        self.bed_sessions.session_command(bed_id, action, now_ns=now_ns)

    def request_calibration(
        self, bed_id: str, req: CalibrateRequest, *, now_ns: int, token: Any = None
    ) -> None:
        """`kinestream calibrate`; the answer goes to the outbox with `token`."""
        self.bed_sessions.request(bed_id, req, now_ns=now_ns, token=token)

    def restore(self, calibration: Calibration, *, last_data_ns: int) -> bool:
        """Re-apply a calibration saved by a previous process of this session (state.py)."""
        return self.bed_sessions.restore(calibration, last_data_ns=last_data_ns)

    # --- output --------------------------------------------------------------------------------
    def drain_batches(self) -> list[Out]:
        """Everything produced since the last call, in order: one `BatchesOut` per pass (no
        object per sensor), calibrations and events."""
        out = self.outbox[:]
        self.outbox.clear()  # the parts hold this list: emptied in place
        return out

    def health(self, now_ns: int, *, queue_dropped: int = 0, failures: int = 0) -> FusionHealth:
        return fusion_health(self, now_ns, queue_dropped=queue_dropped, failures=failures)
