"""A session's MCAP metadata says what the site lost while it was open (issue 9: a clinician
reading a report knows the data has holes)."""

from __future__ import annotations

import json

import numpy as np

from recording.format import META_SESSION_END
from recording.reader import open_recording
from schemas import keys
from schemas.batches import IMU
from schemas.config import parse_clinic_config
from schemas.messages import FusionHealth, IngestHealth, KinematicsHealth, SensorCounters
from services.recorder.recorder import Counters, Recorder
from services.recorder.settings import RecorderSettings
from tests.bundles_support import one

SITE = "clinic-a"
T0 = 1_765_000_000_000_000_000
CFG = parse_clinic_config(
    {
        "site": SITE,
        "beds": [
            {
                "id": "bed-1",
                "patient": "p-001",
                "sensors": [{"unit": "u1", "sensor": 0, "segment": "right_forearm"}],
            }
        ],
    }
)


def _ingest(rx_dropped: int, lost: int) -> bytes:
    return IngestHealth(
        site=SITE, instance="0", t_ns=T0, uptime_s=1.0, datagrams=1, records=1, rejected={},
        oversize_datagrams=0, rx_dropped=rx_dropped,
        sensors=[SensorCounters(unit="u1", sensor=0, kind="R", lost=lost)],
    ).to_bytes()  # fmt: skip


def _fusion(queue_dropped: int) -> bytes:
    return FusionHealth(
        site=SITE, instance="0", t_ns=T0, samples_in=1, samples_out=1, unassigned=0, resyncs=0,
        resets=0, late_dropped=0, decode_errors=0, sensors=1, queue_dropped=queue_dropped,
    ).to_bytes()  # fmt: skip


def _kinematics(queue_dropped: int) -> bytes:
    return KinematicsHealth(
        site=SITE, instance="1", t_ns=T0, segments_in=1, angles_out=1, stale_skipped=0,
        decode_errors=0, queue_dropped=queue_dropped,
    ).to_bytes()  # fmt: skip


def test_the_session_end_metadata_counts_what_was_lost_while_it_was_open(tmp_path):
    rec = Recorder(RecorderSettings(site=SITE, data_dir=tmp_path), config=CFG)
    a = IMU.empty(4)
    a["t_host_ns"] = T0 + 1_000_000 * np.arange(4)
    # Before the session: counters already running (not this session's loss).
    health = keys.health(SITE, "ingest", "0")
    rec.handle_bundle("raw", one(IMU, "u1", 0, a), T0)  # opens the session
    rec.handle(health, _ingest(rx_dropped=40, lost=3), T0 + 1)
    rec.handle(keys.health(SITE, "fusion", "0"), _fusion(5), T0 + 2)
    rec.handle(keys.health(SITE, "kinematics", "1"), _kinematics(0), T0 + 3)
    rec.handle_bundle("raw", one(IMU, "u1", 0, a), T0 + 4)
    rec.handle(health, _ingest(rx_dropped=52, lost=10), T0 + 5)
    rec.handle(keys.health(SITE, "fusion", "0"), _fusion(5), T0 + 6)
    rec.handle(keys.health(SITE, "kinematics", "1"), _kinematics(2), T0 + 7)
    rec.queue_dropped = 4  # the edge's queue refused 4 messages meanwhile
    rec.close()
    ((path, _, _),) = rec.closed_files
    loss = json.loads(open_recording(path).metadata[META_SESSION_END]["loss"])
    assert loss == {
        "host_dropped_datagrams/ingest-0": 12,
        "lost_records/u1/0": 7,
        "queue_dropped/kinematics-1": 2,
        "queue_dropped/recorder": 4,
    }  # fusion's 5 were before the session: nothing of it


def test_a_restarted_counter_keeps_what_it_counted_before() -> None:
    c = Counters()
    for v in (10, 15, 3, 8):  # 10 -> 15: +5; restart; 0 -> 8: +8
        c.note("x", v)
    assert c.deltas() == {"x": 13}


