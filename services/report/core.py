"""Session report for the physiotherapist: a PNG and a self-contained HTML (pure: arrays in,
bytes and text out; `app.write_report` writes the files).

The PNG shows every recorded motion against time with the exercises shaded and each repetition
numbered; the HTML embeds it (base64) with a range-of-motion table, the repetitions and the data
quality (sample loss, rejected records, calibration result).
"""

from __future__ import annotations

import base64
import html
import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime

import numpy as np

from schemas.joints import exercise_name, motion_title, parse_column
from schemas.messages import Analytics, Calibration, MotionAnalytics, Repetition

EXERCISE_COLORS = ("#4c9be8", "#f4a259", "#8cc084", "#c490d1", "#f7d488", "#7fd1c7")
LINE_COLOR = "#1f3b73"
PRE_CAL_COLOR = "#8a8f99"
FONT = {
    "font.size": 16,
    "axes.titlesize": 18,
    "axes.labelsize": 16,
    "legend.fontsize": 14,
    "xtick.labelsize": 14,
    "ytick.labelsize": 14,
}


def direction_note(column: str) -> str:
    """What the sign means, for the axis: "+ flexion / − extension"."""
    found = parse_column(column)
    if found is None:
        return ""
    m = found[2]
    return f"+ {m.positive}  /  − {m.negative.split(' (')[0]}"


@dataclass(frozen=True)
class RomRow:
    column: str
    motion: str
    min_deg: float
    max_deg: float
    rom_deg: float
    peak_velocity_deg_s: float
    counts: dict[str, int]  # exercise -> repetitions


@dataclass(frozen=True)
class RepRow:
    exercise: str
    index: int  # kinematics' running index over the motion
    column: str
    start_s: float  # seconds since the session start
    duration_s: float
    min_deg: float
    max_deg: float
    peak_velocity_deg_s: float
    number: int = 0  # 1, 2, ... within its exercise, in time order (what the therapist counts)

    @property
    def rom_deg(self) -> float:
        return self.max_deg - self.min_deg


