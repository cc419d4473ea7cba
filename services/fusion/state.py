"""What outlives a fusion process: calibrations and the run-time assignment (edge: file I/O).

A crashed and restarted fusion must not leave a patient uncalibrated until they hold still
again: every second the edge writes each calibrated bed's calibration and the host time of its
latest data to `<state_dir>/<site>/<bed>.json`. At start-up a saved calibration is restored
only if that bed's data paused for less than `session_idle_s` (the same session goes on; a
longer pause is a new session, where the sensors may have been re-strapped).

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
    state_dir: Path, *, site: str, bed: str, calibration: Calibration | bytes, last_data_ns: int
) -> None:
    """`calibration`: the message, or its `to_bytes()` (a caller saving every second keeps
    those: serialising is most of the cost)."""
    cal = calibration if isinstance(calibration, bytes) else calibration.to_bytes()
    text = f'{{"last_data_ns": {int(last_data_ns)}, "calibration": {cal.decode()}}}'
    _write(_path(state_dir, site, bed), text)


def load(
    state_dir: Path, *, site: str, bed: str, now_ns: int, max_pause_s: float
) -> tuple[Calibration, int] | None:
    """The saved calibration and its last data time if the session is still going, else None."""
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
        self._cal_bytes: dict[str, tuple[Calibration, bytes]] = {}  # bed -> (calibration, JSON)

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
        for bed in list(engine.beds):
            saved = load(
                self.dir, site=self.site, bed=bed, now_ns=now_ns,
                max_pause_s=self.settings.session_idle_s,
            )  # fmt: skip
            if saved is not None and engine.restore(saved[0], last_data_ns=saved[1]):
                log.info("bed %s: calibration restored from %s", bed, self.dir)

    def save(self, engine: FusionEngine) -> None:
        """Every calibrated bed's calibration and the time of its latest data."""
        if self.dir is None:
            return
        for bed_id, bed in engine.beds.items():
            cal = bed.calibration
            if cal is not None and cal.ok and bed.last_data_ns:
                text = self._cal_bytes.get(bed_id)
                if text is None or text[0] is not cal:  # serialised once per calibration
                    text = self._cal_bytes[bed_id] = (cal, cal.to_bytes())
                try:
                    save(
                        self.dir, site=self.site, bed=bed_id, calibration=text[1],
                        last_data_ns=bed.last_data_ns,
                    )  # fmt: skip
                except OSError as err:
                    log.warning("cannot save calibration state in %s: %s", self.dir, err)