def test_the_report_says_the_session_has_holes() -> None:
    from services.report.app import loss_notes

    raw = json.dumps({"host_dropped_datagrams/ingest-0": 12, "queue_dropped/recorder": 4,
                      "lost_records/u1/0": 7})  # fmt: skip
    (note,) = loss_notes(raw)
    assert "12 datagrams the clinic computer dropped" in note
    assert "4 messages a service could not keep up with" in note and "gaps" in note
    assert loss_notes(json.dumps({"lost_records/u1/0": 7})) == []  # in the quality table
    assert loss_notes("") == [] and loss_notes("not json") == []


CFG2 = parse_clinic_config(
    {
        "site": SITE,
        "beds": [
            {
                "id": f"bed-{b}",
                "patient": f"p-00{b}",
                "sensors": [
                    {"unit": f"u{b}", "sensor": 0, "segment": "right_upper_arm"},
                    {"unit": f"u{b}", "sensor": 1, "segment": "right_forearm"},
                ],
            }
            for b in (1, 2)
        ],
    }
)


def _site_ingest(*, t_ns: int, rx_dropped: int, lost: dict[tuple[str, int], int]) -> IngestHealth:
    """Ingest's report of the whole site: both beds' sensors (one of them with two kinds) and
    a sensor no bed claims."""
    sensors = [
        SensorCounters(unit=u, sensor=s, kind=k, received=100 * s + 7, lost=lost.get((u, s), 0))
        for u, s, k in [("u1", 0, "R"), ("u2", 0, "R"), ("u1", 1, "R"), ("u9", 0, "R"),
                        ("u2", 1, "R"), ("u1", 1, "Q")]
    ]  # fmt: skip
    return IngestHealth(
        site=SITE, instance="0", t_ns=t_ns, uptime_s=2.0, datagrams=600, records=1200,
        rejected={"crc": 2}, oversize_datagrams=1, rx_dropped=rx_dropped, sensors=sensors,
    )  # fmt: skip


def test_a_beds_file_holds_only_its_own_sensors_health_and_still_counts_the_loss(tmp_path):
    from schemas.messages import RecorderHealth
    from services.report.app import load_report_data

    rec = Recorder(RecorderSettings(site=SITE, data_dir=tmp_path), config=CFG2)
    a = IMU.empty(4)
    a["t_host_ns"] = T0 + 1_000_000 * np.arange(4)
    for bed in (1, 2):
        rec.handle_bundle("raw", one(IMU, f"u{bed}", 0, a), T0)  # opens both sessions
    first = _site_ingest(t_ns=T0 + 1, rx_dropped=40, lost={("u1", 1): 3, ("u2", 0): 1})
    last = _site_ingest(t_ns=T0 + 5, rx_dropped=52,
                        lost={("u1", 1): 10, ("u2", 0): 1, ("u9", 0): 50})  # fmt: skip
    kin = KinematicsHealth(
        site=SITE, instance="0", t_ns=T0 + 2, segments_in=1, angles_out=1, stale_skipped=0,
        decode_errors=0, queue_dropped=0,
        calibration_grades={"bed-1/right_elbow": "good", "bed-2/right_elbow": "poor",
                            "bed-2/right_shoulder": "fair"},
    )  # fmt: skip
    other = RecorderHealth(  # another recorder worker's report
        site=SITE, instance="1", t_ns=T0 + 3, received=1, unrouted=0, decode_errors=0,
        open_sessions=2, closed_files=0, write_errors=2, queue=0, failing_beds=["bed-2", "bed-7"],
    )  # fmt: skip
    fusion = _fusion(0)
    rec.handle(keys.health(SITE, "ingest", "0"), first.to_bytes(), T0 + 1)
    rec.handle(keys.health(SITE, "kinematics", "0"), kin.to_bytes(), T0 + 2)
    rec.handle(keys.health(SITE, "recorder", "1"), other.to_bytes(), T0 + 3)
    rec.handle(keys.health(SITE, "fusion", "0"), fusion, T0 + 4)
    rec.handle(keys.health(SITE, "ingest", "0"), last.to_bytes(), T0 + 5)
    rec.close()
    files = {p.parent.name: p for p, _, _ in rec.closed_files}
    assert sorted(files) == ["bed-1", "bed-2"]
    for bed, unit in (("bed-1", "u1"), ("bed-2", "u2")):
        rs = open_recording(files[bed])
        got = rs.messages(IngestHealth, leaf="ingest")
        # The same reports (the same model), each listing this bed's sensors only, in the
        # published order; the site-wide totals as published.
        for h, sent in zip(got, (first, last), strict=True):
            want = [c for c in sent.sensors if c.unit == unit]
            assert h.sensors == want and len(want) == (3 if unit == "u1" else 2)
            assert h.model_dump(exclude={"sensors"}) == sent.model_dump(exclude={"sensors"})
        (k,) = rs.messages(KinematicsHealth, leaf="kinematics")
        assert k.calibration_grades == {
            g: v for g, v in kin.calibration_grades.items() if g.startswith(f"{bed}/")
        }
        assert k.model_dump(exclude={"calibration_grades"}) == kin.model_dump(
            exclude={"calibration_grades"}
        )
        (r,) = rs.messages(RecorderHealth, leaf="recorder")
        assert r.failing_beds == ([] if bed == "bed-1" else ["bed-2"])
        # A report with nothing of another bed in it: byte for byte as published.
        fus = [m.data for m in rs.records() if m.topic == keys.health(SITE, "fusion", "0")]
        assert fus == [fusion]
        # The loss: the growth over the session of the host's drops and of this bed's
        # sensors' lost records (u9's 50 are no bed's).
        loss = json.loads(rs.metadata[META_SESSION_END]["loss"])
        if bed == "bed-1":
            assert loss == {"host_dropped_datagrams/ingest-0": 12, "lost_records/u1/1": 7}
            assert rs.summary().loss == {"u1/0": 0, "u1/1": 7}
        else:
            assert loss == {"host_dropped_datagrams/ingest-0": 12}
            assert rs.summary().loss == {"u2/0": 0, "u2/1": 0}
        # The report reads the bed's sensors from it as before.
        report = load_report_data(files[bed])
        assert [(c["unit"], c["sensor"], c["lost"]) for c in report.sensors] == (
            [("u1", 0, 0), ("u1", 1, 10)] if bed == "bed-1" else [("u2", 0, 1), ("u2", 1, 0)]
        )
        assert report.rejected == {"crc": 2}


