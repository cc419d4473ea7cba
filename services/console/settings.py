"""Console settings: flags > KINESTREAM_CONSOLE_* environment > defaults (no clinic-file table)."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

from pydantic import Field, model_validator
from pydantic_settings import SettingsConfigDict

from runtime.settings import SINK_NICE, Nice, ServiceSettings
from schemas.errors import KinestreamError


class ConsoleError(KinestreamError):
    """The console cannot start (a port in use, an unreadable certificate, ...)."""


class ConsoleSettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="KINESTREAM_CONSOLE_", extra="forbid", frozen=True)
    # The clinic file has no [console] table (ClinicConfig forbids unknown ones); site and beds
    # still come from it.
    section: ClassVar[str] = ""

    # The pages are drawn at rate_hz from the newest data: it yields the CPU to the live path
    # (runtime.service.yield_cpu).
    cpu_nice: Nice = SINK_NICE
    port: int = Field(8080, ge=0, le=65535)
    bind: str = "127.0.0.1"  # loopback unless the clinic puts it on its network (then HTTPS)
    data_dir: Path = Path("data")  # the recorder's directory: <data>/<site>/<bed>/<session>.mcap
    users: Path | None = None  # user store (JSON); default <data_dir>/console-users.json
    cert: Path | None = None  # HTTPS certificate (PEM) ...
    key: Path | None = None  # ... and its private key
    rate_hz: float = Field(15.0, ge=1.0, le=30.0)  # websocket frames per second
    stale_s: float = Field(0.5, gt=0.0)  # no data for this long: the bed turns red
    session_idle_s: float = Field(30 * 60.0, gt=0.0)  # a login expires after this idle time
    session_max_s: float = Field(12 * 3600.0, gt=0.0)  # ... and after this long at the most
    health_interval_s: float = Field(1.0, gt=0.0)  # its health report, like every service's
    # The live data is subscribed while a page watches, and this long after the last one left
    # (a reload, a page opened again): a console nobody looks at costs the pipeline nothing.
    live_linger_s: float = Field(10.0, ge=0.0)

    @model_validator(mode="after")
    def _cert_and_key(self) -> ConsoleSettings:
        if (self.cert is None) != (self.key is None):
            raise ValueError("HTTPS needs both cert and key")
        return self

    @property
    def users_file(self) -> Path:
        return self.users if self.users is not None else self.data_dir / "console-users.json"

    @property
    def cache_dir(self) -> Path:
        """Where reports and exports made for the sessions page go (not beside the recordings:
        the recorder owns that directory)."""
        return self.data_dir / ".console"
