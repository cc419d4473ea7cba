"""Read the catalogue row of one recording: one linear scan of the file (`schemas.recording`)."""

from __future__ import annotations

import hashlib
from pathlib import Path

from schemas.errors import MessageDecodeError
from schemas.messages import Analytics, Calibration, SessionSummary, from_bytes
from schemas.recording import JSON_ENCODING, ScanResult, json_schema_name, scan
from services.catalogue.rows import CatalogueError, SessionRow, session_row

_WANTED = {json_schema_name(m): m for m in (Analytics, Calibration, SessionSummary)}


def sha256_file(path: str | Path, *, block: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def read_row(path: str | Path, *, sha256: str | None = None) -> SessionRow:
    """The catalogue row of a whole recording. Raises CatalogueError if it is torn or is no
    kinestream session."""
    p = Path(path)
    res = ScanResult()
    found: dict[type, list] = {m: [] for m in _WANTED.values()}
    for schema, ch, msg in scan(p, result=res):
        if ch.message_encoding != JSON_ENCODING or schema is None:
            continue
        model = _WANTED.get(schema.name)
        if model is None:
            continue
        try:
            found[model].append(from_bytes(model, msg.data))
        except MessageDecodeError:
            continue  # recorded with a schema it no longer matches: not catalogued
    if res.torn:
        raise CatalogueError(f"{p} is torn ({res.error or 'no footer'}): recover it first")
    summaries = found[SessionSummary]
    info = res.metadata.get("kinestream.session", {})
    mine = [s for s in summaries if s.session_id == info.get("session_id")]
    return session_row(
        metadata=res.metadata,
        summary=(mine or summaries or [None])[-1],
        analytics=found[Analytics],
        calibrations=found[Calibration],
        sha256=sha256 if sha256 is not None else sha256_file(p),
        file_size=p.stat().st_size,
    )


__all__ = ["CatalogueError", "read_row", "sha256_file"]
