"""The calibration quality figure live (#14 item 4): fusion's calibration message carries the
window's evidence, kinematics computes the figure per joint when a calibration arrives, sends it
with the analytics and the health, warns at once about a poor one; the report shows it."""

from __future__ import annotations

import logging
from functools import cache

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from benchmarks.functional_joints import JointResult, session, through_fusion
from schemas import keys
from schemas.messages import (
    Analytics,
    Calibration,
    KinematicsHealth,
    SensorCalibration,
    SessionEvent,
    from_bytes,
)
from schemas.quat import from_rotation
from services.fusion.calibration import SensorWindow, Thresholds, calibrate_bed
from services.kinematics.engine import Engine
from services.kinematics.pipeline import BedKinematics
from services.kinematics.quality import evidence_from_calibration
from services.kinematics.settings import KinematicsSettings

G = 9.80665


def window(segment: str, *, tilt_deg: float = 0.0, wobble_deg: float = 0.0, seed: int = 0):
    """A still sensor (mount identity, segment upright) for 2 s at 60 Hz: its fused orientation
    tilted by `tilt_deg` about ENU x against what the accelerometer says (a filter tilt
    error), wobbling by `wobble_deg` rms about random axes."""
    rng = np.random.default_rng(seed)
    n = 120
    t = (np.arange(n) / 60 * 1e9).astype(np.int64)
    true = Rotation.from_euler("x", 90, degrees=True)  # segment Y (sensor Y) up in ENU
    wob = Rotation.from_rotvec(np.deg2rad(wobble_deg) * rng.standard_normal((n, 3)) / np.sqrt(3))
    acc = (true.inv()).apply(np.tile([0.0, 0.0, G], (n, 1)))
    fused = Rotation.from_euler("x", tilt_deg, degrees=True) * true * wob
    mount = from_rotation(Rotation.identity())
    return SensorWindow(
        unit="u1",
        sensor=0 if segment.endswith("upper_arm") else 1,
        segment=segment,
        mount=mount,
        t_ns=t,
        quat=from_rotation(fused),
        acc=acc,
        gyr=np.zeros((n, 3)),
        mag=(true.inv()).apply(np.tile([0.0, 25.0, -40.0], (n, 1))),
        bias=np.zeros((n, 3)),
        period_s=1 / 60,
    )


def static_calibration(**kw) -> Calibration:
    ws = [window("right_upper_arm", **kw), window("right_forearm", seed=1, **kw)]
    res = calibrate_bed(
        ws,
        [w.name for w in ws],
        reference="right_forearm",
        start_ns=0,
        end_ns=int(ws[0].t_ns[-1]),
    )
    assert res.ok, res.reason
    return Calibration(
        site="s",
        bed="b",
        t_ns=int(ws[0].t_ns[-1]),
        ok=True,
        method="static",
        trigger="auto",
        sensors=res.sensors,
        reference=res.reference,
    )


def test_fusion_calibration_carries_the_window_evidence() -> None:
    exact = static_calibration()
    for s in exact.sensors:
        assert s.spread_deg == pytest.approx(0.0, abs=1e-6)
        assert s.spread_rms_deg == pytest.approx(0.0, abs=1e-6)
        assert s.gravity_residual_deg == pytest.approx(0.0, abs=1e-5)
        assert s.stillness_margin == pytest.approx(0.0, abs=1e-6)
    tilted = static_calibration(tilt_deg=2.0, wobble_deg=0.5)
    th = Thresholds()
    for s in tilted.sensors:
        assert s.gravity_residual_deg == pytest.approx(2.0, abs=0.1)
        assert 0.3 < s.spread_rms_deg < 0.7
        assert s.spread_deg > s.spread_rms_deg
        assert s.stillness_margin == pytest.approx(s.spread_deg / th.spread_deg, rel=1e-9)


def test_old_calibration_messages_parse_and_carry_no_evidence() -> None:
    old = static_calibration().model_dump(mode="json")
    for s in old["sensors"]:
        for k in ("spread_deg", "spread_rms_deg", "gravity_residual_deg", "stillness_margin"):
            del s[k]
    cal = Calibration.model_validate(old)
    assert all(evidence_from_calibration(s) is None for s in cal.sensors)
    bed = BedKinematics(site="s", bed="b")
    bed.on_calibration(cal)
    bed._new_segment("right_upper_arm", now_ns=0)
    bed._new_segment("right_forearm", now_ns=0)
    assert bed.joint_quality(bed.joints["right_elbow"]) is None


