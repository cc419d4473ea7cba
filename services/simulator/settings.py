"""Simulator settings: flags > environment (KINESTREAM_SIMULATE_*) > defaults.

The environment matters when the simulator runs as a container next to ingest, e.g.
`KINESTREAM_SIMULATE_HOST=ingest KINESTREAM_SIMULATE_UNITS=4 kinestream simulate`.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from runtime.settings import ServiceSettings

Probability = Annotated[float, Field(ge=0.0, le=1.0)]


class SimulatorSettings(ServiceSettings):
    model_config = SettingsConfigDict(
        env_prefix="KINESTREAM_SIMULATE_", extra="forbid", frozen=True
    )

    host: str | None = None  # None: 127.0.0.1, or 255.255.255.255 with broadcast
    port: Annotated[int, Field(ge=1, le=65535)] = 7700
    broadcast: bool = False
    units: Annotated[int, Field(ge=1, le=100)] = 2
    unit_prefix: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,30}$")] = "imocap-sim"
    arms: Literal["alternate", "right", "left"] = "alternate"
    # The joint each unit's two sensors span (elbow: the Table 4 protocol; the others their
    # functional movements, services/simulator/protocol_joints.py).
    joint: Literal["elbow", "knee", "wrist", "shoulder"] = "elbow"
    kind: Literal["R", "Q", "E"] = "R"
    rate: Literal[30, 60, 120] = 60
    speed: str = "realtime"  # realtime, max or a positive factor of real time
    duration: Annotated[float, Field(gt=0)] | None = None  # s; None: the whole protocol
    seed: int = 0
    misalign_deg: Annotated[float, Field(ge=0)] = 3.0
    gyro_bias_dps: Annotated[float, Field(ge=0)] = 0.5
    noise: Annotated[float, Field(ge=0)] = 1.0
    mag_disturbance: bool = False
    static_s: Annotated[float, Field(ge=0)] = 5.0
    status_every: Annotated[float, Field(ge=0)] = 1.0  # s between S records; 0: none
    loss: Probability = 0.0
    dup: Probability = 0.0
    reorder: Probability = 0.0

    @field_validator("speed")
    @classmethod
    def _speed(cls, v: str) -> str:
        if v in ("realtime", "max"):
            return v
        try:
            ok = float(v) > 0
        except ValueError:
            ok = False
        if not ok:
            raise ValueError("realtime, max or a positive factor")
        return v

    def speed_factor(self) -> float | None:
        """Multiple of real time; None = as fast as the pacing allows."""
        if self.speed == "realtime":
            return 1.0
        return None if self.speed == "max" else float(self.speed)
