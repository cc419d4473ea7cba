"""The console's model of the clinic (services.console.core): messages in, what the page
shows out: angles in degrees with the clinical sign, staleness and loss within a second,
battery, repetitions and ROM, calibration, session state, unassigned units."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas import batches, bundles, keys
from schemas.config import parse_clinic_config
from schemas.errors import ConfigError
from schemas.messages import (
    Analytics,
    Calibration,
    FusionHealth,
    IngestHealth,
    MotionAnalytics,
    SensorCounters,
    SessionEvent,
    UnitStatus,
)
from services.console.core import (
    ClinicState,
    column_label,
    live_latest,
    live_selectors,
    live_streams,
    readable,
    with_beds,
    with_patient,
)

SITE = "clinic-t"
CONFIG = parse_clinic_config(
    {
        "site": SITE,
        "beds": [
            {
                "id": "bed-1",
                "patient": "p-001",
                "sensors": [
                    {"unit": "u1", "sensor": 0, "segment": "right_upper_arm"},
                    {"unit": "u1", "sensor": 1, "segment": "right_forearm"},
                ],
            },
            {"id": "bed-2", "patient": "p-002", "sensors": []},
        ],
    }
)


def _segment(n: int, t0_ns: int, *, calibrated: bool = True) -> np.ndarray:
    arr = batches.SEGMENT.empty(n)
    arr["t_ns"] = t0_ns + np.arange(n) * 16_666_667
    arr["quat"] = [1.0, 0.0, 0.0, 0.0]
    arr["flags"] = batches.FLAG_CALIBRATED if calibrated else 0
    return arr


def _joint(n: int, t0_ns: int, flexion_rad: float, pronation_rad: float) -> np.ndarray:
    arr = batches.JOINT.empty(n)
    arr["t_ns"] = t0_ns + np.arange(n) * 16_666_667
    arr["angles"] = [flexion_rad, pronation_rad, np.nan]
    return arr


def _bundle(*streams: tuple) -> bytes:
    return bundles.encode_streams([bundles.Stream(*s) for s in streams])


def _feed(state: ClinicState, now_s: float, n: int = 6, t0_ns: int = 10**18, **joint) -> None:
    seg = _bundle(
        (batches.SEGMENT, "bed-1", "right_upper_arm", _segment(n, t0_ns)),
        (batches.SEGMENT, "bed-1", "right_forearm", _segment(n, t0_ns)),
    )
    state.on_live(keys.data(SITE, "segment", "0"), seg, now_s=now_s)
    if joint:
        j = _bundle((batches.JOINT, "bed-1", "right_elbow", _joint(n, t0_ns, **joint)))
        state.on_live(keys.data(SITE, "joint", "0"), j, now_s=now_s)


def _bed(snap: dict, bed: str = "bed-1") -> dict:
    return next(b for b in snap["beds"] if b["id"] == bed)


def test_live_data_comes_from_the_segment_and_joint_bundles_only() -> None:
    assert live_selectors(SITE) == [keys.data_any(SITE, "segment"), keys.data_any(SITE, "joint")]
    payload = _bundle(
        (batches.JOINT, "bed-1", "right_elbow", _joint(2, 0, 0.1, 0.2)),
        (batches.IMU, "u1", "0", batches.IMU.empty(3)),
    )
    (s,) = live_streams(keys.data(SITE, "joint", "0"), payload)
    assert (s.kind, s.owner, s.name, len(s.samples)) == (batches.JOINT, "bed-1", "right_elbow", 2)
    # What the page shows: each stream's newest sample, read without an array per stream.
    (last,) = live_latest(payload)
    assert (last.kind, last.owner, last.name, last.n) == (batches.JOINT, "bed-1", "right_elbow", 2)
    assert last.t_ns == int(s.samples["t_ns"][-1])
    np.testing.assert_array_equal(last.values, s.samples["angles"][-1])  # NaN padding too


def test_angles_in_degrees_with_clinical_names_and_signs() -> None:
    st = ClinicState(site=SITE, config=CONFIG)
    _feed(st, 1.0, flexion_rad=math.radians(87.26), pronation_rad=math.radians(-31.0))
    b = _bed(st.snapshot(now_s=1.05))
    assert [(a["column"], a["deg"]) for a in b["angles"]] == [
        ("right_elbow_flexion_deg", 87.3),
        ("right_forearm_pronation_deg", -31.0),
    ]
    assert b["angles"][0]["label"] == "Right elbow flexion"
    assert (b["angles"][1]["positive"], b["angles"][1]["negative"]) == ("pronation", "supination")
    assert b["data_t_ms"] == (10**18 + 5 * 16_666_667) // 1_000_000
    assert b["status"] == "ok" and b["problems"] == []
    assert column_label("left_knee_flexion_deg") == "Left knee flexion"


def test_a_bed_goes_red_when_its_data_stops_for_stale_s() -> None:
    st = ClinicState(site=SITE, config=CONFIG, stale_s=0.5)
    assert _bed(st.snapshot(now_s=0.0))["status"] == "waiting"
    assert _bed(st.snapshot(now_s=0.0), "bed-2")["status"] == "unassigned"
    _feed(st, 10.0, flexion_rad=0.0, pronation_rad=0.0)
    assert _bed(st.snapshot(now_s=10.4))["status"] == "ok"
    b = _bed(st.snapshot(now_s=10.6))
    assert b["status"] == "alarm"
    assert b["problems"] == [
        "Right upper arm: no data for 0.6 s",
        "Right forearm: no data for 0.6 s",
    ]
    assert b["sensors"][0]["last_seen_s"] == 0.6


def test_a_sensor_sending_less_than_its_rate_is_losing_data() -> None:
    st = ClinicState(site=SITE, config=CONFIG, stale_s=0.5)
    st.on_unit_status(
        UnitStatus(site=SITE, unit="u1", t_host_ns=0, t_us=0, seq=1,
                   fields={"battery": "64", "rate": "60", "mode": "STA"}),
        now_s=0.0,
    )  # fmt: skip
    # 60 samples/s in batches of 15 every 0.25 s for 1.25 s: fine.
    for k in range(6):
        _feed(st, 0.25 * k, n=15)
    b = _bed(st.snapshot(now_s=1.25))
    assert b["status"] == "ok"
    s = b["sensors"][0]
    assert (s["rate_hz"], s["battery_pct"], s["nominal_rate_hz"]) == (60.0, 64, 60.0)
    # Then more than half the samples go missing: within the next second the bed is red.
    for k in range(6, 10):
        _feed(st, 0.25 * k, n=7)
    b = _bed(st.snapshot(now_s=2.25))
    assert b["status"] == "alarm"
    assert b["problems"][0] == "Right upper arm: losing data: 28 of 60 samples/s"


def test_loss_and_units_from_ingest_and_fusion_health() -> None:
    st = ClinicState(site=SITE, config=CONFIG)

    def health(received: int, lost: int) -> IngestHealth:
        sensors = [
            SensorCounters(unit="u1", sensor=0, kind="R", received=received, lost=lost),
            SensorCounters(unit="u9", sensor=0, kind="R", received=received, lost=0),
        ]
        return IngestHealth(
            site=SITE, instance="0", t_ns=0, uptime_s=1.0, datagrams=1, records=1, rejected={},
            oversize_datagrams=0, sensors=sensors,
        )  # fmt: skip

    st.on_health("ingest", "0", health(1000, 0), now_s=1.0)
    st.on_health("ingest", "0", health(1060, 20), now_s=2.0)
    st.on_health(
        "fusion", "0",
        FusionHealth(site=SITE, instance="0", t_ns=0, samples_in=1, samples_out=1, unassigned=5,
                     unassigned_units=["u9", "u7"], resyncs=0, resets=0, late_dropped=0,
                     decode_errors=0, sensors=2),
        now_s=2.0,
    )  # fmt: skip
    snap = st.snapshot(now_s=2.1)
    assert snap["services"] == ["fusion", "ingest"]
    s = _bed(snap)["sensors"][0]
    assert (s["received"], s["lost"], s["loss_pct"]) == (1060, 20, round(100 * 20 / 1080, 2))
    units = {u["unit"]: u for u in snap["units"]}
    assert set(units) == {"u1", "u7", "u9"}
    assert units["u1"]["sensors"][0]["bed"] == "bed-1" and not units["u1"]["unassigned"]
    assert units["u1"]["sensors"][0]["rate_hz"] == 60.0
    assert units["u9"]["unassigned"] and units["u7"]["unassigned"]
    assert st.snapshot(now_s=10.0)["services"] == []  # silent for 3 s: not running


def test_analytics_calibration_and_session_state() -> None:
    st = ClinicState(site=SITE, config=CONFIG)
    st.on_analytics(
        Analytics(site=SITE, bed="bed-1", t_ns=0, joint="right_elbow", motions=[
            MotionAnalytics(column="right_elbow_flexion_deg", min_deg=-3.2, max_deg=141.04,
                            peak_velocity_deg_s=200.0, counts={"flexion_90": 5, "flexion_max": 2}),
        ])
    )  # fmt: skip
    ex = _bed(st.snapshot(now_s=0.0))["exercise"][0]
    assert (ex["rom_deg"], ex["min_deg"], ex["max_deg"]) == (144.2, -3.2, 141.0)
    assert ex["reps"] == [
        {"exercise": "flexions to 90°", "count": 5},
        {"exercise": "full flexions", "count": 2},
    ]
    assert _bed(st.snapshot(now_s=0.0))["calibration"] is None
    st.on_calibration(
        Calibration(site=SITE, bed="bed-1", t_ns=0, ok=False, reason="moving: gyro 0.9 rad/s")
    )
    cal = _bed(st.snapshot(now_s=0.0))["calibration"]
    assert (cal["ok"], cal["reason"]) == (False, "moving: gyro 0.9 rad/s")
    assert _bed(st.snapshot(now_s=0.0))["state"] == "idle"
    st.set_calibrating("bed-1", True)
    assert _bed(st.snapshot(now_s=0.0))["state"] == "calibrating"
    st.set_calibrating("bed-1", False)
    ev = SessionEvent(site=SITE, bed="bed-1", t_ns=0, kind="start", session_id="s-1")
    st.on_event(ev)
    b = _bed(st.snapshot(now_s=0.0))
    assert (b["state"], b["session_id"], b["exercise"]) == ("recording", "s-1", [])
    st.on_open_sessions({"bed-1": None})  # the events are newer than a file scan
    assert _bed(st.snapshot(now_s=0.0))["state"] == "recording"
    st.on_event(ev.model_copy(update={"kind": "stop"}))
    assert _bed(st.snapshot(now_s=0.0))["state"] == "idle"
    # A bed whose start the console did not hear: the recorder's open file says it.
    st.on_open_sessions({"bed-2": "s-9"})
    b2 = _bed(st.snapshot(now_s=0.0), "bed-2")
    assert (b2["state"], b2["session_id"]) == ("recording", "s-9")


def test_calibrated_segments_before_the_console_started_count_as_calibrated() -> None:
    st = ClinicState(site=SITE, config=CONFIG)
    _feed(st, 1.0)
    assert _bed(st.snapshot(now_s=1.0))["calibration"]["ok"] is True


def test_a_new_assignment_keeps_the_history_of_sensors_that_stayed() -> None:
    st = ClinicState(site=SITE, config=CONFIG)
    _feed(st, 1.0, flexion_rad=0.5, pronation_rad=0.0)
    beds = CONFIG.model_dump(mode="json")["beds"]
    beds[0]["sensors"][1]["unit"] = "u2"  # the forearm sensor is swapped
    st.set_config(with_beds(CONFIG, beds=beds))
    b = _bed(st.snapshot(now_s=1.1))
    assert b["sensors"][0]["last_seen_s"] == 0.1 and b["sensors"][1]["last_seen_s"] is None
    assert b["sensors"][1]["unit"] == "u2"
    assert b["angles"][0]["deg"] == round(math.degrees(0.5), 1)


def test_edits_are_validated_like_the_clinic_file() -> None:
    beds = CONFIG.model_dump(mode="json")["beds"]
    beds[0]["sensors"][1]["segment"] = "right_elbo"
    with pytest.raises(ConfigError) as err:
        with_beds(CONFIG, beds=beds)
    assert "beds[0].sensors[1].segment: Value error, unknown segment 'right_elbo'" in str(err.value)
    beds = CONFIG.model_dump(mode="json")["beds"]
    beds[1]["sensors"] = [{"unit": "u1", "sensor": 0, "segment": "left_forearm"}]
    with pytest.raises(ConfigError, match=r"beds\[1\].sensors\[0\]: unit u1 sensor 0 is already"):
        with_beds(CONFIG, beds=beds)
    assert with_patient(CONFIG, bed="bed-2", patient="p-777").bed("bed-2").patient == "p-777"
    with pytest.raises(ConfigError, match=r"beds\.1\.patient|beds\[1\]\.patient"):
        with_patient(CONFIG, bed="bed-2", patient="Jane Doe")
    with pytest.raises(KeyError):
        with_patient(CONFIG, bed="bed-9", patient="p-1")


def test_hostile_live_payloads_are_counted_not_raised() -> None:
    st = ClinicState(site=SITE, config=CONFIG)
    st.on_live(keys.data(SITE, "joint", "0"), b"KS\x01\x10junk", now_s=0.0)
    st.on_live(keys.data(SITE, "joint", "0"), b"", now_s=0.0)
    assert st.decode_errors == 2
    unknown = _bundle((batches.JOINT, "bed-1", "right_elbo", _joint(1, 0, 0.0, 0.0)))
    st.on_live(keys.data(SITE, "joint", "0"), unknown, now_s=0.0)
    assert st.decode_errors == 3 and _bed(st.snapshot(now_s=0.0))["angles"] == []


def _segments(st: ClinicState, now_s: float, t0_ns: int, *, calibrated: bool) -> None:
    seg = _bundle(
        (batches.SEGMENT, "bed-1", "right_upper_arm", _segment(6, t0_ns, calibrated=calibrated)),
        (batches.SEGMENT, "bed-1", "right_forearm", _segment(6, t0_ns, calibrated=calibrated)),
    )
    st.on_live(keys.data(SITE, "segment", "0"), seg, now_s=now_s)


def test_fusions_automatic_calibration_shows_as_calibrating() -> None:
    """Fusion says nothing before an automatic calibration succeeds: the console reads it from
    the live segments' FLAG_CALIBRATED (auto_calibrate on), then the announced calibration
    until the data reaches the session time it applies from."""
    assert CONFIG.auto_calibrate
    st = ClinicState(site=SITE, config=CONFIG, stale_s=0.5)
    t0 = 10**18
    _segments(st, 1.0, t0, calibrated=False)
    b = _bed(st.snapshot(now_s=1.1))
    assert b["state"] == "calibrating" and b["recording"] is False
    assert (b["calibrating"]["trigger"], b["calibrating"]["phase"]) == ("auto", "waiting")
    assert b["calibration"] is None
    # A still patient in an impossible pose: fusion refuses once and keeps looking.
    refusal = Calibration(
        site=SITE, bed="bed-1", t_ns=t0, ok=False, trigger="auto", reason="pose: arm raised"
    )
    st.on_calibration(refusal)
    b = _bed(st.snapshot(now_s=1.1))
    assert b["calibrating"]["text"].endswith("(last try refused: pose: arm raised)")
    assert (b["calibration"]["status"], b["calibration"]["ok"]) == ("refused", False)
    # The pose is found: staged 0.5 s after its window; the data has not got there yet.
    window_end = t0 + 2 * 10**9
    st.on_calibration(
        Calibration(site=SITE, bed="bed-1", t_ns=window_end + 500_000_000, ok=True,
                    trigger="auto", window_start_ns=t0, window_end_ns=window_end)
    )  # fmt: skip
    _segments(st, 1.2, window_end, calibrated=False)
    b = _bed(st.snapshot(now_s=1.25))
    assert b["state"] == "calibrating"
    assert (b["calibrating"]["phase"], b["calibration"]["status"]) == ("applying", "applying")
    assert b["calibration"]["window_s"] == 2.0 and b["calibration"]["reason"] is None
    # The data passes it, calibrated: done.
    _segments(st, 1.9, window_end + 600_000_000, calibrated=True)
    b = _bed(st.snapshot(now_s=2.0))
    assert (b["state"], b["calibrating"], b["calibration"]["status"]) == (
        "idle", None, "calibrated",
    )  # fmt: skip
    assert b["calibration"]["trigger"] == "auto"
    # A new session: fusion drops the calibration and looks again, while recording.
    st.on_event(SessionEvent(site=SITE, bed="bed-1", t_ns=0, kind="start", session_id="s-2"))
    st.on_event(SessionEvent(site=SITE, bed="bed-1", t_ns=0, kind="calibrated", detail="x"))
    _segments(st, 2.5, window_end + 2 * 10**9, calibrated=False)
    b = _bed(st.snapshot(now_s=2.6))
    assert (b["state"], b["recording"], b["session_id"]) == ("calibrating", True, "s-2")
    assert b["calibration"]["status"] == "dropped" and not b["calibration"]["ok"]
    # No data: nothing is being calibrated (and the bed is red instead).
    b = _bed(st.snapshot(now_s=3.5))
    assert (b["state"], b["calibrating"], b["status"]) == ("recording", None, "alarm")


def test_a_calibration_from_the_past_is_applying_until_segments_after_its_announcement() -> None:
    """A requested calibration applies from its window's end, which the data heard has already
    passed (uncalibrated, sent before fusion answered): applying, not dropped, until the next
    segments (the page would take the answer back otherwise)."""
    st = ClinicState(site=SITE, config=CONFIG)
    t0 = 10**18
    _segments(st, 1.0, t0, calibrated=False)  # newest sample t0 + 5 frames
    st.on_calibration(Calibration(site=SITE, bed="bed-1", t_ns=t0 + 16_666_667, ok=True,
                                  window_start_ns=t0 - 2 * 10**9, window_end_ns=t0))  # fmt: skip
    cal = _bed(st.snapshot(now_s=1.05))["calibration"]
    assert (cal["status"], cal["ok"]) == ("applying", True)
    _segments(st, 1.1, t0 + 6 * 16_666_667, calibrated=True)
    cal = _bed(st.snapshot(now_s=1.15))["calibration"]
    assert (cal["status"], cal["ok"]) == ("calibrated", True)
    # Segments after the announcement without the flag: fusion dropped it (a new session).
    _segments(st, 1.2, t0 + 12 * 16_666_667, calibrated=False)
    cal = _bed(st.snapshot(now_s=1.25))["calibration"]
    assert (cal["status"], cal["ok"]) == ("dropped", False)


def test_without_auto_calibration_an_uncalibrated_bed_is_not_calibrating() -> None:
    st = ClinicState(site=SITE, config=CONFIG.model_copy(update={"auto_calibrate": False}))
    _segments(st, 1.0, 10**18, calibrated=False)
    assert _bed(st.snapshot(now_s=1.1))["state"] == "idle"
    st.set_calibrating("bed-1", True)  # the console's own request
    b = _bed(st.snapshot(now_s=1.1))
    assert (b["state"], b["calibrating"]["trigger"]) == ("calibrating", "command")


def test_fusions_reasons_name_segments_and_units_as_staff_read_them() -> None:
    reason = (
        "moved: right_forearm (u1/1): gyro 12.3 °/s > 5.0; "
        "gaps: left_upper_arm (imu-07/0) has a 0.40 s hole (max 0.2 s)"
    )
    assert readable(reason) == (
        "moved: right forearm (unit u1, sensor 1): gyro 12.3 °/s > 5.0; "
        "gaps: left upper arm (unit imu-07, sensor 0) has a 0.40 s hole (max 0.2 s)"
    )
    assert readable(None) is None and readable("pose: arm raised") == "pose: arm raised"


def _quality(grade: str, total: float, still: float, grav: float, func: float | None = None):
    from services.kinematics.quality import JointQuality

    return JointQuality(
        joint="right_elbow", uncertainty_deg=total, grade=grade, stillness_deg=still,
        stillness_margin=0.4, gravity_deg=grav, functional_deg=func,
        functional="none" if func is None else "applied",
        notes=[] if func is not None else ["static calibration only: the rotation about the "
                                           "long axes is not checked"],
    )  # fmt: skip


def test_calibration_quality_per_joint_from_kinematics_before_the_session() -> None:
    """Kinematics' poor warning shows at once (idle, before any session), then its figure from
    the analytics; a new calibration hides the old figure until its own comes."""
    st = ClinicState(site=SITE, config=CONFIG)
    t_cal = 10**18 - 1
    st.on_calibration(Calibration(site=SITE, bed="bed-1", t_ns=t_cal, ok=True, trigger="command"))
    _feed(st, 1.0)
    assert _bed(st.snapshot(now_s=1.0))["calibration_quality"] == []
    forged = SessionEvent(site=SITE, bed="bed-1", t_ns=4, kind="calibration_poor", detail="x: y")
    st.on_event(forged)  # not a joint's sentence: nothing shown (nor kept)
    assert _bed(st.snapshot(now_s=1.0))["calibration_quality"] == []
    poor = _quality("poor", 3.46, 3.2, 1.3)
    st.on_event(
        SessionEvent(
            site=SITE, bed="bed-1", t_ns=5, kind="calibration_poor", detail=poor.sentence()
        )
    )
    b = _bed(st.snapshot(now_s=1.0))
    assert b["state"] == "idle" and not b["recording"]
    (q,) = b["calibration_quality"]
    assert (q["joint"], q["label"], q["grade"], q["uncertainty_deg"]) == (
        "right_elbow", "Right elbow", "poor", 3.46,
    )  # fmt: skip
    assert q["advice"] == "Recalibrate: " + poor.sentence()
    # The analytics at kinematics' next tick carry the figure: its parts give the advice.
    motions = [MotionAnalytics(column="right_elbow_flexion_deg", min_deg=0.0, max_deg=10.0,
                               peak_velocity_deg_s=5.0, counts={})]  # fmt: skip
    st.on_analytics(
        Analytics(site=SITE, bed="bed-1", t_ns=6, joint="right_elbow", motions=motions,
                  calibration_quality=poor.message(calibration_t_ns=t_cal))
    )  # fmt: skip
    (q,) = _bed(st.snapshot(now_s=1.0))["calibration_quality"]
    assert (q["grade"], q["uncertainty_deg"], q["functional"]) == ("poor", 3.46, "none")
    assert q["advice"] == (
        "Recalibrate: the patient moved during the calibration pose (3.2°); hold it still."
    )
    assert q["notes"] == [poor.notes[0]]
    # A new calibration: the old figure is not shown; kinematics' figure of the new one is.
    t_new = t_cal - 10
    st.on_calibration(Calibration(site=SITE, bed="bed-1", t_ns=t_new, ok=True, trigger="auto"))
    assert _bed(st.snapshot(now_s=1.0))["calibration_quality"] == []
    good = _quality("good", 0.42, 0.3, 0.2, 0.19)
    st.on_analytics(
        Analytics(site=SITE, bed="bed-1", t_ns=7, joint="right_elbow", motions=motions,
                  calibration_quality=good.message(calibration_t_ns=t_new))
    )  # fmt: skip
    (q,) = _bed(st.snapshot(now_s=1.0))["calibration_quality"]
    assert (q["grade"], q["uncertainty_deg"], q["advice"], q["notes"]) == ("good", 0.42, None, [])
    # A session start clears the counts, not the calibration's figure.
    st.on_event(SessionEvent(site=SITE, bed="bed-1", t_ns=8, kind="start", session_id="s-2"))
    b = _bed(st.snapshot(now_s=1.0))
    assert b["exercise"] == [] and b["calibration_quality"][0]["grade"] == "good"
    # A later poor warning (a functional change) wins over the older figure until the next one.
    worse = _quality("poor", 2.9, 0.3, 0.2, 2.87)
    st.on_event(
        SessionEvent(
            site=SITE, bed="bed-1", t_ns=9, kind="calibration_poor", detail=worse.sentence()
        )
    )
    (q,) = _bed(st.snapshot(now_s=1.0))["calibration_quality"]
    assert (q["grade"], q["uncertainty_deg"]) == ("poor", 2.9)
    st.on_analytics(
        Analytics(site=SITE, bed="bed-1", t_ns=10, joint="right_elbow", motions=motions,
                  calibration_quality=worse.message(calibration_t_ns=t_new))
    )  # fmt: skip
    (q,) = _bed(st.snapshot(now_s=1.0))["calibration_quality"]
    assert q["advice"] == (
        "Recalibrate: the functional movement gave unclear axes (2.9°); repeat the movement "
        "slowly and fully."
    )


def test_live_bundles_are_read_when_asked_every_sample_counted_the_newest_shown() -> None:
    """The console hears every bundle but reads them when a page asks: what came since the
    last read gives each sensor's rate and last seen from every bundle, and the angles, the
    orientation and the calibration flags from each stream's newest sample."""
    st = ClinicState(site=SITE, config=CONFIG)
    st.on_unit_status(
        UnitStatus(site=SITE, unit="u1", t_host_ns=0, t_us=0, seq=1, fields={"rate": "60"}),
        now_s=0.0,
    )
    t0 = 10**18
    for k in range(9):  # 0.0 .. 1.2 s: 9 bundles of 10 segment samples, angles rising
        seg = _bundle(
            (batches.SEGMENT, "bed-1", "right_upper_arm",
             _segment(10, t0 + k * 10**8, calibrated=k >= 8)),
            (batches.SEGMENT, "bed-1", "right_forearm", _segment(10, t0 + k * 10**8)),
        )  # fmt: skip
        st.on_live(keys.data(SITE, "segment", "0"), seg, now_s=0.15 * k)
        j = _bundle((batches.JOINT, "bed-1", "right_elbow", _joint(4, t0 + k * 10**8, 0.1 * k, 0)))
        st.on_live(keys.data(SITE, "joint", "1"), j, now_s=0.15 * k)
    assert st.live_messages == 18
    b = _bed(st.snapshot(now_s=1.32))
    # Samples of the last second: the bundles at 0.45 .. 1.2 s (6 of them), 10 samples each.
    assert [s["rate_hz"] for s in b["sensors"]] == [60.0, 60.0]
    assert [s["last_seen_s"] for s in b["sensors"]] == [0.12, 0.12]
    assert b["angles"][0]["deg"] == round(math.degrees(0.8), 1)  # the newest bundle's
    assert b["data_t_ms"] == (t0 + 8 * 10**8 + 3 * 16_666_667) // 1_000_000
    assert b["data_age_s"] == 0.12
    assert b["calibration"]["status"] == "calibrated"  # both segments' newest samples say so
    assert b["status"] == "ok" and b["problems"] == []
    # Nothing new: the same rate, half a second later only the bundles after 0.8 s count.
    assert [s["rate_hz"] for s in _bed(st.snapshot(now_s=1.82))["sensors"]] == [30.0, 30.0]


