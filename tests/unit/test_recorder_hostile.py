"""Nothing a publisher puts on the bus stops the recorder (issue 11, findings 1, 2, 3, 6)."""

from __future__ import annotations

import json

import numpy as np

from recording.format import BATCH_ENCODING
from recording.reader import open_recording
from schemas import keys
from schemas.batches import IMU, JOINT
from schemas.config import parse_clinic_config
from schemas.messages import SessionCommand
from services.recorder.recorder import Recorder
from services.recorder.settings import RecorderSettings
from tests.bundles_support import one
from tests.unit.test_recorder_loss import CFG, SITE, T0


def _imu(i0: int, n: int, *, t0: int = T0) -> np.ndarray:
    a = IMU.empty(n)
    a["t_host_ns"] = t0 + (i0 + np.arange(n)) * 8_333_333
    a["seq"] = i0 + np.arange(n)
    a["acc"] = (0.0, 0.0, 9.81)
    return a


def test_hostile_messages_are_refused_and_good_data_is_recorded(tmp_path):
    clock = [100.0]
    rec = Recorder(
        RecorderSettings(site=SITE, data_dir=tmp_path, max_sessions=4),
        config=CFG,
        mono=lambda: clock[0],
    )
    good = [_imu(0, 4), _imu(4, 4), _imu(8, 4)]
    rec.handle_bundle("raw", one(IMU, "u1", 0, good[0]), T0)
    sid = rec.sessions["bed-1"].session_id
    start = SessionCommand(action="start", session_id=sid).to_bytes()
    hostile = [
        # finding 2: bed ids the key grammar refuses, on every bed leaf
        ("kinestream/clinic-a/bed/a.b/command", b'{"action":"start"}'),
        ("kinestream/clinic-a/bed/../command", b'{"action":"start"}'),
        (f"kinestream/clinic-a/bed/{'x' * 70}/command", b'{"action":"start"}'),
        # finding 1: times MCAP cannot hold, in batches and JSON
        ("raw", one(IMU, "u1", 0, _imu(100, 2, t0=-(2**62)))),
        (keys.health(SITE, "ingest", "0"), json.dumps({"t_ns": 2**70}).encode()),
        (keys.bed_event(SITE, "bed-1"), json.dumps({"t_ns": -5, "kind": "x"}).encode()),
        # finding 6: forged beds (well-formed ids) open no files
        *[(keys.session_command(SITE, f"forged-{i}"), start) for i in range(20)],
        ("joint", one(JOINT, "forged-1", "right_elbow", JOINT.empty(3))),
        # garbage of every shape
        ("raw", b"\x00" * 40),
        ("segment", b"KS\x01\x10\xff\xff\xff\xff"),
        (keys.bed_calibration(SITE, "bed-1"), b"not json"),
    ]
    for key, payload in hostile:
        if key in ("raw", "segment", "joint"):
            rec.handle_bundle(key, payload, T0 + 1)
        else:
            rec.handle(key, payload, T0 + 1)
    rec.handle_bundle("raw", one(IMU, "u1", 0, good[1]), T0 + 2)
    rec.handle(keys.session_command(SITE, "bed-1"), b'{"action":"stop"}', T0 + 3)
    clock[0] += 10.0  # past the summary grace: the session closes
    rec.tick()
    assert rec.sessions == {} and len(rec.closed_files) == 1
    # finding 3: a start naming that recorded session: a new file, the old one kept whole
    rec.handle(keys.session_command(SITE, "bed-1"), start, T0 + 3)
    rec.handle_bundle("raw", one(IMU, "u1", 0, good[2]), T0 + 4)
    rec.close()
    assert rec.errors == [] and rec.refused_sessions == 0 and rec.bad_times == 1
    assert list(rec.sessions) == []
    files = sorted(p for p, _, _ in rec.closed_files)
    assert all(p.parent.name == "bed-1" for p in files) and len(files) == 2
    topic = keys.unit_imu(SITE, "u1", 0)
    got = []
    for p in files:
        rs = open_recording(p)
        assert not rs.torn
        for r in rs.records(topic=lambda t: t == topic):
            if r.encoding == BATCH_ENCODING:
                got.append(np.frombuffer(r.data[8:], dtype=IMU.dtype))
    seq = np.concatenate(got)["seq"]
    # every good sample, once; the one with impossible times recorded under its receive time
    assert sorted(seq.tolist()) == [*range(12), 100, 101]
    assert len({p.stem for p in files}) == 2 and sid in {p.stem for p in files}


def test_open_sessions_are_bounded(tmp_path):
    cfg = parse_clinic_config(
        {
            "site": SITE,
            "beds": [
                {"id": f"bed-{b}", "patient": f"p-{b}",
                 "sensors": [{"unit": f"u{b}", "sensor": 0, "segment": "right_forearm"}]}
                for b in range(5)
            ],
        }
    )  # fmt: skip
    rec = Recorder(RecorderSettings(site=SITE, data_dir=tmp_path, max_sessions=3), config=cfg)
    for b in range(5):
        rec.handle_bundle("raw", one(IMU, f"u{b}", 0, _imu(0, 2)), T0)
    assert sorted(rec.sessions) == ["bed-0", "bed-1", "bed-2"] and rec.refused_sessions == 2
    rec.close()


def test_a_damaged_bundle_of_known_streams_is_refused_whole(tmp_path):
    """The hot path (streams cached by their bytes) checks a bundle whole as the general path
    does: a damaged one records nothing; a stream no bed claims is counted every time."""
    from tests.bundles_support import bundle

    rec = Recorder(RecorderSettings(site=SITE, data_dir=tmp_path), config=CFG)
    sent = []
    for i in range(4):  # the first opens the session and caches; the others take the hot path
        a = _imu(4 * i, 4)
        sent.append(a)
        rec.handle_bundle("raw", bundle([(IMU, "u1", 0, a), (IMU, "u9", 0, _imu(0, 2))]), T0)
    assert rec.unrouted == 4 and rec.decode_errors == 0
    good = bundle([(IMU, "u1", 0, _imu(100, 4)), (IMU, "u9", 0, _imu(0, 2))])
    for damaged in (good[:-1], good + b"\x00", good[:4] + b"\x03" + good[5:]):
        rec.handle_bundle("raw", damaged, T0)
    assert rec.rejected["bundle"] == 3 and rec.decode_errors == 3 and rec.unrouted == 4
    rec.close()
    ((path, _, _),) = rec.closed_files
    topic = keys.unit_imu(SITE, "u1", 0)
    got = [np.frombuffer(r.data[8:], dtype=IMU.dtype)
           for r in open_recording(path).records(topic=lambda t: t == topic)
           if r.encoding == BATCH_ENCODING]  # fmt: skip
    assert np.concatenate(got).tobytes() == np.concatenate(sent).tobytes()
