"""What outlives a fusion process: calibrations and the run-time assignment (edge: file I/O).

A crashed and restarted fusion must not leave a patient uncalibrated until they hold still
again: each calibration a bed takes is written to `<state_dir>/<site>/<bed>.json` (with the
host time of the bed's latest data then), and every second one file per worker,
`<state_dir>/<site>/last-data.<instance>.json`, has the newest data time of each of its
calibrated beds (one file a second, not one per bed: a clinic's hundreds of small atomic writes
held the fusion loop). At start-up a saved calibration is restored only if that bed's data
paused for less than `session_idle_s` (the same session goes on; a longer pause is a new
session, where the sensors may have been re-strapped); its newest data time is the latest of
its own file's and of every worker's `last-data` file (a bed may have moved between workers).

Nor must a restart undo `kinestream assign --set`: an accepted assignment is written to
`<state_dir>/<site>/assignment.<instance>.json` (bed ids have no dots, so names never clash)
with the SHA-256 of the clinic file it replaced. At start-up it wins over the clinic file only
while that file is unchanged; an edited clinic file is newer news and wins.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING

from schemas.config import ClinicConfig, load_clinic_config, parse_clinic_config
from schemas.errors import KinestreamError, MessageDecodeError
from schemas.messages import Calibration, from_bytes

if TYPE_CHECKING:
    from services.fusion.engine import FusionEngine
    from services.fusion.settings import FusionSettings

log = logging.getLogger("kinestream.fusion")


def _path(state_dir: Path, site: str, bed: str) -> Path:
    return Path(state_dir) / site / f"{bed}.json"


def _write(p: Path, text: str) -> None:
    """Atomically (temp file + rename), so a kill -9 never leaves half a file."""
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, p)


def save(
    state_dir: Path, *, site: str, bed: str, calibration: Calibration, last_data_ns: int
) -> None:
    cal = calibration.to_bytes().decode()
    text = f'{{"last_data_ns": {int(last_data_ns)}, "calibration": {cal}}}'
    _write(_path(state_dir, site, bed), text)


def _last_data_path(state_dir: Path, site: str, instance: str) -> Path:
    return Path(state_dir) / site / f"last-data.{instance}.json"


def save_last_data(
    state_dir: Path, *, site: str, instance: str, last_data_ns: dict[str, int]
) -> None:
    """`last_data_ns`: bed -> the host time of its latest data, ns (one worker's beds)."""
    body = {"last_data_ns": {bed: int(ns) for bed, ns in last_data_ns.items()}}
    _write(_last_data_path(state_dir, site, instance), json.dumps(body))


def load_last_data(state_dir: Path, *, site: str) -> dict[str, int]:
    """bed -> its newest data time over every worker's `last-data` file (unreadable: skipped)."""
    out: dict[str, int] = {}
    for p in sorted((Path(state_dir) / site).glob("last-data.*.json")):
        try:
            beds = json.loads(p.read_text(encoding="utf-8"))["last_data_ns"]
            for bed, ns in beds.items():
                out[bed] = max(out.get(bed, 0), int(ns))
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
            log.warning("ignoring unreadable data times %s: %s", p, err)
    return out


def load(
    state_dir: Path,
    *,
    site: str,
    bed: str,
    now_ns: int,
    max_pause_s: float,
    last_data: dict[str, int] | None = None,
) -> tuple[Calibration, int] | None:
    """The saved calibration and its last data time if the session is still going, else None.
    `last_data`: `load_last_data` (read once for every bed); its time wins if newer."""
    p = _path(state_dir, site, bed)
    try:
        body = json.loads(p.read_text(encoding="utf-8"))
        cal = from_bytes(Calibration, json.dumps(body["calibration"]).encode())
        last = int(body["last_data_ns"])
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError, MessageDecodeError) as err:
        log.warning("ignoring unreadable calibration state %s: %s", p, err)
        return None
    last = max(last, (last_data or {}).get(bed, 0))
    if not cal.ok or now_ns - last > max_pause_s * 1e9:
        return None
    return cal, last


# --- the run-time assignment -----------------------------------------------------------------
def file_digest(path: Path | None) -> str | None:
    """SHA-256 of a clinic file's bytes (None: no file, or unreadable)."""
    if path is None:
        return None
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


def _assignment_path(state_dir: Path, site: str, instance: str) -> Path:
    return Path(state_dir) / site / f"assignment.{instance}.json"


