"""Formatting catalogue listings (pure): time filters, table / CSV / JSON."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from dataclasses import asdict, fields
from datetime import UTC, datetime

from services.catalogue.db import Stored
from services.catalogue.rows import CatalogueError

COLUMNS = (
    "site",
    "bed",
    "session_id",
    "patient",
    "start",
    "duration_s",
    "protocol",
    "calibration",
    "reps",
    "loss_pct",
    "file_size",
    "sha256",
)


def parse_time_ns(text: str) -> int:
    """`2026-12-01` or `2026-12-01T08:30` (UTC unless an offset is given) -> ns since epoch."""
    try:
        t = datetime.fromisoformat(text)
    except ValueError:
        raise CatalogueError(
            f"invalid time {text!r}: use YYYY-MM-DD or YYYY-MM-DDTHH:MM[:SS][+HH:MM]"
        ) from None
    if t.tzinfo is None:
        t = t.replace(tzinfo=UTC)
    return int(t.timestamp() * 1_000_000) * 1000


def iso(t_ns: int) -> str:
    return datetime.fromtimestamp(t_ns / 1e9, tz=UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def _calibration(s: Stored) -> str:
    r = s.row
    if r.calibration_method is None:
        return "none"
    if not r.calibration_ok:
        return f"{r.calibration_method} refused"
    c = r.calibration_correction_deg
    return f"{r.calibration_method} {c:.1f}°" if c is not None else r.calibration_method


def record(s: Stored) -> dict:
    """One session as a flat record (the table and CSV columns)."""
    r = s.row
    return {
        "site": r.site,
        "bed": r.bed,
        "session_id": r.session_id,
        "patient": r.patient,
        "start": iso(r.start_ns),
        "duration_s": round(r.duration_s, 1),
        "protocol": r.protocol,
        "calibration": _calibration(s),
        "reps": sum(m.repetitions for m in r.motions),
        "loss_pct": round(100 * r.loss_ratio, 3) if r.loss_ratio is not None else "",
        "file_size": r.file_size,
        "sha256": r.sha256,
    }


def full_record(s: Stored) -> dict:
    """Everything the catalogue holds of a session (JSON output)."""
    r = s.row
    out = {f.name: getattr(r, f.name) for f in fields(r) if f.name != "motions"}
    out["start"] = iso(r.start_ns)
    out["archive_path"] = s.archive_path
    out["archived"] = iso(s.archived_ns)
    out["motions"] = [asdict(m) for m in r.motions]
    return out


def render(stored: Sequence[Stored], fmt: str) -> str:
    if fmt == "json":
        return json.dumps([full_record(s) for s in stored], indent=1) + "\n"
    recs = [record(s) for s in stored]
    if fmt == "csv":
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
        w.writeheader()
        w.writerows(recs)
        return buf.getvalue()
    cols = [c for c in COLUMNS if c != "sha256"] + ["sha256"]
    cells = [[str(r[c]) if c != "sha256" else r[c][:12] for c in cols] for r in recs]
    widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(cols)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True)).rstrip()]
    lines += [
        "  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)).rstrip() for row in cells
    ]
    return "\n".join(lines) + "\n"
