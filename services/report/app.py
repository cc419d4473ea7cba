"""`kinestream report FILE.mcap [--out DIR]`: the session's PNG and self-contained HTML report."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from recording.format import META_ASSIGNMENT, META_REPROCESSED, META_SESSION_END
from recording.reader import RecordedSession, open_recording
from schemas.messages import Analytics, IngestHealth, latest_analytics
from services.report.core import ReportData, render_report, sensor_counters


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recordings", nargs="+", metavar="FILE.mcap", help="recorded bed session(s)")
    p.add_argument("--out", help="output directory (default: next to each recording)")


def _bed_units(session: RecordedSession) -> set[str] | None:
    raw = session.metadata.get(META_ASSIGNMENT, {}).get("sensors", "")
    try:
        sensors = json.loads(raw) if raw else None
    except ValueError:
        return None
    if not isinstance(sensors, list):
        return None
    units = {str(s["unit"]) for s in sensors if isinstance(s, dict) and "unit" in s}
    return units or None


_LOSS_WHAT = {
    "host_dropped_datagrams": "datagrams the clinic computer dropped unread (overloaded)",
    "queue_dropped": "messages a service could not keep up with",
    "not_written": "messages that could not be written to the file",
}


def loss_notes(raw: str) -> list[str]:
    """The recorder's session-end loss figures (metadata `loss`) as sentences for the report;
    sensors' own gaps (`lost_records/...`) are in the quality table already."""
    try:
        loss = json.loads(raw) if raw else {}
    except ValueError:
        return []
    if not isinstance(loss, dict):
        return []
    by_what: dict[str, int] = {}
    for name, n in loss.items():
        what = str(name).split("/", 1)[0]
        if what in _LOSS_WHAT and isinstance(n, int) and n > 0:
            by_what[what] = by_what.get(what, 0) + n
    if not by_what:
        return []
    detail = "; ".join(f"{n} {_LOSS_WHAT[w]}" for w, n in sorted(by_what.items()))
    return [f"Data is missing from this session: {detail}. Angles around those moments have gaps."]


def reprocessed_notes(meta: dict[str, str] | None) -> list[str]:
    """A reprocessed recording (`kinestream reprocess`) says so, with its calibration quality
    per joint (services/kinematics/quality.py)."""
    if not meta:
        return []
    try:
        quality = json.loads(meta.get("calibration_quality") or "{}")
        method = json.loads(meta.get("method") or "{}")
    except ValueError:
        quality, method = {}, {}
    src = meta.get("source", "?")
    out = [
        f"Reprocessed offline from {src} (SHA-256 {meta.get('source_sha256', '?')[:12]}): "
        f"{method.get('orientation', 'offline VQF')}, calibration over the whole session."
    ]
    for joint, q in sorted(quality.items() if isinstance(quality, dict) else []):
        if not isinstance(q, dict):
            continue
        func = q.get("functional_deg")
        axes = "not checked" if func is None else f"{func:.2f}°"
        line = (
            f"Calibration quality, {joint}: {q.get('grade', '?')}, "
            f"±{q.get('uncertainty_deg', 0):.2f}° (stillness "
            f"{q.get('stillness_deg', 0):.2f}°, gravity residual "
            f"{q.get('gravity_deg', 0):.2f}°, long axes {axes})."
        )
        notes = [str(n) for n in q.get("notes", [])]
        out.append(line + (" " + "; ".join(notes) + "." if notes else ""))
    return out


def load_report_data(path: str | Path) -> ReportData:
    """Everything a report shows, read from one recording through `recording`."""
    session = open_recording(path)
    t_ns, angles = session.joint_angles()
    info = session.session_info()
    summary = session.summary()
    if summary is not None and summary.analytics:
        analytics = latest_analytics(summary.analytics)
    else:
        analytics = latest_analytics(session.messages(Analytics, leaf="analytics"))
    cals = session.calibrations()
    if summary is not None and summary.calibration is not None:
        cals = [*cals, summary.calibration]
    ok = [c for c in cals if c.ok]
    cal = ok[-1] if ok else (cals[-1] if cals else None)
    refused = sum(1 for c in cals if not c.ok and (cal is None or c.t_ns < cal.t_ns))
    health: dict[str, IngestHealth] = {}
    for h in session.messages(IngestHealth, leaf="ingest"):
        health[h.instance] = h  # the last report of each ingest process
    rejected: dict[str, int] = {}
    counters = []
    for h in health.values():
        for k, v in h.rejected.items():
            rejected[k] = rejected.get(k, 0) + v
        counters += [s.model_dump() for s in h.sensors]
    notes = []
    if session.torn:
        notes.append(
            f"The recording ends abruptly ({session.error or 'torn file'}); shown up to "
            "the last complete data."
        )
    notes += loss_notes(session.metadata.get(META_SESSION_END, {}).get("loss", ""))
    notes += reprocessed_notes(session.metadata.get(META_REPROCESSED))
    start = info.get("start_ns")
    return ReportData(
        t_ns=t_ns,
        angles=angles,
        site=info.get("site", summary.site if summary else ""),
        bed=info.get("bed", summary.bed if summary else ""),
        patient=info.get("patient", summary.patient if summary else ""),
        session_id=info.get("session_id", summary.session_id if summary else Path(path).stem),
        start_ns=int(start) if start else (summary.t_start_ns if summary else None),
        analytics=analytics,
        calibration=cal,
        calibrations_refused=refused,
        loss=dict(summary.loss) if summary else {},
        received=dict(summary.samples) if summary else {},
        rejected=rejected,
        sensors=sensor_counters(counters, units=_bed_units(session)),
        notes=notes,
    )


def write_report(data: ReportData, *, out_dir: str | Path, stem: str) -> tuple[Path, Path]:
    """Write `<stem>.report.png` and `<stem>.report.html` into `out_dir`; returns both paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    png, html = render_report(data)
    png_path = out / f"{stem}.report.png"
    png_path.write_bytes(png)
    html_path = out / f"{stem}.report.html"
    html_path.write_text(html, encoding="utf-8")
    return png_path, html_path


def run(args: argparse.Namespace) -> int:
    for rec in args.recordings:
        p = Path(rec)
        data = load_report_data(p)
        png, html = write_report(
            data, out_dir=Path(args.out) if args.out else p.parent, stem=p.stem
        )
        print(f"report: {p} -> {png}, {html}")
    return 0
