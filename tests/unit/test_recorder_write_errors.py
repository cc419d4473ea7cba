"""A write error (disk full, too many open files) does not end a bed's recording (issue 11,
finding 8): the file before the error stays readable, what follows waits in memory (bounded,
counted) and goes into the session's next part once a file can be written again."""

from __future__ import annotations

import errno
import io
import json
import os
from pathlib import Path

import numpy as np

from recording.format import META_SESSION, META_SESSION_END, part_id
from recording.reader import is_complete, open_recording
from schemas import keys
from schemas.batches import IMU, SEGMENT, BatchKind, decode, encode
from schemas.config import parse_clinic_config
from services.recorder import recorder as recorder_mod
from services.recorder.recorder import Recorder
from services.recorder.recover import recover
from services.recorder.settings import RecorderSettings
from services.recorder.writer import SessionWriteError, SessionWriter

SITE = "clinic-a"
T0 = 1_765_000_000_000_000_000
DT = 8_333_333
CFG = parse_clinic_config(
    {
        "site": SITE,
        "beds": [
            {
                "id": "bed-1",
                "patient": "p-1",
                "sensors": [{"unit": "u1", "sensor": 0, "segment": "right_forearm"}],
            },
            {
                "id": "bed-2",
                "patient": "p-2",
                "sensors": [{"unit": "u2", "sensor": 0, "segment": "left_forearm"}],
            },
        ],
    }
)
STREAMS: dict[str, BatchKind] = {
    keys.unit_imu(SITE, "u1", 0): IMU,
    keys.unit_imu(SITE, "u2", 0): IMU,
    keys.bed_segment(SITE, "bed-2", "left_forearm"): SEGMENT,
}
N = 4  # samples per batch


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Disk:
    """What bed-2's files are written to: fills up on demand (a write then stores half its
    bytes and fails with ENOSPC, as a real full disk does), and can refuse to open files
    (EMFILE) a number of times."""

    def __init__(self) -> None:
        self.full = False
        self.refuse_opens = 0
        self.opens = 0

    def opener(self, path: Path):
        self.opens += 1
        if self.refuse_opens:
            self.refuse_opens -= 1
            raise OSError(errno.EMFILE, os.strerror(errno.EMFILE))
        return io.BufferedWriter(_FlakyFile(path, self), buffer_size=4096)


