"""Session report: PNG and self-contained HTML from joint angles, analytics and quality data."""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import numpy as np
import pytest

from recording.format import (
    BATCH_ENCODING,
    BATCH_SCHEMA_ENCODING,
    JSON_ENCODING,
    JSON_SCHEMA_ENCODING,
    META_ASSIGNMENT,
    META_SESSION,
    batch_schema_data,
    batch_schema_name,
    json_schema_name,
)
from schemas import keys
from schemas.batches import JOINT, encode
from schemas.messages import (
    Analytics,
    Calibration,
    IngestHealth,
    MotionAnalytics,
    Repetition,
    SensorCalibration,
    SensorCounters,
    SessionSummary,
)
from services.report.app import write_report
from services.report.core import ReportData, rom_rows
from services.simulator.core import SimSession, simulate_session

T0 = 1_765_520_000_000_000_000
SITE, BED = "clinic-a", "bed-1"


def write_recording(
    path: Path,
    *,
    t_ns: np.ndarray,
    angles: dict[str, np.ndarray],
    joint: str,
    messages: list[tuple[str, object]] = (),
    metadata: dict[str, dict[str, str]] | None = None,
    batch: int = 30,
) -> Path:
    """A bed-session MCAP laid out as `recording` documents: the joint's angle batches
    (radians) on its key and JSON messages (topic, pydantic model)."""
    from mcap.writer import Writer

    cols = list(angles)
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="kinestream-tests")
        sid = w.register_schema(
            name=batch_schema_name(JOINT),
            encoding=BATCH_SCHEMA_ENCODING,
            data=batch_schema_data(JOINT),
        )
        cid = w.register_channel(
            topic=keys.bed_joint(SITE, BED, joint), message_encoding=BATCH_ENCODING, schema_id=sid
        )
        for k in range(0, len(t_ns), batch):
            arr = JOINT.empty(len(t_ns[k : k + batch]))
            arr["t_ns"] = t_ns[k : k + batch]
            arr["angles"][:] = np.nan
            for i, c in enumerate(cols):
                arr["angles"][:, i] = np.radians(angles[c][k : k + batch])
            t = int(arr["t_ns"][0])
            w.add_message(channel_id=cid, log_time=t, publish_time=t, data=encode(JOINT, arr))
        channels: dict[str, int] = {}
        for topic, msg in messages:
            if topic not in channels:
                sid = w.register_schema(
                    name=json_schema_name(type(msg)),
                    encoding=JSON_SCHEMA_ENCODING,
                    data=json.dumps(type(msg).model_json_schema()).encode(),
                )
                channels[topic] = w.register_channel(
                    topic=topic, message_encoding=JSON_ENCODING, schema_id=sid
                )
            t = int(getattr(msg, "t_ns", 0) or getattr(msg, "t_end_ns", 0) or t_ns[-1])
            w.add_message(
                channel_id=channels[topic], log_time=t, publish_time=t, data=msg.to_bytes()
            )
        for name, data in (metadata or {}).items():
            w.add_metadata(name, data)
        w.finish()
    return path


def sim_analytics(s: SimSession, t_ns: np.ndarray) -> Analytics:
    """Analytics as kinematics would report them, from the simulator's repetitions."""
    motions = []
    for col, v in s.angles.items():
        pron = "pronation" in col
        reps, counts = [], {}
        for ex, a, b in s.reps:
            if (ex == "pronation") != pron:
                continue
            m = (s.t_s >= a) & (s.t_s <= b)
            counts[ex] = counts.get(ex, 0) + 1
            reps.append(
                Repetition(
                    index=len(reps) + 1,
                    exercise=ex,
                    t_start_ns=int(T0 + a * 1e9),
                    t_end_ns=int(T0 + b * 1e9),
                    min_deg=float(v[m].min()),
                    max_deg=float(v[m].max()),
                    peak_velocity_deg_s=float(np.abs(np.gradient(v[m], s.t_s[m])).max()),
                )
            )
        motions.append(
            MotionAnalytics(
                column=col,
                min_deg=float(v.min()),
                max_deg=float(v.max()),
                peak_velocity_deg_s=max(r.peak_velocity_deg_s for r in reps),
                repetitions=reps,
                counts=counts,
            )
        )
    return Analytics(
        site=SITE, bed=BED, t_ns=int(t_ns[-1]), joint=f"{s.arm}_elbow", motions=motions
    )


