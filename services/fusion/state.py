"""Calibrations that outlive a fusion process (edge: file I/O, no Zenoh).

A crashed and restarted fusion must not leave a patient uncalibrated until they hold still
again: every second the edge writes each calibrated bed's calibration and the host time of its
latest data to `<state_dir>/<site>/<bed>.json`. At start-up a saved calibration is restored
only if that bed's data paused for less than `session_idle_s` (the same session goes on; a
longer pause is a new session, where the sensors may have been re-strapped).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

from schemas.errors import MessageDecodeError
from schemas.messages import Calibration, from_bytes

log = logging.getLogger("kinestream.fusion")


def _path(state_dir: Path, site: str, bed: str) -> Path:
    return Path(state_dir) / site / f"{bed}.json"


def save(
    state_dir: Path, *, site: str, bed: str, calibration: Calibration, last_data_ns: int
) -> None:
    """Write atomically (temp file + rename), so a kill -9 never leaves half a file."""
    p = _path(state_dir, site, bed)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(".tmp")
    body = {"last_data_ns": int(last_data_ns), "calibration": json.loads(calibration.to_bytes())}
    tmp.write_text(json.dumps(body), encoding="utf-8")
    os.replace(tmp, p)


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
