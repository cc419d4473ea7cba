"""Recorder core + MCAP writer + reader: lossless channels, metadata, time-based chunks,
torn files and recovery, unwritable directory and full disk."""

from __future__ import annotations

import errno
import io
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from recording.format import BATCH_ENCODING, META_ASSIGNMENT, META_SESSION, META_SESSION_END
from recording.reader import RecordedSession, RecordingError, open_recording, scan
from schemas import keys
from schemas.batches import HEADER_SIZE, IMU, JOINT, SEGMENT, BatchKind, encode
from schemas.config import parse_clinic_config
from schemas.messages import (
    Analytics,
    Calibration,
    IngestHealth,
    MotionAnalytics,
    SensorCounters,
    SessionCommand,
    SessionEvent,
    SessionSummary,
)
from services.recorder import recorder as recorder_mod
from services.recorder.recorder import Recorder
from services.recorder.recover import recover
from services.recorder.settings import RecorderSettings
from services.recorder.writer import SessionWriteError, SessionWriter
from tests.bundles_support import bundle, one

SITE = "clinic-a"
T0 = 1_765_000_000_000_000_000
DT = 8_333_333  # 120 Hz
CFG = parse_clinic_config(
    {
        "site": SITE,
        "beds": [
            {
                "id": "bed-1",
                "patient": "p-001",
                "sensors": [
                    {
                        "unit": "u1",
                        "sensor": 0,
                        "segment": "right_upper_arm",
                        "mount_deg": [0, 5, 0],
                    },
                    {"unit": "u1", "sensor": 1, "segment": "right_forearm"},
                ],
            },
            {
                "id": "bed-2",
                "patient": "p-002",
                "sensors": [{"unit": "u2", "sensor": 0, "segment": "left_forearm"}],
            },
        ],
    }
)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _batch(kind: BatchKind, i0: int, n: int, *, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed + i0)
    a = kind.empty(n)
    t = T0 + (i0 + np.arange(n, dtype=np.int64)) * DT
    if kind is IMU:
        a["t_us"] = (i0 + np.arange(n)) * 8333
        a["t_host_ns"] = t + 1_000_000
        a["seq"] = i0 + np.arange(n)
        a["acc"] = rng.normal(size=(n, 3))
        a["gyr"] = rng.normal(size=(n, 3))
        a["mag"] = rng.normal(scale=30, size=(n, 3))
    elif kind is SEGMENT:
        a["t_ns"] = t
        q = rng.normal(size=(n, 4))
        a["quat"] = q / np.linalg.norm(q, axis=1, keepdims=True)
    elif kind is JOINT:
        a["t_ns"] = t
        a["angles"] = rng.normal(size=(n, 3))
        a["angles"][:, 2] = np.nan
    return a


def _recorder(tmp_path: Path, clock: Clock | None = None, **kw) -> Recorder:
    st = RecorderSettings(site=SITE, data_dir=tmp_path, **kw)
    return Recorder(st, config=CFG, mono=clock or Clock())


def _streams() -> dict[str, tuple[BatchKind, str]]:
    return {
        keys.unit_imu(SITE, "u1", 0): (IMU, "bed-1"),
        keys.unit_imu(SITE, "u1", 1): (IMU, "bed-1"),
        keys.bed_segment(SITE, "bed-1", "right_upper_arm"): (SEGMENT, "bed-1"),
        keys.bed_segment(SITE, "bed-1", "right_forearm"): (SEGMENT, "bed-1"),
        keys.bed_joint(SITE, "bed-1", "right_elbow"): (JOINT, "bed-1"),
        keys.unit_imu(SITE, "u2", 0): (IMU, "bed-2"),
        keys.bed_segment(SITE, "bed-2", "left_forearm"): (SEGMENT, "bed-2"),
    }


def _feed(rec: Recorder, *, batches: int = 12, n: int = 4, clock: Clock | None = None):
    """Publish-like feed; returns topic -> payload list in send order."""
    sent: dict[str, list[bytes]] = {}
    for b in range(batches):
        for key, (kind, _) in _streams().items():
            payload = encode(kind, _batch(kind, b * n, n, seed=hash(key) % 1000))
            rec.handle(key, payload, T0 + b * n * DT + 2_000_000)
            sent.setdefault(key, []).append(payload)
        if clock is not None:
            clock.t += n * DT * 1e-9
    return sent


def _batch_payloads(rs: RecordedSession) -> dict[str, list[bytes]]:
    """A recording's batch messages per topic, in order."""
    got: dict[str, list[bytes]] = {}
    for r in rs.records():
        if r.encoding == BATCH_ENCODING:
            got.setdefault(r.topic, []).append(r.data)
    return got


def _files(rec: Recorder) -> dict[str, Path]:
    return {p.parent.name: p for p, _, _ in rec.closed_files}


