"""Viewer settings: flags > KINESTREAM_VIEWER_* environment > defaults (no clinic-file table)."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

from pydantic_settings import SettingsConfigDict

from runtime.settings import EnvList, ServiceSettings


class ViewerSettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="KINESTREAM_VIEWER_", extra="forbid", frozen=True)
    # The clinic file has no [viewer] table (ClinicConfig forbids unknown ones); site and beds
    # still come from it.
    section: ClassVar[str] = ""

    bed: str | None = None  # show only this bed
    # Several sites in one view (the cloud across its clinics): these, or every site heard;
    # beds are shown as <site>/<bed>. Empty and False: `site` only.
    sites: EnvList = []
    all_sites: bool = False
    save: Path | None = None  # record to this .rrd file
    web: bool = False  # serve rerun's web viewer
    web_port: int = 9090
    grpc_port: int = 9876
    bind: str = "127.0.0.1"  # where the web viewer and the gRPC server listen (loopback)
    spawn: bool | None = None  # native viewer: None = where a display exists
    duration_s: float | None = None  # stop after this many seconds of running
