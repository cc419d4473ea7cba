"""What the catalogue keeps of one archived session (pure: messages in, rows out; no I/O).

A session row: site, bed, patient pseudonym, start, duration, protocol (the exercises
kinematics recognised, sorted), calibration method and quality, loss, file size and checksum;
one motion row per recorded motion column: range of motion and repetitions. Everything comes
from what the recorder writes into the file (`recording`): the `kinestream.session` /
`kinestream.session_end` metadata and the session summary (its analytics, calibration and
loss); without a summary, the last Analytics per joint and the last calibration recorded.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from schemas.errors import KinestreamError
from schemas.messages import Analytics, Calibration, SessionSummary, latest_analytics


class CatalogueError(KinestreamError):
    """A session cannot be catalogued (no session metadata) or the catalogue cannot be used."""


# Plain slotted dataclasses, not frozen: a listing builds one per row, and a frozen dataclass's
# __init__ (object.__setattr__ per field) costs ~20 µs for a session row.
@dataclass(slots=True)
class MotionRow:
    joint: str  # right_elbow
    column: str  # right_elbow_flexion_deg
    min_deg: float
    max_deg: float
    rom_deg: float
    peak_velocity_deg_s: float
    repetitions: int
    counts: dict[str, int] = field(default_factory=dict)  # exercise -> repetitions


@dataclass(slots=True)
class SessionRow:
    site: str
    bed: str
    session_id: str
    sha256: str
    patient: str
    start_ns: int
    end_ns: int
    duration_s: float
    protocol: str  # "flexion_90,flexion_max,pronation_supination" ("" if none recognised)
    calibration_method: str | None  # static / functional; None: never calibrated
    calibration_ok: bool | None
    calibration_correction_deg: float | None  # largest mount correction of its sensors
    calibration_still_rad_s: float | None  # largest gyro norm during the still window
    samples: int  # samples of every batch channel
    lost: int  # samples lost on the bed's sensors during the session (ingest counters)
    loss_ratio: float | None  # lost / (lost + received raw samples); None: no raw channel
    dropped: int  # messages the recorder could not write
    # The recorder's session-end loss figures: lost_records/<unit>/<sensor>,
    # host_dropped_datagrams/..., queue_dropped/<service>, not_written/recorder (zero ones out).
    loss_detail: dict[str, int]
    file_size: int
    end_reason: str
    summary_source: str
    software_version: str
    motions: tuple[MotionRow, ...] = ()

    @property
    def key(self) -> tuple[str, str, str, str]:
        """What makes a session unique in the archive (exactly once)."""
        return (self.site, self.bed, self.session_id, self.sha256)


def motion_rows(analytics: Sequence[Analytics]) -> list[MotionRow]:
    rows = []
    for a in latest_analytics(analytics):
        for m in a.motions:
            counts = dict(m.counts)
            if not counts:
                for r in m.repetitions:
                    counts[r.exercise] = counts.get(r.exercise, 0) + 1
            rows.append(
                MotionRow(
                    joint=a.joint,
                    column=m.column,
                    min_deg=float(m.min_deg),
                    max_deg=float(m.max_deg),
                    rom_deg=float(m.max_deg - m.min_deg),
                    peak_velocity_deg_s=float(m.peak_velocity_deg_s),
                    repetitions=sum(counts.values()),
                    counts=counts,
                )
            )
    return rows


def _calibration(cals: Sequence[Calibration]) -> Calibration | None:
    """The calibration in force at the end: the last accepted one, else the last refused."""
    ok = [c for c in cals if c.ok]
    return ok[-1] if ok else (cals[-1] if cals else None)


def _json(text: str | None, default):
    try:
        v = json.loads(text) if text else default
    except ValueError:
        return default
    return v if isinstance(v, type(default)) else default


def _is_raw(channel: str) -> bool:
    """An ingest sample channel (`.../unit/<unit>/<sensor>/imu|quat|euler`)."""
    return channel.rsplit("/", 1)[-1] in ("imu", "quat", "euler") and "/unit/" in channel


def session_row(
    *,
    metadata: Mapping[str, Mapping[str, str]],
    summary: SessionSummary | None,
    analytics: Sequence[Analytics],
    calibrations: Sequence[Calibration],
    sha256: str,
    file_size: int,
) -> SessionRow:
    """The catalogue row of one recording from what was read out of it."""
    info = metadata.get("kinestream.session")
    if not info or not info.get("session_id") or not info.get("site") or not info.get("bed"):
        raise CatalogueError("no kinestream.session metadata: not a kinestream recording")
    end = metadata.get("kinestream.session_end", {})
    start_ns = int(info.get("start_ns") or (summary.t_start_ns if summary else 0))
    end_ns = int(end.get("end_ns") or (summary.t_end_ns if summary else start_ns))
    if summary is not None and summary.analytics:
        analytics = summary.analytics
    cals = list(calibrations)
    if summary is not None and summary.calibration is not None:
        cals.append(summary.calibration)
    cal = _calibration(cals)
    samples_by_channel = _json(end.get("samples"), {}) or (dict(summary.samples) if summary else {})
    samples = sum(int(v) for v in samples_by_channel.values() if isinstance(v, int | float))
    raw = sum(int(v) for k, v in samples_by_channel.items() if _is_raw(k))
    loss_detail = {
        str(k): int(v)
        for k, v in _json(end.get("loss"), {}).items()
        if isinstance(v, int) and not isinstance(v, bool)
    }
    lost = sum(int(v) for v in (summary.loss.values() if summary else ()))
    if not lost:  # a summary without loss: the sensors' gaps from the session-end figures
        lost = sum(v for k, v in loss_detail.items() if k.startswith("lost_records/"))
    motions = tuple(motion_rows(analytics))
    protocol = ",".join(sorted({e for m in motions for e, n in m.counts.items() if n > 0}))
    return SessionRow(
        site=info["site"],
        bed=info["bed"],
        session_id=info["session_id"],
        sha256=sha256,
        patient=info.get("patient") or (summary.patient if summary else "") or "unknown",
        start_ns=start_ns,
        end_ns=end_ns,
        duration_s=max(0.0, (end_ns - start_ns) * 1e-9),
        protocol=protocol,
        calibration_method=cal.method if cal is not None else None,
        calibration_ok=cal.ok if cal is not None else None,
        calibration_correction_deg=(
            max((s.correction_deg for s in cal.sensors), default=None) if cal else None
        ),
        calibration_still_rad_s=(
            max((s.gyr_norm_max for s in cal.sensors), default=None) if cal else None
        ),
        samples=samples,
        lost=lost,
        loss_ratio=lost / (lost + raw) if raw > 0 else None,
        dropped=int(end.get("dropped") or 0),
        loss_detail=loss_detail,
        file_size=int(file_size),
        end_reason=end.get("reason", "") or "",
        summary_source=end.get("summary_source", "") or "",
        software_version=info.get("software_version", "") or "",
        motions=motions,
    )