def test_every_batch_is_recorded_unchanged_in_order_one_file_per_bed(tmp_path):
    rec = _recorder(tmp_path)
    sent = _feed(rec)
    cal = Calibration(site=SITE, bed="bed-1", t_ns=T0 + 5, ok=True, reference="right_forearm")
    rec.handle(keys.bed_calibration(SITE, "bed-1"), cal.to_bytes(), T0 + 6)
    health = IngestHealth(
        site=SITE,
        instance="0",
        t_ns=T0 + 7,
        uptime_s=1.0,
        datagrams=10,
        records=40,
        rejected={},
        oversize_datagrams=0,
        sensors=[SensorCounters(unit="u1", sensor=0, kind="R", lost=3)],
    )
    rec.handle(keys.health(SITE, "ingest", "0"), health.to_bytes(), T0 + 8)
    rec.handle(keys.unit_imu(SITE, "u9", 0), encode(IMU, _batch(IMU, 0, 2)), T0)  # unassigned
    rec.close()
    assert rec.errors == [] and rec.unrouted == 1
    files = _files(rec)
    assert sorted(files) == ["bed-1", "bed-2"]
    for bed, path in files.items():
        assert path.parent.parent.name == SITE and path.suffix == ".mcap"
        rs = open_recording(path)
        assert not rs.torn
        got = _batch_payloads(rs)
        want = {k: v for k, v in sent.items() if _streams()[k][1] == bed}
        # Every sample, byte for byte, in order, and nothing of the other bed; a topic's
        # samples of one chunk are written as one message, so fewer messages than were sent.
        assert {k: _records(v) for k, v in got.items()} == {k: _records(v) for k, v in want.items()}
        assert all(len(got[k]) < len(want[k]) for k in want)
        meta = rs.metadata[META_SESSION]
        assert (meta["site"], meta["bed"], meta["session_id"]) == (SITE, bed, path.stem)
        assert meta["patient"] == CFG.bed(bed).patient and meta["software_version"]
        rates = json.loads(meta["sample_rates"])
        assert rates[keys.unit_imu(SITE, "u1" if bed == "bed-1" else "u2", 0)] == pytest.approx(
            120.0, rel=1e-3
        )
        sensors = json.loads(rs.metadata[META_ASSIGNMENT]["sensors"])
        assert [(s["unit"], s["sensor"], s["segment"]) for s in sensors] == [
            (s.unit, s.sensor, s.segment) for s in CFG.bed(bed).sensors
        ]
        assert rs.metadata[META_SESSION_END]["reason"] == "shutdown"
        # health goes to every active session
        hs = rs.messages(IngestHealth, leaf="ingest")
        assert [h.t_ns for h in hs] == [T0 + 7]
        summary = rs.summary()
        assert summary is not None and summary.session_id == path.stem
        assert summary.samples[keys.unit_imu(SITE, "u2", 0)] if bed == "bed-2" else True
    rs1 = open_recording(files["bed-1"])
    assert rs1.calibrations() == [cal]
    s1 = rs1.summary()
    assert s1.calibration == cal and s1.loss == {"u1/0": 0}
    assert s1.samples[keys.unit_imu(SITE, "u1", 0)] == 12 * 4
    assert open_recording(files["bed-2"]).calibrations() == []
    # batches() and joint_angles() give the samples back
    arrs = rs1.batch_arrays(JOINT)
    joint_key = keys.bed_joint(SITE, "bed-1", "right_elbow")
    want = np.concatenate([np.frombuffer(p[8:], dtype=JOINT.dtype) for p in sent[joint_key]])
    np.testing.assert_array_equal(arrs[joint_key]["angles"][:, :2], want["angles"][:, :2])
    t, cols = rs1.joint_angles()
    np.testing.assert_array_equal(t, want["t_ns"])
    assert sorted(cols) == ["right_elbow_flexion_deg", "right_forearm_pronation_deg"]
    np.testing.assert_allclose(
        cols["right_forearm_pronation_deg"], np.degrees(want["angles"][:, 1])
    )
    assert [t for t, _ in rs1.batches(SEGMENT, leaf="right_forearm")][:1] == [
        keys.bed_segment(SITE, "bed-1", "right_forearm")
    ]


_STAGE_OF = {IMU: "raw", SEGMENT: "segment", JOINT: "joint"}


def _records(payloads: list[bytes]) -> bytes:
    """The samples of a topic's batch payloads, joined (their headers dropped)."""
    return b"".join(p[HEADER_SIZE:] for p in payloads)


