"""The archive sender's clinic-file section [archive]: layered under flags and environment like
every service's section (runtime.settings), and what `kinestream run` reads to start it."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from runtime.settings import load_settings
from schemas.config import load_clinic_config
from schemas.errors import ConfigError
from services.archive.settings import ArchiveSettings
from services.supervisor.app import archive_enabled

CLINIC = """
site = "clinic-a"

[archive]
enabled = true
data_dir = "/srv/kinestream/data"
scan_every_s = 2.5
settle_s = 20
offer_every_s = 60
retention_days = 30
max_chunk_bytes = 1048576
"""


def _clinic(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "clinic.toml"
    p.write_text(text)
    return p


def test_archive_section_of_the_clinic_file(tmp_path, monkeypatch) -> None:
    for k in ("ENABLED", "DATA_DIR", "SCAN_EVERY_S", "SETTLE_S", "OFFER_EVERY_S", "SITE"):
        monkeypatch.delenv(f"KINESTREAM_ARCHIVE_{k}", raising=False)
    p = _clinic(tmp_path, CLINIC)
    assert load_clinic_config(p).archive["retention_days"] == 30
    s = load_settings(ArchiveSettings, config=p)
    assert s.site == "clinic-a" and s.enabled is True
    assert s.data_dir == Path("/srv/kinestream/data")
    assert (s.scan_every_s, s.settle_s, s.offer_every_s) == (2.5, 20.0, 60.0)
    assert (s.retention_days, s.max_chunk_bytes) == (30.0, 1 << 20)
    # the environment over the file, a flag over both
    monkeypatch.setenv("KINESTREAM_ARCHIVE_SCAN_EVERY_S", "1.5")
    monkeypatch.setenv("KINESTREAM_ARCHIVE_SETTLE_S", "7")
    s = load_settings(ArchiveSettings, config=p, settle_s=3.0)
    assert (s.scan_every_s, s.settle_s, s.offer_every_s) == (1.5, 3.0, 60.0)


def test_archive_section_values_are_checked(tmp_path) -> None:
    p = _clinic(tmp_path, 'site = "clinic-a"\n[archive]\nretention_day = 30\n')
    with pytest.raises(ConfigError, match="retention_day"):
        load_settings(ArchiveSettings, config=p)
    p = _clinic(tmp_path, 'site = "clinic-a"\n[archive]\nretention_days = -1\n')
    with pytest.raises(ConfigError, match="retention_days"):
        load_settings(ArchiveSettings, config=p)
    # a misspelt section is still refused by the clinic file itself
    p = _clinic(tmp_path, 'site = "clinic-a"\n[archiv]\nenabled = true\n')
    with pytest.raises(ConfigError, match="archiv"):
        load_clinic_config(p)


def test_kinestream_run_starts_the_sender_from_the_clinic_file(tmp_path, monkeypatch) -> None:
    monkeypatch.delenv("KINESTREAM_ARCHIVE_ENABLED", raising=False)
    on = str(_clinic(tmp_path, CLINIC))
    assert archive_enabled(argparse.Namespace(archive=None, config=on)) is True
    assert archive_enabled(argparse.Namespace(archive=False, config=on)) is False  # --no-archive
    monkeypatch.setenv("KINESTREAM_ARCHIVE_ENABLED", "0")
    assert archive_enabled(argparse.Namespace(archive=None, config=on)) is False
    monkeypatch.delenv("KINESTREAM_ARCHIVE_ENABLED")
    off = tmp_path / "off"
    off.mkdir()
    plain = str(_clinic(off, 'site = "clinic-a"\n'))
    assert archive_enabled(argparse.Namespace(archive=None, config=plain)) is False
    assert archive_enabled(argparse.Namespace(archive=True, config=plain)) is True