def test_following_the_live_data_again_starts_the_rate_window_again() -> None:
    """While no page is open the console does not listen (services.console.edge.Bus): when it
    listens again, it says nothing of the rate until a full second was heard, and a page waits
    until every sensor was heard since (or `stale_s` passed)."""
    st = ClinicState(site=SITE, config=CONFIG, stale_s=0.5)
    st.on_unit_status(
        UnitStatus(site=SITE, unit="u1", t_host_ns=0, t_us=0, seq=1, fields={"rate": "60"}),
        now_s=0.0,
    )
    for k in range(6):
        _feed(st, 0.25 * k, n=15)
    assert st.live_ready(now_s=1.3)  # followed all along
    st.follow_live(False, now_s=1.3)
    st.follow_live(True, now_s=100.0)
    assert not st.live_ready(now_s=100.0)
    _feed(st, 100.02, n=3)  # one pass of fusion's: 3 samples, far below the rate
    assert st.live_ready(now_s=100.03)
    b = _bed(st.snapshot(now_s=100.03))
    assert b["status"] == "ok" and [s["last_seen_s"] for s in b["sensors"]] == [0.01, 0.01]
    assert b["sensors"][0]["rate_hz"] == 3.0  # shown, not judged: the window is not full
    for k in range(1, 6):
        _feed(st, 100.02 + 0.25 * k, n=5)
    b = _bed(st.snapshot(now_s=101.3))
    assert b["problems"][0] == "Right upper arm: losing data: 20 of 60 samples/s"
    # A sensor not heard since listening began: the page waits stale_s, then it is red.
    st.follow_live(True, now_s=200.0)
    assert not st.live_ready(now_s=200.4) and st.live_ready(now_s=200.5)
    assert _bed(st.snapshot(now_s=200.5))["status"] == "alarm"