def _feed_bundles(rec: Recorder, *, batches: int = 12, n: int = 4) -> dict[str, list[bytes]]:
    """`_feed`'s streams and samples as the services publish them: per batch round one bundle
    per stage (`keys.data`), every stream of that stage in it; returns topic -> the batch
    payloads the recorder should file."""
    sent: dict[str, list[bytes]] = {}
    for b in range(batches):
        by_stage: dict[str, list] = {}
        for key, (kind, _) in _streams().items():
            arr = _batch(kind, b * n, n, seed=hash(key) % 1000)
            p = keys.parse(key)
            owner = p.get("unit") or p["bed"]
            name = p.get("sensor") or p["name"]
            by_stage.setdefault(_STAGE_OF[kind], []).append((kind, owner, name, arr))
            sent.setdefault(key, []).append(encode(kind, arr))
        for stage, streams in by_stage.items():
            rec.handle_bundle(stage, bundle(streams), T0 + b * n * DT + 2_000_000)
    return sent


def test_bundles_are_recorded_as_one_batch_per_stream_on_its_own_topic(tmp_path):
    """The live data arrives as bundles; each stream is filed exactly as a batch of its own
    would have been: the same topics and bytes as `_feed`'s per-stream messages."""
    rec = _recorder(tmp_path)
    sent = _feed_bundles(rec)
    assert len(sent) == len(_streams())
    # Nothing of these is recorded, each counted once.
    rec.handle_bundle("raw", one(IMU, "u9", 0, _batch(IMU, 0, 2)), T0)  # unassigned unit
    rec.handle_bundle("raw", one(IMU, "u1", 0, _batch(IMU, 0, 2))[:-1], T0)  # truncated
    rec.handle_bundle("joint", one(SEGMENT, "bed-1", "right_elbow", _batch(SEGMENT, 0, 2)), T0)
    rec.handle_bundle("raw", one(SEGMENT, "u1", 0, _batch(SEGMENT, 0, 2)), T0)  # no raw kind
    assert (rec.unrouted, rec.decode_errors) == (1, 3)
    rec.close()
    assert rec.errors == []
    files = _files(rec)
    assert sorted(files) == ["bed-1", "bed-2"]
    for bed, path in files.items():
        rs = open_recording(path)
        got = _batch_payloads(rs)
        want = {k: v for k, v in sent.items() if _streams()[k][1] == bed}
        # Every stream's samples, byte for byte, in order, on its own topic (however the
        # recorder groups them into messages).
        assert {k: _records(v) for k, v in got.items()} == {k: _records(v) for k, v in want.items()}
        summary = rs.summary()
        assert summary is not None
        for k in want:
            assert summary.samples[k] == 12 * 4, k
    # The same data fed as single batches gives the same recording.
    plain = _recorder(tmp_path / "plain")
    assert _feed(plain) == sent
    plain.close()
    for bed, path in _files(plain).items():
        a = [
            (r.topic, r.data)
            for r in open_recording(path).records()
            if r.encoding == BATCH_ENCODING
        ]
        b = [
            (r.topic, r.data)
            for r in open_recording(files[bed]).records()
            if r.encoding == BATCH_ENCODING
        ]
        assert a == b, bed


def test_chunks_reach_the_disk_within_the_chunk_period(tmp_path):
    clock = Clock()
    rec = _recorder(tmp_path, clock, chunk_period_s=0.5, viewer_channels=False)
    key = keys.unit_imu(SITE, "u1", 0)
    rec.handle(key, encode(IMU, _batch(IMU, 0, 10)), T0)
    path = next((tmp_path / SITE / "bed-1").glob("*.mcap"))
    on_disk = lambda: sum(1 for _, ch, _ in scan(path) if ch.message_encoding == BATCH_ENCODING)  # noqa: E731
    rec.tick()
    assert on_disk() == 0  # still in the open chunk, in memory
    clock.t += 0.49
    rec.tick()
    assert on_disk() == 0
    clock.t += 0.02
    rec.tick()
    assert on_disk() == 1  # the chunk was closed and written: a kill -9 now loses nothing
    rs = open_recording(path)
    assert rs.torn  # no footer yet
    assert rs.metadata[META_SESSION]["bed"] == "bed-1"
    rec.close()
    assert not open_recording(path).torn


def _torn_copy(tmp_path: Path, clock: Clock) -> tuple[Path, dict[str, list[bytes]], int]:
    """A session flushed every batch, copied before close (no footer) and cut inside its last
    chunk. Returns the copy, what was sent, and the messages in whole chunks."""
    rec = _recorder(
        tmp_path / "rec", clock, chunk_period_s=0.1, viewer_rate_hz=0, viewer_period_s=0
    )
    sent: dict[str, list[bytes]] = {}
    key = keys.bed_joint(SITE, "bed-1", "right_elbow")
    sizes = []
    src = None
    for b in range(10):
        payload = encode(JOINT, _batch(JOINT, b * 5, 5))
        rec.handle(key, payload, T0 + b)
        sent.setdefault(key, []).append(payload)
        clock.t += 0.2
        rec.tick()
        src = next((tmp_path / "rec" / SITE / "bed-1").glob("*.mcap"))
        sizes.append(src.stat().st_size)
    data = src.read_bytes()
    rec.close()
    cut = sizes[-2] + (sizes[-1] - sizes[-2]) // 2  # inside the last chunk
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[:cut])
    return torn, sent, 9