def save_assignment(
    state_dir: Path, *, site: str, instance: str, config: ClinicConfig, base: str | None
) -> None:
    """`config` replaced the clinic file whose digest is `base` (None: started without one)."""
    body = {"base": base, "config": json.loads(config.model_dump_json())}
    _write(_assignment_path(state_dir, site, instance), json.dumps(body))


def load_assignment(
    state_dir: Path, *, site: str, instance: str, base: str | None
) -> ClinicConfig | None:
    """The saved run-time assignment if it replaced this very clinic file, else None."""
    p = _assignment_path(state_dir, site, instance)
    try:
        body = json.loads(p.read_text(encoding="utf-8"))
        config = parse_clinic_config(body["config"], source=str(p))
        saved_base = body["base"]
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError, KinestreamError) as err:
        log.warning("ignoring unreadable assignment state %s: %s", p, err)
        return None
    if saved_base != base:
        log.info("the clinic file changed after `kinestream assign --set`: the file applies")
        return None
    if config.site != site:
        return None
    return config


def initial_config(settings: FusionSettings, *, digest: str | None = None) -> ClinicConfig:
    """The clinic file, or an empty assignment (set later with `kinestream assign --set`);
    a run-time assignment saved in `state_dir` replaces either while the file is unchanged
    (`digest`: `file_digest` of the clinic file, computed once by the caller)."""
    if settings.state_dir is not None:
        base = digest if digest is not None else file_digest(settings.config)
        saved = load_assignment(
            settings.state_dir, site=settings.site, instance=settings.instance, base=base
        )
        if saved is not None:
            log.info("assignment restored from %s (set at run time)", settings.state_dir)
            return saved
    if settings.config is not None:
        return load_clinic_config(settings.config)
    return ClinicConfig(site=settings.site)


class Store:
    """One worker's state directory (`settings.state_dir`; None: nothing is kept): what its
    engine restores at start and saves while it runs. Write errors are logged, never raised."""

    def __init__(self, settings: FusionSettings) -> None:
        self.dir, self.site, self.settings = settings.state_dir, settings.site, settings
        self.digest = file_digest(settings.config)  # before anything reads the file
        self._saved: dict[str, Calibration] = {}  # bed -> the calibration in its file

    def config(self) -> ClinicConfig:
        return initial_config(self.settings, digest=self.digest)

    def save_assignment(self, config: ClinicConfig) -> None:
        if self.dir is None:
            return
        try:
            save_assignment(
                self.dir, site=self.site, instance=self.settings.instance, config=config,
                base=self.digest,
            )  # fmt: skip
        except OSError as err:
            log.warning(
                "cannot save the assignment in %s (a restart reverts it): %s", self.dir, err
            )

    def restore(self, engine: FusionEngine, *, now_ns: int) -> None:
        """Saved calibrations of the engine's beds whose session goes on."""
        if self.dir is None:
            return
        last_data = load_last_data(self.dir, site=self.site)
        for bed in list(engine.beds):
            saved = load(
                self.dir, site=self.site, bed=bed, now_ns=now_ns,
                max_pause_s=self.settings.session_idle_s, last_data=last_data,
            )  # fmt: skip
            if saved is not None and engine.restore(saved[0], last_data_ns=saved[1]):
                self._saved[bed] = saved[0]  # the file has it already
                log.info("bed %s: calibration restored from %s", bed, self.dir)

    def save(self, engine: FusionEngine) -> None:
        """A calibration new since the last call to its bed's file; every calibrated bed's
        latest data time to this worker's `last-data` file."""
        if self.dir is None:
            return
        last: dict[str, int] = {}
        for bed_id, bed in engine.beds.items():
            cal = bed.calibration
            if cal is None or not cal.ok or not bed.last_data_ns:
                continue
            if self._saved.get(bed_id) is not cal:
                try:
                    save(
                        self.dir, site=self.site, bed=bed_id, calibration=cal,
                        last_data_ns=bed.last_data_ns,
                    )  # fmt: skip
                except OSError as err:  # tried again on the next call
                    log.warning("cannot save calibration state in %s: %s", self.dir, err)
                    continue
                self._saved[bed_id] = cal
            last[bed_id] = bed.last_data_ns
        if last:
            try:
                save_last_data(
                    self.dir, site=self.site, instance=self.settings.instance, last_data_ns=last
                )
            except OSError as err:
                log.warning("cannot save data times in %s: %s", self.dir, err)
