"""The clinic configuration (TOML): site, beds, and which unit/sensor sits on which segment.

Loaded by every service that needs it; invalid files fail at start-up with a message that names
the field, e.g. `beds[0].sensors[1].segment: ...`.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from schemas.errors import ConfigError
from schemas.joints import SEGMENTS
from schemas.keys import ID_PATTERN, SENSOR_MAX, UNIT_PATTERN

Id = Annotated[str, Field(pattern=f"^{ID_PATTERN}$")]
UnitId = Annotated[str, Field(pattern=f"^{UNIT_PATTERN}$")]


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class SensorAssignment(_Frozen):
    unit: UnitId
    sensor: Annotated[int, Field(ge=0, le=SENSOR_MAX)]
    segment: str
    # Sensor orientation in the segment frame, intrinsic X-Y'-Z'' degrees (paper Table 2, R_i).
    mount_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @field_validator("segment")
    @classmethod
    def _known_segment(cls, v: str) -> str:
        if v not in SEGMENTS:
            raise ValueError(f"unknown segment {v!r}; one of {', '.join(SEGMENTS)}")
        return v


class Bed(_Frozen):
    id: Id
    # A pseudonym, never a name: no spaces, so "Jane Doe" is refused.
    patient: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")]
    sensors: list[SensorAssignment] = Field(default_factory=list)
    # Hinge-like joints' relative heading (elbow, knee): the filter's (magnetometer), the joint
    # constraint's (joint) or the constraint's where the filter reports a magnetic
    # disturbance (auto); services/kinematics/heading.py, docs/joints.md.
    heading: Literal["magnetometer", "joint", "auto"] = "magnetometer"

    @model_validator(mode="after")
    def _one_sensor_per_segment(self) -> Bed:
        seen: dict[str, int] = {}
        for i, s in enumerate(self.sensors):
            if s.segment in seen:
                first = seen[s.segment]
                raise ValueError(
                    f"segment {s.segment!r} assigned twice (sensors[{first}] and sensors[{i}])"
                )
            seen[s.segment] = i
        return self


class ClinicConfig(_Frozen):
    site: Id
    auto_calibrate: bool = True
    beds: list[Bed] = Field(default_factory=list)
    # Per-service sections ([ingest], [fusion], ...) are validated by each service's settings.
    ingest: dict[str, Any] = Field(default_factory=dict)
    fusion: dict[str, Any] = Field(default_factory=dict)
    kinematics: dict[str, Any] = Field(default_factory=dict)
    recorder: dict[str, Any] = Field(default_factory=dict)
    archive: dict[str, Any] = Field(default_factory=dict)
    zenoh: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _unique(self) -> ClinicConfig:
        beds: set[str] = set()
        owner: dict[tuple[str, int], tuple[str, str]] = {}  # -> (place, bed id)
        for bi, b in enumerate(self.beds):
            if b.id in beds:
                raise ValueError(f"beds[{bi}].id: bed id {b.id!r} appears twice")
            beds.add(b.id)
            for si, s in enumerate(b.sensors):
                k = (s.unit, s.sensor)
                here = f"beds[{bi}].sensors[{si}]"
                if k in owner:
                    place, first_bed = owner[k]
                    raise ValueError(
                        f"{here}: unit {s.unit} sensor {s.sensor} is already assigned at "
                        f"{place} (bed {first_bed} and bed {b.id})"
                    )
                owner[k] = (here, b.id)
        return self

    def bed(self, bed_id: str) -> Bed:
        for b in self.beds:
            if b.id == bed_id:
                return b
        raise KeyError(bed_id)

    def sensor_map(self) -> dict[tuple[str, int], tuple[Bed, SensorAssignment]]:
        """(unit, sensor) -> (bed, assignment) for every assigned sensor, in file order: the one
        derivation of the sensor map (fusion's assignment, ingest's allowlist, the recorder's
        routes)."""
        return {(s.unit, s.sensor): (b, s) for b in self.beds for s in b.sensors}


def format_validation_error(err: ValidationError, *, source: str) -> str:
    lines = [f"invalid configuration in {source}:"]
    for e in err.errors():
        loc = ""
        for part in e["loc"]:
            loc += f"[{part}]" if isinstance(part, int) else (f".{part}" if loc else str(part))
        lines.append(f"  {loc or '(top level)'}: {e['msg']}")
    return "\n".join(lines)


def parse_clinic_config(data: dict[str, Any], *, source: str = "<config>") -> ClinicConfig:
    try:
        return ClinicConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source=source)) from None


def load_clinic_config(path: str | Path) -> ClinicConfig:
    """Read and validate a clinic TOML file; raises ConfigError naming the file and field."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"configuration file not found: {p}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read configuration file {p}: {err}") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p}: not valid TOML: {err}") from None
    return parse_clinic_config(data, source=str(p))