def test_a_beds_cut_of_a_report_is_the_cut_models_own_bytes() -> None:
    from schemas.messages import RecorderHealth
    from services.recorder.bed_health import BedShare

    ingest = _site_ingest(t_ns=T0, rx_dropped=3, lost={("u1", 1): 2})
    kin = KinematicsHealth(
        site=SITE, instance="0", t_ns=T0, segments_in=1, angles_out=1, stale_skipped=0,
        decode_errors=0, calibration_grades={"bed-1/right_elbow": "good", 'bed-2/"ö"': "poor"},
    )  # fmt: skip
    rh = RecorderHealth(
        site=SITE, instance="1", t_ns=T0, received=1, unrouted=0, decode_errors=0,
        open_sessions=2, closed_files=0, write_errors=2, queue=0, failing_beds=["bed-2"],
    )  # fmt: skip
    sensors = {"bed-1": (("u1", 0), ("u1", 1)), "bed-2": (("u2", 1), ("u2", 0)), "bed-3": ()}
    for msg, field, want in (
        (ingest, "sensors", {
            "bed-1": [c for c in ingest.sensors if c.unit == "u1"],
            "bed-2": [c for c in ingest.sensors if c.unit == "u2"], "bed-3": []}),
        (kin, "calibration_grades", {
            "bed-1": {"bed-1/right_elbow": "good"}, "bed-2": {'bed-2/"ö"': "poor"}, "bed-3": {}}),
        (rh, "failing_beds", {"bed-1": [], "bed-2": None, "bed-3": []}),
    ):  # fmt: skip
        share = BedShare(msg, msg.to_bytes(), sensors=sensors)
        for bed, part in want.items():
            got = share.payload(bed)
            if part is None:  # all of it is this bed's: the payload as published
                assert got is share.raw
                continue
            assert got == msg.model_copy(update={field: part}).to_bytes()
            assert type(msg).model_validate_json(got) == msg.model_copy(update={field: part})
    # Without a clinic configuration a bed's sensors are not known: ingest's report whole.
    share = BedShare(ingest, ingest.to_bytes(), sensors=None)
    assert share.payload("bed-1") is share.raw
