"""The recorder refuses what fails its model or cannot be decoded, counted by reason in its
health, logged at most once per reason per period, never written into a patient's file; the
reader skips (and counts) a recorded message that does not parse (fuzz findings 5 and 6)."""

from __future__ import annotations

import argparse
import logging

from recording.format import json_schema_name
from recording.reader import open_recording
from schemas import keys
from schemas.batches import IMU, JOINT, SEGMENT, encode
from schemas.messages import Analytics, MotionAnalytics
from services.recorder.intake import health_message
from services.recorder.recorder import Recorder
from services.recorder.settings import RecorderSettings
from services.recorder.writer import SessionWriter
from tests.bundles_support import one
from tests.unit.test_recorder_loss import CFG, SITE, T0
from tests.unit.test_recorder_writer import _batch


def _analytics(t_ns: int) -> Analytics:
    m = MotionAnalytics(
        column="right_elbow_flexion_deg", min_deg=2.0, max_deg=91.5, peak_velocity_deg_s=120.0
    )
    return Analytics(site=SITE, bed="bed-1", t_ns=t_ns, joint="right_elbow", motions=[m])


def test_refusals_counted_by_reason_not_recorded_and_logged_once(tmp_path, caplog) -> None:
    clock = [100.0]
    rec = Recorder(
        RecorderSettings(site=SITE, data_dir=tmp_path), config=CFG, mono=lambda: clock[0]
    )
    jkey = keys.bed_joint(SITE, "bed-1", "right_elbow")
    akey = keys.bed_analytics(SITE, "bed-1")
    good = encode(JOINT, _batch(JOINT, 0, 5))
    real = _analytics(T0 + 10).to_bytes()
    rec.handle(jkey, good, T0)
    rec.handle(akey, real, T0)
    caplog.set_level(logging.WARNING, logger="kinestream.recorder")
    for i in range(200):  # JSON that is no Analytics, on the bed's analytics key
        rec.handle(akey, b'{"joint": %d}' % i, T0 + 1)
    for _ in range(30):
        rec.handle(jkey, b"KS\x01\x06garbage", T0 + 1)  # a batch that does not decode
        rec.handle_bundle("raw", b"\x00" * 40, T0 + 1)  # a bundle that does not
        rec.handle_bundle("segment", one(IMU, "bed-1", "right_forearm", _batch(IMU, 0, 2)), T0)
    bad_t = _batch(SEGMENT, 0, 2)
    bad_t["t_ns"] = -5
    rec.handle_bundle("segment", one(SEGMENT, "bed-1", "right_forearm", bad_t), T0 + 2)
    expected = {"batch": 30, "bundle": 30, "kind": 30, "model": 200, "time": 1}
    assert dict(rec.rejected) == expected
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("rejected")]
    assert len(lines) == 5 and "rejected 1 message(s) [model], e.g. on " + akey in lines[0]
    clock[0] += 11.0  # past the period: the sums since each reason's line
    rec.refusals.flush()
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("rejected")]
    assert len(lines) == 9 and "rejected 199 message(s) [model] in the last 11 s" in lines[-1]
    h = health_message(rec, rec.settings, t_ns=T0, queued=0, recovered=0, dropped=0, failures=2)
    assert h.rejected == {**expected, "error": 2}
    rec.close()
    (path,) = [p for p, _, _ in rec.closed_files]
    rs = open_recording(path)
    # Only the real analytics on the analytics topic: nothing from the junk, no other channel.
    assert [r.data for r in rs.records(topic=lambda t: t == akey)] == [real]
    assert [r.data for r in rs.records(topic=lambda t: t == jkey)] == [good]
    assert rs.messages(Analytics, leaf="analytics") == [_analytics(T0 + 10)]


def test_reader_and_report_skip_junk_on_a_models_channel(tmp_path) -> None:
    """A file written before the recorder refused such payloads: junk on the Analytics
    channel is skipped and counted; `kinestream report` works on it."""
    src = tmp_path / "rec.mcap"
    rec = Recorder(RecorderSettings(site=SITE, data_dir=tmp_path / "d"), config=CFG)
    rec.handle(
        keys.bed_joint(SITE, "bed-1", "right_elbow"), encode(JOINT, _batch(JOINT, 0, 50)), T0
    )
    rec.close()
    (recorded,) = [p for p, _, _ in rec.closed_files]
    # Copy it with junk added on the Analytics channel (what the old recorder did).
    akey = keys.bed_analytics(SITE, "bed-1")
    w = SessionWriter(src)
    rs = open_recording(recorded)
    for name, data in rs.metadata.items():
        w.metadata(name, data)
    chans: dict[str, int] = {}
    for r in rs.records():
        if r.topic.startswith("/viewer"):
            continue
        if r.topic not in chans:
            kind = JOINT if r.schema_name.endswith("joint") else None
            chans[r.topic] = (
                w.batch_channel(r.topic, kind)
                if kind is not None
                else w.json_channel(r.topic, None, None)
            )
        w.write(r.topic, chans[r.topic], log_time=r.log_time, publish_time=r.publish_time,
                data=r.data)  # fmt: skip
    cid = w.json_channel(akey, json_schema_name(Analytics), Analytics.model_json_schema())
    real = _analytics(T0 + 10)
    for data in (real.to_bytes(), b'{"joint": 7}', b"\xff not json"):
        w.write(akey, cid, log_time=T0 + 10, publish_time=T0 + 10, data=data)
    w.close()
    rs = open_recording(src)
    assert rs.messages(Analytics, leaf="analytics") == [real]
    assert dict(rs.skipped) == {akey: 2}
    from services.report.app import run

    out = tmp_path / "report"
    assert run(argparse.Namespace(recordings=[str(src)], out=str(out))) == 0
    assert any(p.suffix == ".html" for p in out.iterdir())