def test_reader_and_recover_handle_a_torn_file(tmp_path):
    clock = Clock()
    torn, sent, whole = _torn_copy(tmp_path, clock)
    key = keys.bed_joint(SITE, "bed-1", "right_elbow")
    rs = open_recording(torn)
    assert rs.torn and rs.error
    got = [r.data for r in rs.records(topic=lambda t: t == key)]
    assert got == sent[key][:whole]
    out = tmp_path / "whole.mcap"
    stats = recover(torn, out)
    assert stats.torn and stats.good_bytes < torn.stat().st_size
    # every message of the whole chunks: 9 batches + 9 x 5 JointState viewer messages
    assert stats.per_topic[key] == whole and stats.per_topic["/viewer/joint/right_elbow"] == 45
    assert stats.per_topic[keys.bed_event(SITE, "bed-1")] == 1  # the recorder's start event
    assert stats.metadata == 2  # session + assignment
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == stats.messages
    rs2 = open_recording(out)
    assert not rs2.torn
    assert [r.data for r in rs2.records(topic=lambda t: t == key)] == sent[key][:whole]
    assert rs2.metadata[META_SESSION]["bed"] == "bed-1"


def test_recover_cli_rewrites_in_place_and_keeps_the_original(tmp_path, capsys):
    from services.cli import main

    clock = Clock()
    torn, _, whole = _torn_copy(tmp_path, clock)
    original = torn.read_bytes()
    assert main(["recover", str(torn)]) == 0
    out = capsys.readouterr().out
    # the whole chunks: 9 batches, 45 JointState viewer messages and the start event
    assert f"recovered {whole + 45 + 1} messages" in out and "torn tail" in out
    assert (tmp_path / "torn.mcap.torn").read_bytes() == original
    assert not open_recording(torn).torn
    assert main(["recover", str(torn)]) == 0
    assert "nothing to recover" in capsys.readouterr().out