def test_a_snapshot_of_some_beds_only() -> None:
    st = ClinicState(site=SITE, config=CONFIG)
    _feed(st, 1.0, flexion_rad=0.5, pronation_rad=0.0)
    assert [b["id"] for b in st.snapshot(now_s=1.0)["beds"]] == ["bed-1", "bed-2"]
    assert [b["id"] for b in st.snapshot(now_s=1.0, beds=("bed-2",))["beds"]] == ["bed-2"]
    one = st.snapshot(now_s=1.0, beds=["bed-1", "bed-9"])
    assert [b["id"] for b in one["beds"]] == ["bed-1"] and one["beds"][0]["angles"][0][
        "deg"
    ] == 28.6
    assert st.snapshot(now_s=1.0, beds=())["beds"] == []
    # A bed not shown: its newest samples wait as bytes, then show as they were.
    _feed(st, 2.0, flexion_rad=1.0, pronation_rad=0.0)
    _feed(st, 2.1, flexion_rad=1.5, pronation_rad=0.0)
    b2 = st.snapshot(now_s=2.2, beds=("bed-2",))
    assert [b["id"] for b in b2["beds"]] == ["bed-2"]
    (b1,) = st.snapshot(now_s=2.2, beds=("bed-1",))["beds"]
    assert b1["angles"][0]["deg"] == round(math.degrees(1.5), 1) and b1["data_age_s"] == 0.1
