"""Sensor assignment: the clinic configuration as per-(unit, sensor) lookups for one worker.

Beds are shared among `workers` fusion processes by a stable hash of the bed id (CRC-32, the
same in every process and run), so all sensors of a bed land in one worker. Samples of a
(unit, sensor) that no bed of this worker claims are counted and dropped by the caller.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from runtime.settings import worker_of
from schemas.config import Bed, ClinicConfig, SensorAssignment
from schemas.quat import from_rotation


def mount_quat(mount_deg: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """R_AS from the configuration's `mount_deg` (intrinsic X-Y'-Z'', degrees) -> (4,) wxyz."""
    return from_rotation(Rotation.from_euler("XYZ", np.asarray(mount_deg), degrees=True))


@dataclass(frozen=True)
class Slot:
    """Where one (unit, sensor) sits: its bed, patient, segment and nominal mount R_i."""

    unit: str
    sensor: int
    bed: str
    patient: str
    segment: str
    mount_deg: tuple[float, float, float]
    mount: np.ndarray  # (4,) w x y z, R_AS nominal (sensor -> segment)


def reference_segment(bed: Bed) -> str | None:
    """The bed's reference sensor's segment: the first forearm (paper eq. 10), else the first
    sensor's."""
    for s in bed.sensors:
        if s.segment.endswith("forearm"):
            return s.segment
    return bed.sensors[0].segment if bed.sensors else None


class Assignment:
    """Lookups of one worker's share of a clinic configuration."""

    def __init__(self, config: ClinicConfig, *, workers: int = 1, worker: int = 0) -> None:
        self.config = config
        self.workers = workers
        self.worker = worker
        self.beds: dict[str, Bed] = {
            b.id: b for b in config.beds if worker_of(b.id, workers) == worker
        }
        self.slots: dict[tuple[str, int], Slot] = {
            key: _slot(b, s) for key, (b, s) in config.sensor_map().items() if b.id in self.beds
        }

    def lookup(self, unit: str, sensor: int) -> Slot | None:
        return self.slots.get((unit, sensor))

    def units(self) -> set[str]:
        """Units with at least one sensor on this worker's beds (the ones to subscribe to)."""
        return {u for u, _ in self.slots}

    def bed_slots(self, bed_id: str) -> list[Slot]:
        """The bed's sensors in configuration order."""
        bed = self.beds[bed_id]
        return [self.slots[(s.unit, s.sensor)] for s in bed.sensors]

    def diff(self, other: Assignment) -> set[str]:
        """Bed ids whose sensors, patient or mounts differ between self and other."""
        every = set(self.beds) | set(other.beds)
        return {b for b in every if self.beds.get(b) != other.beds.get(b)}


def _slot(bed: Bed, s: SensorAssignment) -> Slot:
    return Slot(
        unit=s.unit,
        sensor=s.sensor,
        bed=bed.id,
        patient=bed.patient,
        segment=s.segment,
        mount_deg=tuple(s.mount_deg),
        mount=mount_quat(s.mount_deg),
    )
