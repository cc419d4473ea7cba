"""`kinestream report FILE.mcap [--out DIR]`: the session's PNG and self-contained HTML report."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from schemas.messages import Analytics, IngestHealth
from schemas.recording import META_ASSIGNMENT, RecordedSession, open_session
from services.report.core import ReportData, build_report, latest_analytics, sensor_counters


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


def load_report_data(path: str | Path) -> ReportData:
    """Everything a report shows, read from one recording through `schemas.recording`."""
    session = open_session(path)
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


def run(args: argparse.Namespace) -> int:
    for rec in args.recordings:
        p = Path(rec)
        data = load_report_data(p)
        png, html = build_report(
            data, out_dir=Path(args.out) if args.out else p.parent, stem=p.stem
        )
        print(f"report: {p} -> {png}, {html}")
    return 0
