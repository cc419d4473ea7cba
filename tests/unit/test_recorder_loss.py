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