def calibration(ok: bool = True) -> Calibration:
    eye = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    sensors = [
        SensorCalibration(
            unit="imocap-sim00",
            sensor=i,
            segment=seg,
            mount_nominal=(1.0, 0.0, 0.0, 0.0),
            sensor_to_segment=(1.0, 0.0, 0.0, 0.0),
            correction_deg=corr,
            acc_mean=(0.0, 9.81, 0.0),
            mag_mean=(20.0, 0.0, -40.0),
            basis=eye,
            m_matrix=eye,
            gyr_norm_max=0.012,
            acc_std_max=0.02,
        )
        for i, (seg, corr) in enumerate((("right_upper_arm", 2.94), ("right_forearm", 3.37)))
    ]
    return Calibration(
        site=SITE,
        bed=BED,
        t_ns=T0 + 5_000_000_000,
        ok=ok,
        reason=None if ok else "the patient moved",
        trigger="auto",
        window_start_ns=T0 + 2_000_000_000,
        window_end_ns=T0 + 4_500_000_000,
        reference="right_forearm",
        sensors=sensors if ok else [],
    )


@pytest.fixture(scope="module")
def sim() -> tuple[SimSession, np.ndarray, dict[str, np.ndarray]]:
    s = simulate_session(arm="right", seed=21)
    t_ns = T0 + np.round(s.t_s * 1e9).astype(np.int64)
    angles = {c: np.where(s.t_s >= 5.0, v, np.nan) for c, v in s.angles.items()}
    return s, t_ns, angles


def _png_checks(png: bytes, *, min_hw: tuple[int, int] = (700, 1200)) -> np.ndarray:
    """A real figure: PNG bytes of at least `min_hw` pixels with visible content."""
    import io

    import matplotlib.image as mpimg

    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(png) > 40_000  # two annotated panels, not a blank canvas
    img = mpimg.imread(io.BytesIO(png), format="png")
    assert img.shape[0] >= min_hw[0] and img.shape[1] >= min_hw[1]
    gray = img[..., :3].mean(axis=2)
    assert gray.std() > 0.05  # real content: lines, shading, text
    assert (gray < 0.3).mean() > 0.005  # dark pixels: curves and text
    return img