def _engine() -> Engine:
    return Engine(KinematicsSettings(site="s", instance="k1"))


def _feed_still(e: Engine, bed: str, n: int = 30) -> None:
    from schemas.batches import SEGMENT
    from schemas.bundles import BundleWriter

    w = BundleWriter()
    for seg in ("right_upper_arm", "right_forearm"):
        x = SEGMENT.empty(n)
        x["t_ns"] = np.arange(n) * 16_666_667
        x["quat"] = [1.0, 0.0, 0.0, 0.0]
        w.add(SEGMENT, bed, seg, x)
    e.on_segments(w.finish(), now_ns=1)
    e.process(now_ns=1)


def _tick(e: Engine, *, now_ns: int) -> list[tuple[str, bytes]]:
    """A tick and the derived work it queued (the live analytics), as the loop runs them."""
    return e.tick(now_ns=now_ns) + e.derive_all()


def test_a_poor_calibration_warns_at_once_and_shows_in_analytics_and_health(caplog) -> None:
    e = _engine()
    _feed_still(e, "b")
    bad = static_calibration(tilt_deg=2.5, wobble_deg=1.0)
    with caplog.at_level(logging.WARNING, logger="kinestream.kinematics"):
        e.on_calibration(keys.bed_calibration("s", "b"), bad.to_bytes(), now_ns=2)
        out = _tick(e, now_ns=3)
    events = [from_bytes(SessionEvent, p) for k, p in out if k == keys.bed_event("s", "b")]
    assert [ev.kind for ev in events] == ["calibration_poor"]
    assert events[0].detail.startswith("right_elbow: poor, ±")
    assert "recalibrate" in caplog.text and "right_elbow" in caplog.text
    # The figure: gravity 2.5° in both sensors, in quadrature.
    an = [from_bytes(Analytics, p) for k, p in out if k == keys.bed_analytics("s", "b")]
    q = an[0].calibration_quality
    assert q is not None and q.grade == "poor" and q.functional == "none"
    assert q.gravity_deg == pytest.approx(2.5 * np.sqrt(2), abs=0.15)
    assert q.uncertainty_deg == pytest.approx(np.hypot(q.gravity_deg, q.stillness_deg), rel=1e-9)
    assert q.calibration_t_ns == bad.t_ns
    health = from_bytes(KinematicsHealth, e.health(now_ns=4))
    assert health.calibration_grades == {"b/right_elbow": "poor"}
    # Said once per calibration: not again on later ticks, again for another poor one; a good
    # recalibration clears it silently.
    assert not any(k == keys.bed_event("s", "b") for k, _ in _tick(e, now_ns=5))
    e.on_calibration(keys.bed_calibration("s", "b"), bad.to_bytes(), now_ns=5)
    assert sum(k == keys.bed_event("s", "b") for k, _ in _tick(e, now_ns=6)) == 1
    e.on_calibration(keys.bed_calibration("s", "b"), static_calibration().to_bytes(), now_ns=7)
    out = _tick(e, now_ns=8)
    assert not any(k == keys.bed_event("s", "b") for k, _ in out)
    assert from_bytes(KinematicsHealth, e.health(now_ns=9)).calibration_grades == {
        "b/right_elbow": "fair"  # static only: the long axes are not checked yet
    }


@cache
def knee() -> JointResult:
    return through_fusion(session("knee", misalign=6.0, seed=1), "knee")


def test_simulated_session_grades_good_once_the_functional_calibration_is_applied() -> None:
    r = knee()
    for s in r.static_cal.sensors:  # fusion's evidence from the simulator's still pose
        assert s.spread_rms_deg is not None and s.spread_rms_deg < 0.3
        assert s.gravity_residual_deg is not None and s.gravity_residual_deg < 0.5
    bed = BedKinematics(site="bench", bed="bed-1")
    sim = session("knee", misalign=6.0, seed=1)
    # Replay the recorded outputs of the fusion path: the quality before and after.
    bed.on_calibration(r.static_cal)
    for seg in sim.segments:
        bed._new_segment(seg, now_ns=0)
    js = bed.joints["right_knee"]
    before = bed.joint_quality(js)
    assert before.grade == "fair" and before.functional_deg is None
    assert before.uncertainty_deg < 1.0
    func = [m for m in r.messages if m.ok][-1]
    assert func.ok and r.estimate.ok
    js.result = r.estimate  # the estimate in force, as the pipeline applies it
    after = bed.joint_quality(js)
    assert after.functional == "applied" and after.grade == "good"
    assert after.functional_deg == pytest.approx(
        np.hypot(r.estimate.heading_upper.sigma_deg, r.estimate.heading_fore.sigma_deg), abs=0.05
    )