def test_the_sweep_recovers_only_torn_files_nobody_writes(tmp_path):
    import fcntl
    import os
    import shutil

    from services.recorder.recover import is_complete, sweep

    clock = Clock()
    torn, sent, whole = _torn_copy(tmp_path, clock)
    bed = tmp_path / "site" / "bed-1"
    bed.mkdir(parents=True)
    old, fresh, live = (bed / f"{n}.mcap" for n in ("old", "fresh", "live"))
    for p in (old, fresh, live):
        shutil.copy(torn, p)
    complete = next((tmp_path / "rec" / SITE / "bed-1").glob("*.mcap"))  # closed normally
    shutil.copy(complete, bed / "whole.mcap")
    now = 1_000_000.0
    for p in (old, live, bed / "whole.mcap"):
        os.utime(p, (now - 60, now - 60))
    os.utime(fresh, (now - 2, now - 2))  # changed 2 s ago: maybe still being written
    junk = bed / "bad.mcap"  # not MCAP at all: logged, left alone, the sweep goes on
    junk.write_bytes(b"not an mcap file at all" * 10)
    os.utime(junk, (now - 60, now - 60))
    assert is_complete(bed / "whole.mcap") and not is_complete(old)
    key = keys.bed_joint(SITE, "bed-1", "right_elbow")
    with open(live, "ab") as writer:  # a live recorder holds its file locked
        fcntl.flock(writer.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        done = sweep([bed], older_than_s=10.0, now=now)
        assert [p for p, _ in done] == [old]
        assert done[0][1].torn and done[0][1].per_topic[key] == whole
        assert is_complete(old) and (bed / "old.mcap.torn").read_bytes() == torn.read_bytes()
        got = [r.data for r in open_recording(old).records(topic=lambda t: t == key)]
        assert got == sent[key][:whole]
        assert not is_complete(fresh) and not is_complete(live)
        assert sweep([bed], older_than_s=10.0, now=now) == []  # the rest: live or fresh
    assert junk.read_bytes().startswith(b"not an mcap") and not list(bed.glob("*.recovering"))
    # The writer gone (its lock with it) and the fresh file quiet for long enough:
    known: dict = {}
    assert [p for p, _ in sweep([bed], older_than_s=10.0, now=now + 60, known=known)] == [
        fresh,
        live,
    ]
    assert {junk, fresh, live, bed / "whole.mcap"} <= set(known)  # judged: not read again
    assert is_complete(fresh) and is_complete(live)


def test_not_an_mcap_file_is_a_clear_error(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello world, not mcap")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        open_recording(p)
    with pytest.raises(RecordingError, match="cannot open"):
        open_recording(tmp_path / "missing.mcap")


def test_unwritable_bed_directory_is_a_clear_error_other_beds_keep_recording(tmp_path, caplog):
    (tmp_path / SITE).mkdir()
    (tmp_path / SITE / "bed-2").write_text("a file where the directory should be")
    rec = _recorder(tmp_path)
    sent = _feed(rec, batches=3)
    rec.close()
    assert len(rec.errors) == 1
    assert str(tmp_path / SITE / "bed-2") in rec.errors[0]
    assert "bed-2" in caplog.text and str(tmp_path / SITE / "bed-2") in caplog.text
    files = _files(rec)
    assert list(files) == ["bed-1"]
    rs = open_recording(files["bed-1"])
    key = keys.bed_joint(SITE, "bed-1", "right_elbow")
    assert _records([r.data for r in rs.records(topic=lambda t: t == key)]) == _records(sent[key])


class _Disk(io.RawIOBase):
    """A file that fills up after `budget` bytes, like a disk that runs full."""

    def __init__(self, budget: int) -> None:
        self.budget, self.data = budget, bytearray()

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = 0) -> int:  # tell() only: an append-only file
        assert (offset, whence) in ((0, 1), (len(self.data), 0))
        return len(self.data)

    def tell(self) -> int:
        return len(self.data)

    def write(self, b) -> int:
        if len(self.data) + len(b) > self.budget:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.data += bytes(b)
        return len(b)


def test_full_disk_names_the_file(tmp_path):
    path = tmp_path / "s.mcap"
    with pytest.raises(SessionWriteError) as err:  # /dev/full: no space from the first byte
        SessionWriter(path, opener=lambda p: open("/dev/full", "wb", buffering=1 << 16))  # noqa: SIM115
    assert str(path) in str(err.value) and "No space left on device" in str(err.value)
    w = SessionWriter(path, opener=lambda p: io.BufferedWriter(_Disk(4000), buffer_size=256))
    cid = w.batch_channel("k", JOINT)
    for i in range(100):
        w.write("k", cid, log_time=i, publish_time=i, data=encode(JOINT, _batch(JOINT, i, 3)))
    with pytest.raises(SessionWriteError) as err:
        w.flush()
    assert str(path) in str(err.value) and "No space left on device" in str(err.value)
    assert w.failed
    w.write("k", cid, log_time=2, publish_time=2, data=b"ignored")  # no raise once failed
    w.close()


def test_full_disk_on_one_bed_does_not_stop_the_other(tmp_path, monkeypatch):
    real = recorder_mod.SessionWriter

    def factory(path, **kw):
        if "bed-2" in str(path):
            kw["opener"] = lambda p: io.BufferedWriter(_Disk(3000), buffer_size=256)
        return real(path, **kw)

    monkeypatch.setattr(recorder_mod, "SessionWriter", factory)
    clock = Clock()
    rec = _recorder(tmp_path, clock, chunk_period_s=0.1)
    sent = _feed(rec, batches=6, clock=clock)
    for _ in range(3):
        clock.t += 0.2
        rec.tick()
    rec.close()
    assert rec.errors and all("bed-2" in e and "No space left on device" in e for e in rec.errors)
    files = _files(rec)
    assert list(files) == ["bed-1"]
    rs = open_recording(files["bed-1"])
    key = keys.unit_imu(SITE, "u1", 1)
    assert _records([r.data for r in rs.records(topic=lambda t: t == key)]) == _records(sent[key])


def test_stop_command_then_this_sessions_summary_closes_it(tmp_path):
    clock = Clock()
    rec = _recorder(tmp_path, clock)
    published: list[tuple[str, bytes]] = []
    rec.publish = lambda k, p: published.append((k, p))
    key = keys.bed_joint(SITE, "bed-1", "right_elbow")
    rec.handle(key, encode(JOINT, _batch(JOINT, 0, 5)), T0)
    sid = rec.manager.active("bed-1")
    assert published[0][0] == keys.bed_event(SITE, "bed-1")
    start = SessionEvent.model_validate_json(published[0][1])
    assert (start.kind, start.session_id) == ("start", sid)
    rec.handle(keys.session_command(SITE, "bed-1"), SessionCommand(action="stop").to_bytes(), T0)
    rec.handle(key, encode(JOINT, _batch(JOINT, 5, 5)), T0)  # tail: still in this session
    an = Analytics(
        site=SITE,
        bed="bed-1",
        t_ns=T0 + 9,
        joint="right_elbow",
        motions=[
            MotionAnalytics(
                column="right_elbow_flexion_deg", min_deg=0, max_deg=91, peak_velocity_deg_s=120
            )
        ],
    )
    common = dict(site=SITE, bed="bed-1", patient="p-001", t_start_ns=T0, t_end_ns=T0 + 10)
    other = SessionSummary(session_id="someone-else", samples={}, **common)
    rec.handle(keys.bed_summary(SITE, "bed-1"), other.to_bytes(), T0 + 10)
    assert rec.manager.active("bed-1") == sid  # another session's summary: only recorded
    summ = SessionSummary(session_id=sid, samples={key: 10}, analytics=[an], **common)
    rec.handle(keys.bed_summary(SITE, "bed-1"), summ.to_bytes(), T0 + 10)
    assert rec.manager.active("bed-1") is None
    clock.t += 1.0
    rec.handle(key, encode(JOINT, _batch(JOINT, 10, 5)), T0)  # held: not a new session
    rec.close()
    files = [p for p, _, _ in rec.closed_files]
    assert len(files) == 1
    rs = open_recording(files[0])
    assert rs.summary() == summ
    assert rs.messages(SessionSummary, leaf="summary") == [other, summ]
    assert rs.metadata[META_SESSION_END]["summary_source"] == "kinematics"
    assert rs.metadata[META_SESSION_END]["reason"] == "stop"
    assert len(rs.batch_arrays(JOINT)[key]) == 10
    assert [c.action for c in rs.messages(SessionCommand, leaf="command")] == ["stop"]
    events = rs.messages(SessionEvent, leaf="event")
    assert [(e.kind, e.session_id) for e in events] == [("start", sid), ("stop", sid)]
    # published: start and stop events; no summary (this session had one)
    assert [k.rsplit("/", 1)[-1] for k, _ in published] == ["event", "event"]


def test_the_recorders_own_summary_is_written_and_published(tmp_path):
    rec = _recorder(tmp_path)
    published: list[tuple[str, bytes]] = []
    rec.publish = lambda k, p: published.append((k, p))
    _feed(rec, batches=2)
    rec.close()
    summaries = [
        SessionSummary.model_validate_json(p) for k, p in published if k.endswith("/summary")
    ]
    assert sorted(s.bed for s in summaries) == ["bed-1", "bed-2"]
    for s in summaries:
        f = _files(rec)[s.bed]
        assert open_recording(f).summary() == s and s.session_id == f.stem


def test_start_command_names_the_session_and_idle_ends_it(tmp_path):
    clock = Clock()
    rec = _recorder(tmp_path, clock, idle_timeout_s=2.0)
    cmd = SessionCommand(action="start", session_id="visit-42")
    rec.handle(keys.session_command(SITE, "bed-1"), cmd.to_bytes(), T0)
    key = keys.bed_joint(SITE, "bed-1", "right_elbow")
    rec.handle(key, encode(JOINT, _batch(JOINT, 0, 5)), T0)
    clock.t += 2.5
    rec.tick()
    assert rec.closed_files and rec.closed_files[0][0].name == "visit-42.mcap"
    assert rec.closed_files[0][2] == "idle"
    rs = open_recording(rec.closed_files[0][0])
    assert rs.metadata[META_SESSION]["session_id"] == "visit-42"
    assert rs.metadata[META_SESSION_END]["summary_source"] == "recorder"


def test_invalid_input_is_counted_and_good_data_kept(tmp_path):
    rec = _recorder(tmp_path)
    key = keys.bed_joint(SITE, "bed-1", "right_elbow")
    good = encode(JOINT, _batch(JOINT, 0, 5))
    rec.handle(key, good, T0)
    rec.handle(key, b"KS\x01\x06garbage", T0)  # bad length
    rec.handle(key, encode(SEGMENT, _batch(SEGMENT, 0, 2)), T0)  # wrong kind for a joint key
    rec.handle(keys.bed_calibration(SITE, "bed-1"), b'{"site": 1}', T0)  # not a Calibration
    rec.close()
    assert rec.decode_errors == 3 and dict(rec.rejected) == {"batch": 2, "model": 1}
    rs = open_recording(rec.closed_files[0][0])
    assert [r.data for r in rs.records(topic=lambda t: t == key)] == [good]
    assert rs.calibrations() == []
    # JSON failing its model is not recorded (anyone on the bus could write into the file).
    assert [r for r in rs.records(topic=lambda t: t.endswith("/calibration"))] == []


def test_lz4_and_no_viewer_channels(tmp_path):
    rec = _recorder(tmp_path, compression="lz4", viewer_channels=False)
    _feed(rec, batches=2)
    rec.close()
    rs = open_recording(_files(rec)["bed-1"])
    assert not any(t.startswith("/viewer") for t in rs.topics())
    with open(rs.path, "rb") as f:
        idx = make_reader(f).get_summary().chunk_indexes
    assert {c.compression for c in idx} == {"lz4"}


def test_recorded_file_copies_are_independent(tmp_path):
    # open_session only reads: a file being written can be read concurrently
    clock = Clock()
    rec = _recorder(tmp_path, clock, chunk_period_s=0.1)
    _feed(rec, batches=2, clock=clock)
    clock.t += 0.2
    rec.tick()
    live = next((tmp_path / SITE / "bed-1").glob("*.mcap"))
    snap = tmp_path / "snap.mcap"
    shutil.copy(live, snap)
    assert open_recording(snap).torn
    rec.close()
    assert not open_recording(live).torn


@pytest.mark.parametrize("bulk", [True, False])
@pytest.mark.parametrize("form", ["fixed", "packed", "rows", "list"])
def test_write_many_forms_read_back_the_same(tmp_path, bulk, form):
    w = SessionWriter(tmp_path / "m.mcap")
    w._bulk = w._bulk and bulk  # False: the per-message fallback (other mcap versions)
    cid = w.json_channel("t", None, None)
    rows = [bytes([i]) * (5 + (i % 3 if form != "fixed" else 0)) for i in range(7)]
    lt = np.arange(7, dtype=np.int64) * 10 + 1000
    if form == "fixed":
        payloads = np.frombuffer(b"".join(rows), dtype=np.uint8).reshape(7, 5)
    elif form == "rows":  # each row's kept bytes, here in two runs with padding between
        grid = np.full((7, 12), 0xEE, dtype=np.uint8)
        keep = np.zeros((7, 12), dtype=bool)
        for i, r in enumerate(rows):
            grid[i, :2], grid[i, 4 : 4 + len(r) - 2] = list(r[:2]), list(r[2:])
            keep[i, :2], keep[i, 4 : 4 + len(r) - 2] = True, True
        payloads = (grid, keep)
    elif form == "packed":
        payloads = (np.frombuffer(b"".join(rows), np.uint8), np.array([len(r) for r in rows]))
    else:
        payloads = rows
    w.write_many(
        "t",
        cid,
        log_times=lt[:4],
        publish_times=lt[:4] + 1,
        payloads=(grid[:4], keep[:4])
        if form == "rows"
        else payloads[:4]
        if form != "packed"
        else (payloads[0][: sum(len(r) for r in rows[:4])], payloads[1][:4]),
    )
    w.write("t", cid, log_time=1040, publish_time=7, data=b"single")
    rest = (
        (grid[4:], keep[4:])
        if form == "rows"
        else payloads[4:]
        if form != "packed"
        else (payloads[0][sum(len(r) for r in rows[:4]) :], payloads[1][4:])
    )
    w.write_many("t", cid, log_times=lt[4:] + 5, publish_times=99, payloads=rest)
    w.close()
    got = [(m.log_time, m.publish_time, m.data) for _, _, m in scan(w.path)]
    want = [(int(t), int(t) + 1, r) for t, r in zip(lt[:4], rows[:4], strict=True)]
    want += [(1040, 7, b"single")]
    want += [(int(t) + 5, 99, r) for t, r in zip(lt[4:], rows[4:], strict=True)]
    assert got == want
    with open(w.path, "rb") as f:  # the summary and message indexes agree with the data
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == 8
        assert [m.data for _, _, m in reader.iter_messages(log_time_order=True)] == [
            r for *_, r in sorted(want, key=lambda x: x[0])
        ]


def test_write_records_makes_the_same_file_as_one_write_per_message(tmp_path):
    """Messages of several channels appended in one go: the file is byte for byte the one
    mcap's own add_message per message makes (chunks, message indexes, statistics; chunks
    closed at the same points)."""
    msgs = [(f"t{i % 3}", 1000 + 7 * ((i * 5) % 11), 2000 + i, bytes([i]) * (3 + i % 4))
            for i in range(40)]  # fmt: skip
    paths = []
    for bulk in (True, False):
        path = tmp_path / f"{bulk}.mcap"
        w = SessionWriter(path)
        w._bulk = w._bulk and bulk
        assert w._bulk is bulk  # True: the mcap version in use takes the bulk path
        cids = {t: w.json_channel(t, None, None) for t in ("t0", "t1", "t2")}
        for part in (msgs[:3], msgs[3:4], msgs[4:25], msgs[25:]):
            w.write_records([(t, cids[t], lt, pt, d) for t, lt, pt, d in part])
            if len(part) > 1:
                w.flush()  # several chunks
        w.close()
        assert w.messages == {"t0": 14, "t1": 13, "t2": 13}
        paths.append(path)
    assert paths[0].read_bytes() == paths[1].read_bytes()
    got = [(ch.topic, m.log_time, m.publish_time, m.data) for _, ch, m in scan(paths[0])]
    assert got == msgs


def test_own_zstd_chunks_are_mcaps_at_its_level_and_level_1_reads_the_same(tmp_path, monkeypatch):
    """The writer compresses chunks itself (a reused context at `zstd_level`): at mcap's level 3
    the file is byte for byte mcap's own; at level 1 the same messages, in other bytes."""
    rng = np.random.default_rng(1)
    msgs = [(f"t{i % 3}", 1000 + i, 2000 + i, rng.integers(0, 4, 300, dtype=np.uint8).tobytes())
            for i in range(60)]  # fmt: skip

    def write(name: str, level: int) -> Path:
        w = SessionWriter(tmp_path / name, zstd_level=level)
        cids = {t: w.json_channel(t, None, None) for t in ("t0", "t1", "t2")}
        for part in (msgs[:20], msgs[20:45], msgs[45:]):
            w.write_records([(t, cids[t], lt, pt, d) for t, lt, pt, d in part])
            w.flush()  # three chunks
        w.close()
        return w.path

    own3, own1 = write("own3.mcap", 3), write("own1.mcap", 1)
    monkeypatch.setattr("services.recorder.writer._OWN_CHUNKS", False)  # mcap's own chunks
    theirs = write("mcap.mcap", 3)
    assert own3.read_bytes() == theirs.read_bytes()
    assert own1.read_bytes() != own3.read_bytes()
    for path in (own1, own3):
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            assert summary.statistics.chunk_count == 3
            assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
            got = [(ch.topic, m.log_time, m.publish_time, m.data)
                   for _, ch, m in reader.iter_messages(log_time_order=False)]  # fmt: skip
        assert got == msgs


def test_write_channels_makes_the_same_file_as_one_write_many_each(tmp_path):
    """Several channels' messages (fixed rows and (rows, keep)) appended in one go: the file is
    byte for byte the one consecutive write_many calls make."""
    rng = np.random.default_rng(2)
    fixed = rng.integers(0, 255, (4, 9), dtype=np.uint8)
    rows = rng.integers(0, 255, (3, 12), dtype=np.uint8)
    keep = rng.random((3, 12)) < 0.6
    lt = [1000 + np.arange(4) * 7, 900 + np.arange(3) * 5, 2000 + np.arange(4)]
    pt = [t + 1 for t in lt]
    paths = []
    for one_go in (True, False):
        w = SessionWriter(tmp_path / f"{one_go}.mcap")
        cids = [w.json_channel(t, None, None) for t in ("a", "b", "a2")]
        msgs = [("a", cids[0], lt[0], pt[0], fixed), ("b", cids[1], lt[1], pt[1], (rows, keep)),
                ("a2", cids[2], lt[2], pt[2], fixed[::-1].copy())]  # fmt: skip
        for _ in range(2):  # the second time into the same chunk's indexes
            if one_go:
                w.write_channels(msgs)
            else:
                for topic, cid, t, p, payloads in msgs:
                    w.write_many(topic, cid, log_times=t, publish_times=p, payloads=payloads)
        w.close()
        assert w.messages == {"a": 8, "b": 6, "a2": 8}
        paths.append(w.path)
    assert paths[0].read_bytes() == paths[1].read_bytes()
    got = [(ch.topic, m.data) for _, ch, m in scan(paths[0])]
    want = [("a", r.tobytes()) for r in fixed] + [
        ("b", r[k].tobytes()) for r, k in zip(rows, keep, strict=True)
    ]
    want += [("a2", r.tobytes()) for r in fixed[::-1]]
    assert got == want * 2


def test_the_bulk_message_index_is_mcaps_own_record():
    """The writer's MessageIndex (numpy blocks, or a lossless channel's few entries packed at
    once) is byte for byte mcap's own record of the same entries."""
    from mcap.data_stream import RecordBuilder
    from mcap.records import MessageIndex

    from services.recorder.writer import _ArrayIndex

    def raw(index) -> bytes:
        rb = RecordBuilder()
        index.write(rb)
        return rb.end()

    entries = [(T0 + 5, 31), (T0, 97), (2**63 + 1, 2**40)]
    for n in (0, 1, 3):
        assert raw(_ArrayIndex(7, list(entries[:n]))) == raw(MessageIndex(7, entries[:n]))
    blocks = _ArrayIndex(9, [(T0 + 9, 500)])
    blocks.add(np.array([T0 + 1, T0 + 2], dtype=np.uint64), np.array([0, 40]), base=100)
    want = MessageIndex(9, [(T0 + 1, 100), (T0 + 2, 140), (T0 + 9, 500)])
    assert raw(blocks) == raw(want)