def test_report_files_and_table_values(sim, tmp_path):
    s, t_ns, angles = sim
    an = sim_analytics(s, t_ns)
    data = ReportData(
        t_ns=t_ns,
        angles=angles,
        site=SITE,
        bed=BED,
        patient="p-001",
        session_id="20261212T071755Z-1a2b3c",
        start_ns=T0,
        analytics=[an],
        calibration=calibration(),
        calibrations_refused=1,
        loss={keys.unit_imu(SITE, "imocap-sim00", 0): 12},
        received={keys.unit_imu(SITE, "imocap-sim00", 0): 3988},
        rejected={"bad_field": 2, "unknown_kind": 1},
        sensors=[{"unit": "imocap-sim00", "sensor": 0, "received": 3988, "lost": 12}],
    )
    png_path, html_path = write_report(data, out_dir=tmp_path, stem="sess")
    png = png_path.read_bytes()
    _png_checks(png)
    html = html_path.read_text(encoding="utf-8")
    # Self-contained: the PNG itself is embedded, nothing is fetched.
    m = re.search(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', html)
    assert m and base64.b64decode(m.group(1)) == png
    assert "http://" not in html and "https://" not in html
    # ROM table: the analytics' values, clinically named, in degrees.
    flex = next(mm for mm in an.motions if mm.column == "right_elbow_flexion_deg")
    pron = next(mm for mm in an.motions if mm.column == "right_forearm_pronation_deg")
    assert "Right elbow flexion-extension" in html
    assert "Right forearm pronation-supination" in html
    assert f"{flex.max_deg:.1f}°" in html
    assert f"{flex.max_deg - flex.min_deg:.1f}°" in html
    assert f"{pron.min_deg:.1f}°" in html
    assert "Elbow flexion to 90°" in html and "Elbow flexion to maximum" in html
    # Repetitions: every one listed with its own ROM.
    assert html.count("<td>Elbow flexion to maximum</td>") == 5
    r3 = pron.repetitions[2]
    assert f"{r3.max_deg - r3.min_deg:.1f}°" in html
    # Data quality and calibration.
    assert "12 (0.30 %)" in html and "unit/imocap-sim00/0/imu" in html
    assert "3 (bad_field: 2, unknown_kind: 1)" in html
    assert "Calibrated (static, auto)" in html and "2.9°" in html and "3.4°" in html
    assert "1 earlier attempt(s) refused" in html
    assert "p-001" in html


def test_report_without_analytics_uses_the_angles(sim, tmp_path):
    _, t_ns, angles = sim
    data = ReportData(t_ns=t_ns, angles=angles, bed=BED, calibration=calibration(ok=False))
    rows = rom_rows(data)
    flex = angles["right_elbow_flexion_deg"]
    assert rows[0].max_deg == pytest.approx(np.nanmax(flex))
    assert rows[0].peak_velocity_deg_s > 50
    png_path, html_path = write_report(data, out_dir=tmp_path, stem="bare")
    _png_checks(png_path.read_bytes())
    html = html_path.read_text(encoding="utf-8")
    assert f"{np.nanmax(flex):.1f}°" in html
    assert "No repetitions were detected" in html
    assert "Calibration refused: the patient moved." in html


def test_report_cli_reads_a_recording(sim, tmp_path):
    from services.cli import main

    s, t_ns, angles = sim
    an = sim_analytics(s, t_ns)
    summary = SessionSummary(
        site=SITE,
        bed=BED,
        patient="p-007",
        session_id="20261212T071755Z-abcdef",
        t_start_ns=T0,
        t_end_ns=int(t_ns[-1]),
        samples={keys.bed_joint(SITE, BED, "right_elbow"): len(t_ns)},
        loss={keys.unit_imu(SITE, "imocap-sim00", 1): 40},
        analytics=[an],
    )
    health = IngestHealth(
        site=SITE,
        instance="0",
        t_ns=int(t_ns[-1]),
        uptime_s=70.0,
        datagrams=4000,
        records=8000,
        rejected={"bad_checksum": 4},
        oversize_datagrams=0,
        sensors=[
            SensorCounters(unit="imocap-sim00", sensor=1, kind="R", received=3948, lost=40),
            SensorCounters(unit="other-unit", sensor=0, kind="R", received=10, lost=9),
        ],
    )
    rec = write_recording(
        tmp_path / "20261212T071755Z-abcdef.mcap",
        t_ns=t_ns,
        angles=angles,
        joint="right_elbow",
        messages=[
            (keys.bed_calibration(SITE, BED), calibration()),
            (keys.bed_analytics(SITE, BED), an),
            (keys.health(SITE, "ingest", "0"), health),
            (keys.bed_summary(SITE, BED), summary),
        ],
        metadata={
            META_SESSION: {"site": SITE, "bed": BED, "patient": "p-007", "start_ns": str(T0)},
            META_ASSIGNMENT: {
                "sensors": json.dumps([{"unit": "imocap-sim00", "sensor": 0, "segment": "x"}])
            },
        },
    )
    out = tmp_path / "out"
    assert main(["report", str(rec), "--out", str(out)]) == 0
    html = (out / f"{rec.stem}.report.html").read_text(encoding="utf-8")
    _png_checks((out / f"{rec.stem}.report.png").read_bytes())
    assert "p-007" in html
    assert "3948 received, 40 lost (1.00 %)" in html
    assert "other-unit" not in html  # another bed's unit
    assert "4 (bad_checksum: 4)" in html
    flex = an.motions[0]
    assert f"{flex.max_deg:.1f}°" in html
    assert html.count("<td>Elbow flexion to 90°</td>") == 5