@dataclass
class ReportData:
    """Everything a report shows. `t_ns` (N,) int64 session clock; `angles` column -> (N,)
    degrees (NaN where absent); `analytics` the latest Analytics per joint; `calibration` the
    last calibration result; `loss` channel -> lost samples; `received` channel -> samples;
    `rejected` reason -> records the ingest refused; `sensors` per-sensor counters
    (unit, sensor, received, lost, duplicate, late)."""

    t_ns: np.ndarray
    angles: dict[str, np.ndarray]
    site: str = ""
    bed: str = ""
    patient: str = ""
    session_id: str = ""
    start_ns: int | None = None
    analytics: list[Analytics] = field(default_factory=list)
    calibration: Calibration | None = None
    calibrations_refused: int = 0
    loss: dict[str, int] = field(default_factory=dict)
    received: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    sensors: list[dict[str, int | str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def t0_ns(self) -> int:
        if self.start_ns is not None:
            return int(self.start_ns)
        return int(self.t_ns[0]) if len(self.t_ns) else 0

    def columns(self) -> list[str]:
        """Columns with at least one sample, in catalog order."""
        return [c for c, v in self.angles.items() if np.isfinite(v).any()]


def _motion_analytics(data: ReportData) -> dict[str, MotionAnalytics]:
    return {m.column: m for a in data.analytics for m in a.motions}


def _peak_velocity(t_ns: np.ndarray, x: np.ndarray) -> float:
    ok = np.isfinite(x)
    if ok.sum() < 3:
        return float("nan")
    t = (t_ns[ok] - t_ns[ok][0]) * 1e-9
    v = np.gradient(x[ok], t)
    return float(np.nanmax(np.abs(v)))


def rom_rows(data: ReportData) -> list[RomRow]:
    """Range of motion per column: from the analytics when recorded, else from the angles."""
    by_col = _motion_analytics(data)
    rows = []
    for col in data.columns():
        x = data.angles[col]
        m = by_col.get(col)
        if m is not None:
            lo, hi, pv = m.min_deg, m.max_deg, m.peak_velocity_deg_s
            counts = dict(m.counts) or _count(m.repetitions)
        else:
            lo, hi = float(np.nanmin(x)), float(np.nanmax(x))
            pv, counts = _peak_velocity(data.t_ns, x), {}
        rows.append(RomRow(col, motion_title(col), lo, hi, hi - lo, pv, counts))
    return rows


def _count(reps: Sequence[Repetition]) -> dict[str, int]:
    out: dict[str, int] = {}
    for r in reps:
        out[r.exercise] = out.get(r.exercise, 0) + 1
    return out


def repetition_rows(data: ReportData) -> list[RepRow]:
    """Every repetition, in time order, times relative to the session start."""
    t0 = data.t0_ns
    rows = [
        RepRow(
            exercise=r.exercise,
            index=r.index,
            column=m.column,
            start_s=(r.t_start_ns - t0) * 1e-9,
            duration_s=(r.t_end_ns - r.t_start_ns) * 1e-9,
            min_deg=r.min_deg,
            max_deg=r.max_deg,
            peak_velocity_deg_s=r.peak_velocity_deg_s,
        )
        for m in _motion_analytics(data).values()
        for r in m.repetitions
    ]
    rows.sort(key=lambda r: (r.start_s, r.column))
    seen: dict[tuple[str, str], int] = {}
    out = []
    for r in rows:
        k = (r.column, r.exercise)
        seen[k] = seen.get(k, 0) + 1
        out.append(replace(r, number=seen[k]))
    return out


def exercise_spans(reps: Sequence[RepRow]) -> list[tuple[str, float, float]]:
    """(exercise, start_s, end_s): consecutive repetitions of one exercise merged into a span."""
    spans: list[list] = []
    for r in sorted(reps, key=lambda r: r.start_s):
        end = r.start_s + r.duration_s
        if spans and spans[-1][0] == r.exercise:
            spans[-1][2] = max(spans[-1][2], end)
        else:
            spans.append([r.exercise, r.start_s, end])
    return [(e, float(a), float(b)) for e, a, b in spans]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_session(data: ReportData, *, dpi: int = 100) -> bytes:
    """PNG: one panel per motion, angle (°) against time (s) since the session start, exercises
    shaded and labelled, repetitions numbered, the calibration window marked."""
    plt = _pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    cols = data.columns()
    reps = repetition_rows(data)
    spans = exercise_spans(reps)
    colors: dict[str, str] = {}
    for ex, _, _ in spans:
        colors.setdefault(ex, EXERCISE_COLORS[len(colors) % len(EXERCISE_COLORS)])
    t = (np.asarray(data.t_ns, dtype=np.int64) - data.t0_ns) * 1e-9
    stride = max(1, len(t) // 40000)  # a 1400 px wide figure cannot show more
    cal = data.calibration
    cal_end_s = None
    if cal is not None and cal.ok and cal.window_end_ns > 0:
        cal_end_s = (cal.window_end_ns - data.t0_ns) * 1e-9
        if not np.any(t <= cal_end_s):
            cal_end_s = None
    with plt.rc_context(FONT):
        n = max(1, len(cols))
        fig, axes = plt.subplots(
            n, 1, figsize=(14, 3.9 * n + 1.1), sharex=True, squeeze=False, layout="constrained"
        )
        for ax, col in zip(axes[:, 0], cols, strict=False):
            for ex, a, b in spans:
                ax.axvspan(a, b, color=colors[ex], alpha=0.22, lw=0)
            if cal is not None and cal.ok and cal.window_end_ns > cal.window_start_ns:
                ax.axvspan(
                    (cal.window_start_ns - data.t0_ns) * 1e-9,
                    (cal.window_end_ns - data.t0_ns) * 1e-9,
                    color="#999999",
                    alpha=0.25,
                    lw=0,
                )
            ax.axhline(0, color="#555555", lw=1)
            y = data.angles[col][::stride]
            ts = t[::stride]
            if cal_end_s is not None:
                # Before the calibration the angles use the nominal mounts: shown, but muted.
                pre = ts <= cal_end_s
                ax.plot(ts[pre], y[pre], color=PRE_CAL_COLOR, lw=1.6, ls="--")
                ax.plot(ts[~pre], y[~pre], color=LINE_COLOR, lw=2)
            else:
                ax.plot(ts, y, color=LINE_COLOR, lw=2)
            x = data.angles[col]
            hi = float(np.nanmax(x))
            for r in reps:
                if r.column == col:
                    ax.annotate(
                        str(r.number),
                        (r.start_s + r.duration_s / 2, r.max_deg if np.isfinite(r.max_deg) else hi),
                        xytext=(0, 6),
                        textcoords="offset points",
                        ha="center",
                        va="bottom",
                        fontsize=13,
                        color="#333333",
                    )
            ax.set_title(motion_title(col), loc="left")
            ax.set_ylabel("Angle (°)")
            note = direction_note(col)
            if note:  # what the sign means, beside the title: never over the curve
                ax.set_title(note, loc="right", fontsize=15, color="#444444")
            lo = float(np.nanmin(x))
            pad = max(8.0, 0.12 * (hi - lo))
            ax.set_ylim(min(lo, 0) - pad, max(hi, 0) + 1.6 * pad)  # room for the rep numbers
            ax.grid(True, alpha=0.3)
        if not cols:
            axes[0, 0].text(0.5, 0.5, "no joint angles recorded", ha="center", va="center")
        axes[-1, 0].set_xlabel("Time since the start of the session (s)")
        handles = [Patch(color=colors[ex], alpha=0.45, label=exercise_name(ex)) for ex in colors]
        if cal is not None and cal.ok:
            handles.append(Patch(color="#999999", alpha=0.45, label="Calibration pose"))
        if cal_end_s is not None:
            handles.append(
                Line2D([], [], color=PRE_CAL_COLOR, lw=1.6, ls="--", label="Before calibration")
            )
        who = " · ".join(
            s for s in (f"Patient {data.patient}" if data.patient else "", data.bed) if s
        )
        when = _when(data)
        fig.suptitle(
            f"Joint angles{' — ' + who if who else ''}{' — ' + when if when else ''}",
            x=0.01,
            ha="left",
            fontsize=19,
        )
        if handles:
            fig.legend(
                handles=handles,
                loc="outside lower center",
                ncol=min(3, len(handles)),  # two rows rather than clipped at the edges
                frameon=False,
            )
        buf = io.BytesIO()
        fig.savefig(buf, dpi=dpi, format="png")
        plt.close(fig)
        return buf.getvalue()


def _when(data: ReportData) -> str:
    if not data.t0_ns:
        return ""
    return datetime.fromtimestamp(data.t0_ns / 1e9, tz=UTC).strftime("%d %b %Y %H:%M UTC")


def _fmt(v: float, spec: str = ".1f", unit: str = "°") -> str:
    return f"{v:{spec}}{unit}" if v is not None and np.isfinite(v) else "–"


def _table(head: list[str], rows: list[list[str]], *, cls: str = "") -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in head)
    b = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f'<table class="{cls}"><thead><tr>{h}</tr></thead><tbody>{b}</tbody></table>'


def _short_channel(ch: str, site: str) -> str:
    """`kinestream/<site>/unit/u/0/imu` -> `unit/u/0/imu` (the site is in the header)."""
    for prefix in (f"kinestream/{site}/", "kinestream/"):
        if site and ch.startswith(prefix):
            return ch[len(prefix) :]
    return ch


def quality_rows(data: ReportData) -> list[list[str]]:
    """Data-quality lines: samples, coverage, loss, rejected records."""
    rows: list[list[str]] = []
    t = np.asarray(data.t_ns, dtype=np.int64)
    if len(t) > 1:
        dt = float(np.median(np.diff(t)))
        expected = (t[-1] - t[0]) / dt + 1 if dt > 0 else len(t)
        rows.append(["Session length", f"{(t[-1] - t[0]) * 1e-9:.1f} s"])
        rows.append(["Joint-angle samples", f"{len(t)} at {1e9 / dt:.0f} Hz"])
        rows.append(["Joint-angle coverage", f"{100.0 * len(t) / expected:.1f} %"])
    for s in data.sensors:
        got, lost = int(s.get("received", 0)), int(s.get("lost", 0))
        pct = 100.0 * lost / (got + lost) if got + lost else 0.0
        extra = ", ".join(f"{k} {s[k]}" for k in ("duplicate", "late") if s.get(k))
        rows.append(
            [
                f"Sensor {s.get('unit')}/{s.get('sensor')}",
                f"{got} received, {lost} lost ({pct:.2f} %)" + (f", {extra}" if extra else ""),
            ]
        )
    for ch, lost in sorted(data.loss.items()):
        got = data.received.get(ch)
        pct = f" ({100.0 * lost / (got + lost):.2f} %)" if got else ""
        rows.append([f"Lost on {_short_channel(ch, data.site)}", f"{lost}{pct}"])
    total_rej = sum(data.rejected.values())
    detail = ", ".join(f"{k}: {v}" for k, v in sorted(data.rejected.items()) if v)
    rows.append(["Rejected records", f"{total_rej}" + (f" ({detail})" if detail else "")])
    return rows


def calibration_text(data: ReportData) -> tuple[str, list[list[str]]]:
    """A sentence on the calibration and per-sensor rows (segment, correction, stillness)."""
    cal = data.calibration
    if cal is None:
        return "No calibration was recorded: angles use the nominal sensor mounts.", []
    t0 = data.t0_ns
    if cal.ok:
        head = (
            f"Calibrated ({cal.method}, {cal.trigger}) in the calibration pose "
            f"{(cal.window_start_ns - t0) * 1e-9:.1f}-{(cal.window_end_ns - t0) * 1e-9:.1f} s."
        )
    else:
        head = f"Calibration refused: {cal.reason or 'no reason given'}."
    if data.calibrations_refused:
        head += f" {data.calibrations_refused} earlier attempt(s) refused."
    rows = [
        [
            s.segment.replace("_", " "),
            f"{s.unit}/{s.sensor}",
            _fmt(s.correction_deg),
            _fmt(np.degrees(s.gyr_norm_max), ".2f", " °/s"),
        ]
        for s in cal.sensors
    ]
    return head, rows


def calibration_quality_lines(data: ReportData) -> list[tuple[str, str]]:
    """(css class, sentence) per joint whose recorded analytics carry a calibration quality
    figure (`Analytics.calibration_quality`, docs/calibration.md): its grade, the uncertainty
    and what it is made of; a poor one asks for a recalibration."""
    out = []
    for a in sorted(data.analytics, key=lambda a: a.joint):
        q = a.calibration_quality
        if q is None:
            continue
        func = "not checked" if q.functional_deg is None else f"{q.functional_deg:.2f}°"
        text = (
            f"Calibration quality of the {a.joint.replace('_', ' ')}: {q.grade}, "
            f"±{q.uncertainty_deg:.2f}° (stillness {q.stillness_deg:.2f}°, gravity "
            f"{q.gravity_deg:.2f}°, long axes {func}; functional calibration {q.functional})."
        )
        if q.notes:
            notes = "; ".join(q.notes)
            text += f" {notes[:1].upper()}{notes[1:]}."
        if q.grade == "poor":
            text += " Recalibrate before relying on these angles."
        out.append(("bad" if q.grade == "poor" else "ok" if q.grade == "good" else "note", text))
    return out


CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',Roboto,Arial,sans-serif;font-size:18px;
margin:24px auto;max-width:1450px;color:#1d2433;line-height:1.45}
h1{font-size:30px;margin:0 0 4px}h2{font-size:24px;margin:32px 0 10px;border-bottom:2px solid
#dde3ee;padding-bottom:4px}.meta{color:#4a5468;font-size:18px}
table{border-collapse:collapse;margin:8px 0 16px;font-size:18px}
th,td{padding:8px 14px;border-bottom:1px solid #dde3ee;text-align:right}
th:first-child,td:first-child{text-align:left}th{background:#f1f4f9}
img{width:100%;max-width:1400px;border:1px solid #dde3ee}
.ok{color:#1b7a3c;font-weight:600}.bad{color:#b3261e;font-weight:600}.note{color:#4a5468}
"""


def render_html(data: ReportData, *, png: bytes) -> str:
    """Self-contained HTML (PNG embedded as base64, no external resources)."""
    title = "Session report"
    who = ", ".join(
        s
        for s in (
            f"patient {data.patient}" if data.patient else "",
            f"bed {data.bed}" if data.bed else "",
            f"site {data.site}" if data.site else "",
        )
        if s
    )
    meta = " · ".join(s for s in (who, _when(data), data.session_id) if s)
    rom = rom_rows(data)
    exercises = sorted({e for r in rom for e in r.counts})
    rom_table = _table(
        ["Motion", "Minimum", "Maximum", "Range (ROM)", "Peak speed"]
        + [f"Reps: {exercise_name(e)}" for e in exercises],
        [
            [
                r.motion,
                _fmt(r.min_deg),
                _fmt(r.max_deg),
                _fmt(r.rom_deg),
                _fmt(r.peak_velocity_deg_s, ".0f", " °/s"),
                *[str(r.counts[e]) if e in r.counts else "–" for e in exercises],
            ]
            for r in rom
        ],
    )
    reps = repetition_rows(data)
    rep_table = (
        _table(
            ["Exercise", "Rep", "Motion", "Start", "Duration", "Min", "Max", "ROM", "Peak speed"],
            [
                [
                    exercise_name(r.exercise),
                    str(r.number),
                    motion_title(r.column),
                    f"{r.start_s:.1f} s",
                    f"{r.duration_s:.1f} s",
                    _fmt(r.min_deg),
                    _fmt(r.max_deg),
                    _fmt(r.rom_deg),
                    _fmt(r.peak_velocity_deg_s, ".0f", " °/s"),
                ]
                for r in reps
            ],
        )
        if reps
        else '<p class="note">No repetitions were detected or recorded.</p>'
    )
    cal_head, cal_rows = calibration_text(data)
    cal_cls = "ok" if data.calibration is not None and data.calibration.ok else "bad"
    cal_table = (
        _table(["Segment", "Sensor", "Mount correction", "Max rotation while still"], cal_rows)
        if cal_rows
        else ""
    )
    cal_quality = "".join(
        f'<p class="{c}">{html.escape(t)}</p>' for c, t in calibration_quality_lines(data)
    )
    notes = "".join(f'<p class="note">{html.escape(n)}</p>' for n in data.notes)
    img = base64.b64encode(png).decode("ascii")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>{CSS}</style></head><body>
<h1>{html.escape(title)}</h1>
<p class="meta">{html.escape(meta)}</p>
<img alt="Joint angles against time" src="data:image/png;base64,{img}">
<h2>Range of motion</h2>
{rom_table}
<h2>Repetitions</h2>
{rep_table}
<h2>Data quality</h2>
{_table(["Item", "Value"], quality_rows(data))}
<h2>Calibration</h2>
<p class="{cal_cls}">{html.escape(cal_head)}</p>
{cal_table}
{cal_quality}
{notes}
<p class="note">Angles in degrees. Positive: flexion, pronation; negative: extension,
supination. Generated by kinestream.</p>
</body></html>
"""


def render_report(data: ReportData) -> tuple[bytes, str]:
    """The report's PNG and its HTML (which embeds the PNG)."""
    png = plot_session(data)
    return png, render_html(data, png=png)


def sensor_counters(
    health: Sequence[Mapping], *, units: set[str] | None = None
) -> list[dict[str, int | str]]:
    """Per-sensor counters from the last ingest health report (dicts of SensorCounters)."""
    out: dict[tuple[str, int], dict[str, int | str]] = {}
    for s in health:
        key = (str(s["unit"]), int(s["sensor"]))
        if units is None or key[0] in units:
            out[key] = {
                k: s.get(k, 0) for k in ("unit", "sensor", "received", "lost", "duplicate", "late")
            }
    return [out[k] for k in sorted(out)]