class _FlakyFile(io.FileIO):
    def __init__(self, path: Path, disk: Disk) -> None:
        super().__init__(path, "xb")
        self.disk = disk

    def write(self, b) -> int:
        if self.disk.full:
            super().write(bytes(b)[: len(b) // 2])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return super().write(b)


def _recorder(tmp_path: Path, disk: Disk, monkeypatch, clock: Clock, **kw) -> Recorder:
    real = SessionWriter

    def factory(path, **wkw):
        if "bed-2" in str(path):
            wkw["opener"] = disk.opener
        return real(path, **wkw)

    monkeypatch.setattr(recorder_mod, "SessionWriter", factory)
    st = RecorderSettings(site=SITE, data_dir=tmp_path, chunk_period_s=0.1, retry_every_s=0.5, **kw)
    return Recorder(st, config=CFG, mono=clock)


def _batch(kind: BatchKind, i0: int) -> bytes:
    a = kind.empty(N)
    t = T0 + (i0 + np.arange(N, dtype=np.int64)) * DT
    rng = np.random.default_rng(i0 + kind.code)
    if kind is IMU:
        a["t_host_ns"], a["seq"] = t, i0 + np.arange(N)
        a["acc"] = rng.normal(size=(N, 3))
    else:
        a["t_ns"] = t
        q = rng.normal(size=(N, 4))
        a["quat"] = q / np.linalg.norm(q, axis=1, keepdims=True)
    return encode(kind, a)


def _round(rec: Recorder, clock: Clock, b: int, sent: dict[str, list[bytes]]) -> None:
    """One batch of every stream, then 50 ms pass (the recorder ticks)."""
    for key, kind in STREAMS.items():
        p = _batch(kind, b * N)
        rec.handle(key, p, T0 + b * N * DT)
        sent.setdefault(key, []).append(p)
    clock.t += 0.05
    rec.tick()


def _samples(payloads: list[bytes]) -> bytes:
    return b"".join(decode(p)[1].tobytes() for p in payloads)


def _parts(tmp_path: Path) -> list[Path]:
    """bed-2's files in part order (`<id>.mcap`, `<id>-p2.mcap`, ...)."""
    files = (tmp_path / SITE / "bed-2").glob("*.mcap")
    return sorted(files, key=lambda p: (len(p.name), p.name))


def _on_disk(paths: list[Path], key: str) -> bytes:
    return b"".join(
        _samples([r.data for r in open_recording(p).records(topic=lambda t: t == key)])
        for p in paths
    )


def test_a_full_disk_then_freed_loses_nothing_and_the_file_before_stays_readable(
    tmp_path, monkeypatch
):
    disk, clock = Disk(), Clock()
    rec = _recorder(tmp_path, disk, monkeypatch, clock)
    sent: dict[str, list[bytes]] = {}
    for b in range(20):
        _round(rec, clock, b, sent)
    assert rec.failing == [] and rec.write_errors == 0
    sid = rec.sessions["bed-2"].session_id
    disk.full = True
    for b in range(20, 60):  # 2 s of a full disk: the first flush fails, every retry too
        _round(rec, clock, b, sent)
    assert rec.failing == ["bed-2"]
    errors_while_full = rec.write_errors
    assert errors_while_full >= 4  # the first error and >= 3 retries (every 0.5 s)
    assert rec.held_bytes > 0
    assert any("bed-2" in e and "No space left on device" in e for e in rec.errors)
    disk.full = False
    for b in range(60, 100):
        _round(rec, clock, b, sent)
    assert rec.failing == [] and rec.held_bytes == 0
    assert rec.write_errors == errors_while_full
    rec.close()
    assert rec.not_written == 0

    bed2 = _parts(tmp_path)
    # The failed part-file attempts left nothing behind: one file before, one after.
    assert [p.name for p in bed2] == [f"{sid}.mcap", f"{part_id(sid, 2)}.mcap"]
    first, second = bed2
    # Before the error: cut back to its last whole chunk, readable, no footer until recovered.
    rs1 = open_recording(first)
    assert rs1.torn and not is_complete(first)
    n1 = len(_on_disk([first], keys.unit_imu(SITE, "u2", 0))) // IMU.dtype.itemsize
    assert 0 < n1 < 60 * N
    stats = recover(first, tmp_path / "recovered.mcap")
    assert is_complete(tmp_path / "recovered.mcap") and stats.messages > 0
    rs2 = open_recording(second)
    assert not rs2.torn
    meta = rs2.metadata[META_SESSION]
    assert (meta["session_id"], meta["part"], meta["part_of"]) == (part_id(sid, 2), "2", sid)
    end = rs2.metadata[META_SESSION_END]
    assert json.loads(end["parts"]) == [first.name, second.name]
    assert int(end["write_errors"]) == errors_while_full and end["dropped"] == "0"
    # Every sample of bed-2, once, in order, across the two parts.
    for key in (keys.unit_imu(SITE, "u2", 0), keys.bed_segment(SITE, "bed-2", "left_forearm")):
        assert _on_disk(bed2, key) == _samples(sent[key]), key
    # bed-1 never noticed.
    ((bed1, _, _),) = [f for f in rec.closed_files if f[0].parent.name == "bed-1"]
    key = keys.unit_imu(SITE, "u1", 0)
    assert _on_disk([bed1], key) == _samples(sent[key])
    assert not open_recording(bed1).torn


def test_too_many_open_files_at_the_start_delays_the_file_and_loses_nothing(tmp_path, monkeypatch):
    disk, clock = Disk(), Clock()
    disk.refuse_opens = 3  # the session's start and the next two attempts: EMFILE
    rec = _recorder(tmp_path, disk, monkeypatch, clock)
    sent: dict[str, list[bytes]] = {}
    _round(rec, clock, 0, sent)
    sid = rec.sessions["bed-2"].session_id
    assert rec.failing == ["bed-2"]
    assert any("Too many open files" in e for e in rec.errors)
    for b in range(1, 40):
        _round(rec, clock, b, sent)
    assert disk.opens == 4 and rec.write_errors == 3 and rec.failing == []
    rec.close()
    # No file was made before: the session's own name, every message in it.
    (path,) = _parts(tmp_path)
    assert path.name == f"{sid}.mcap"
    rs = open_recording(path)
    assert not rs.torn and rs.metadata[META_SESSION]["session_id"] == sid
    for key in (keys.unit_imu(SITE, "u2", 0), keys.bed_segment(SITE, "bed-2", "left_forearm")):
        assert _on_disk([path], key) == _samples(sent[key]), key
    events = [json.loads(r.data)["kind"] for r in rs.records(topic=lambda t: t.endswith("event"))]
    assert events == ["start", "stop"]


def test_memory_while_failing_is_bounded_and_what_it_could_not_hold_is_counted(
    tmp_path, monkeypatch
):
    disk, clock = Disk(), Clock()
    rec = _recorder(tmp_path, disk, monkeypatch, clock, retry_buffer_mb=0.002)  # 2,000 bytes
    sent: dict[str, list[bytes]] = {}
    for b in range(10):
        _round(rec, clock, b, sent)
    disk.full = True
    for b in range(10, 60):
        _round(rec, clock, b, sent)
        assert rec.held_bytes <= 2000
    disk.full = False
    for b in range(60, 80):
        _round(rec, clock, b, sent)
    rec.close()
    assert rec.not_written > 0
    files = _parts(tmp_path)
    last = open_recording(files[-1])
    end = last.metadata[META_SESSION_END]
    assert int(end["dropped"]) == rec.not_written
    assert json.loads(end["loss"])["not_written/recorder"] == rec.not_written
    # What was kept is exact: a prefix of the samples, then (after the gap) a suffix.
    key = keys.unit_imu(SITE, "u2", 0)
    got, want = _on_disk(files, key), _samples(sent[key])
    size = IMU.dtype.itemsize
    got_s = np.frombuffer(got, dtype=IMU.dtype)["seq"]
    assert len(got) % size == 0 and len(got) < len(want)
    assert np.all(np.diff(got_s) > 0)  # in order, no sample twice
    assert got_s[0] == 0 and got_s[-1] == 80 * N - 1  # the start and the end are kept
    assert np.isin(got_s, np.frombuffer(want, dtype=IMU.dtype)["seq"]).all()


def test_a_failed_footer_is_cut_back_and_the_session_closes_in_a_new_part(tmp_path, monkeypatch):
    disk, clock = Disk(), Clock()
    rec = _recorder(tmp_path, disk, monkeypatch, clock)
    sent: dict[str, list[bytes]] = {}
    for b in range(10):
        _round(rec, clock, b, sent)
    w = rec.sessions["bed-2"].writer
    sid = rec.sessions["bed-2"].session_id
    real_close = w.close

    def close_on_a_full_disk() -> None:
        disk.full = True
        try:
            real_close()
        finally:
            disk.full = False  # the next part finds room

    w.close = close_on_a_full_disk
    rec.close()
    files = _parts(tmp_path)
    assert [p.name for p in files] == [f"{sid}.mcap", f"{part_id(sid, 2)}.mcap"]
    assert open_recording(files[0]).torn and not open_recording(files[1]).torn
    for key in (keys.unit_imu(SITE, "u2", 0), keys.bed_segment(SITE, "bed-2", "left_forearm")):
        assert _on_disk(files, key) == _samples(sent[key]), key
    assert rec.not_written == 0 and rec.write_errors == 1


def test_writer_abandon_keeps_exactly_what_was_flushed(tmp_path):
    disk = Disk()
    path = tmp_path / "s.mcap"
    w = SessionWriter(path, opener=disk.opener)
    cid = w.batch_channel("k", IMU)
    first = [_batch(IMU, i * N) for i in range(5)]
    for i, p in enumerate(first):
        w.write("k", cid, log_time=T0 + i, publish_time=T0 + i, data=p)
    w.flush()
    good = w.good_bytes
    assert good == path.stat().st_size
    w.write("k", cid, log_time=T0 + 9, publish_time=T0 + 9, data=_batch(IMU, 99))
    disk.full = True
    try:
        w.flush()
        raise AssertionError("the flush should have failed")
    except SessionWriteError as err:
        assert str(path) in str(err) and "No space left on device" in str(err)
    assert path.stat().st_size > good  # half a chunk reached the file
    w.abandon()
    assert w.closed and path.stat().st_size == good
    rs = open_recording(path)
    assert [r.data for r in rs.records()] == first
