"""Read the catalogue row of one recording: one linear scan of the file (`recording`)."""

from __future__ import annotations

import hashlib
from pathlib import Path

from recording.format import JSON_ENCODING, json_schema_name
from recording.reader import ScanResult, is_complete, scan
from schemas.errors import MessageDecodeError
from schemas.messages import Analytics, Calibration, SessionSummary, from_bytes
from services.catalogue.rows import CatalogueError, SessionRow, session_row

_WANTED = {json_schema_name(m): m for m in (Analytics, Calibration, SessionSummary)}


def sha256_file(path: str | Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _indexed(p: Path) -> tuple[dict, list, list, list] | None:
    """Metadata and the wanted messages of a whole file through its summary and indexes: only
    the chunks holding those channels are read (a summary sits in the last one). None if the
    file has no usable summary (then the linear scan reads it)."""
    from mcap.exceptions import McapError
    from mcap.reader import SeekingReader

    try:
        with open(p, "rb") as f:
            reader = SeekingReader(f)
            summary = reader.get_summary()
            if summary is None:
                return None
            by_schema = {sid: sc.name for sid, sc in summary.schemas.items()}
            topics: dict[type, list[str]] = {m: [] for m in _WANTED.values()}
            for ch in summary.channels.values():
                model = _WANTED.get(by_schema.get(ch.schema_id, ""))
                if model is not None and ch.message_encoding == JSON_ENCODING:
                    topics[model].append(ch.topic)
            meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            found: dict[type, list] = {m: [] for m in _WANTED.values()}

            def read(model: type) -> None:
                if topics[model]:
                    for _, _, msg in reader.iter_messages(topics=topics[model]):
                        try:
                            found[model].append(from_bytes(model, msg.data))
                        except MessageDecodeError:
                            continue

            read(SessionSummary)
            read(Calibration)
            if not any(s.analytics for s in found[SessionSummary]):
                read(Analytics)  # no summary analytics: the live ones (more chunks to read)
    except (McapError, OSError, ValueError, KeyError, EOFError) as err:
        raise CatalogueError(f"{p}: cannot read its index: {err}") from None
    return meta, found[SessionSummary], found[Analytics], found[Calibration]


def _linear(p: Path) -> tuple[dict, list, list, list]:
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
    return res.metadata, found[SessionSummary], found[Analytics], found[Calibration]


def read_row(path: str | Path, *, sha256: str | None = None) -> SessionRow:
    """The catalogue row of a whole recording. Raises CatalogueError if it is torn or is no
    kinestream session."""
    p = Path(path)
    if not is_complete(p):
        raise CatalogueError(f"{p} is torn (no footer): recover it first")
    got = _indexed(p)
    metadata, summaries, analytics, calibrations = got if got is not None else _linear(p)
    info = metadata.get("kinestream.session", {})
    mine = [s for s in summaries if s.session_id == info.get("session_id")]
    return session_row(
        metadata=metadata,
        summary=(mine or summaries or [None])[-1],
        analytics=analytics,
        calibrations=calibrations,
        sha256=sha256 if sha256 is not None else sha256_file(p),
        file_size=p.stat().st_size,
    )


__all__ = ["CatalogueError", "read_row", "sha256_file"]