def test_report_shows_the_quality_per_joint() -> None:
    from services.report.core import ReportData, calibration_quality_lines

    e = _engine()
    _feed_still(e, "b")
    e.on_calibration(keys.bed_calibration("s", "b"), static_calibration(tilt_deg=2.5).to_bytes())
    out = _tick(e, now_ns=3)
    an = [from_bytes(Analytics, p) for k, p in out if k == keys.bed_analytics("s", "b")]
    data = ReportData(t_ns=np.zeros(0, np.int64), angles={}, analytics=an)
    lines = calibration_quality_lines(data)
    assert len(lines) == 1
    cls, text = lines[0]
    assert cls == "bad"
    assert text.startswith("Calibration quality of the right elbow: poor, ±3.5")
    assert "Recalibrate" in text and "not checked" in text


def test_sensor_calibration_fields_are_optional() -> None:
    s = SensorCalibration(
        unit="u",
        sensor=0,
        segment="right_forearm",
        mount_nominal=(1, 0, 0, 0),
        sensor_to_segment=(1, 0, 0, 0),
        correction_deg=0.0,
        acc_mean=(0, G, 0),
        mag_mean=(0, 0, 1),
        basis=((1, 0, 0), (0, 1, 0), (0, 0, 1)),
        m_matrix=((1, 0, 0), (0, 1, 0), (0, 0, 1)),
        gyr_norm_max=0.0,
        acc_std_max=0.0,
    )
    assert s.spread_rms_deg is None and s.gravity_residual_deg is None


def test_the_recorded_figure_reaches_the_report(tmp_path) -> None:
    """The analytics kinematics publishes (the recorder records them as they come) carry the
    figure; `kinestream report` of such a recording prints it per joint."""
    from recording.format import META_SESSION
    from services.cli import main
    from tests.unit.test_report import BED as RBED
    from tests.unit.test_report import SITE as RSITE
    from tests.unit.test_report import T0, write_recording

    e = Engine(KinematicsSettings(site=RSITE, instance="k1"))
    _feed_still(e, RBED)
    bad = static_calibration(tilt_deg=2.5).model_copy(update={"site": RSITE, "bed": RBED})
    e.on_calibration(keys.bed_calibration(RSITE, RBED), bad.to_bytes(), now_ns=2)
    out = _tick(e, now_ns=3)
    an = [from_bytes(Analytics, p) for k, p in out if k == keys.bed_analytics(RSITE, RBED)]
    assert len(an) == 1 and an[0].calibration_quality.grade == "poor"
    t_ns = T0 + np.arange(600) * 16_666_667
    flex = 45.0 * (1 - np.cos(np.arange(600) / 60.0))
    rec = write_recording(
        tmp_path / "20261218T010000Z-abcdef.mcap",
        t_ns=t_ns,
        angles={"right_elbow_flexion_deg": flex, "right_forearm_pronation_deg": 0 * flex},
        joint="right_elbow",
        messages=[
            (keys.bed_calibration(RSITE, RBED), bad),
            (keys.bed_analytics(RSITE, RBED), an[0]),
        ],
        metadata={
            META_SESSION: {"site": RSITE, "bed": RBED, "patient": "p-1", "start_ns": str(T0)}
        },
    )
    assert main(["report", str(rec), "--out", str(tmp_path / "out")]) == 0
    html = (tmp_path / "out" / f"{rec.stem}.report.html").read_text(encoding="utf-8")
    q = an[0].calibration_quality
    assert f"Calibration quality of the right elbow: poor, ±{q.uncertainty_deg:.2f}°" in html
    assert "Recalibrate before relying on these angles." in html
