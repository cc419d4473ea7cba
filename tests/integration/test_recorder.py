"""Real `kinestream recorder` / `recover` / `replay` processes on loopback Zenoh."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from recording.format import BATCH_ENCODING, JSON_ENCODING
from recording.reader import open_recording, scan
from schemas import bundles, keys
from schemas.batches import DEVICE_QUAT, HEADER_SIZE, IMU, JOINT, SEGMENT, BatchKind, encode
from schemas.messages import (
    Analytics,
    Calibration,
    IngestHealth,
    MotionAnalytics,
    SessionEvent,
    UnitStatus,
)
from tests.bundles_support import bundle, per_stream
from tests.conftest import ROOT, kinestream, rerun_cli, service_env, stop, wait_for

pytestmark = pytest.mark.integration
SITE = "clinic-a"
CLINIC = """
site = "clinic-a"
auto_calibrate = false

[[beds]]
id = "bed-1"
patient = "p-001"
sensors = [
  { unit = "u1", sensor = 0, segment = "right_upper_arm" },
  { unit = "u1", sensor = 1, segment = "right_forearm", mount_deg = [0.0, 0.0, 5.0] },
]

[[beds]]
id = "bed-2"
patient = "p-002"
sensors = [{ unit = "u2", sensor = 0, segment = "left_forearm" }]
"""
DT = 8_333_333


def _clinic(tmp_path: Path) -> Path:
    p = tmp_path / "clinic.toml"
    p.write_text(CLINIC)
    return p


def _batch(kind: BatchKind, i0: int, n: int, t0: int) -> np.ndarray:
    rng = np.random.default_rng(i0 + 17 * kind.code)
    a = kind.empty(n)
    t = t0 + (i0 + np.arange(n, dtype=np.int64)) * DT
    if kind in (IMU, DEVICE_QUAT):
        a["t_us"] = (i0 + np.arange(n)) * 8333
        a["t_host_ns"] = t
        a["seq"] = i0 + np.arange(n)
    if kind is IMU:
        a["acc"], a["gyr"] = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
        a["mag"] = rng.normal(scale=30, size=(n, 3))
    if kind in (DEVICE_QUAT, SEGMENT):
        q = rng.normal(size=(n, 4))
        a["quat"] = q / np.linalg.norm(q, axis=1, keepdims=True)
    if kind in (SEGMENT, JOINT):
        a["t_ns"] = t
    if kind is JOINT:
        a["angles"] = rng.normal(size=(n, 3))
    return a


STREAMS: dict[str, tuple[BatchKind, str]] = {
    keys.unit_imu(SITE, "u1", 0): (IMU, "bed-1"),
    keys.unit_imu(SITE, "u1", 1): (IMU, "bed-1"),
    keys.bed_segment(SITE, "bed-1", "right_upper_arm"): (SEGMENT, "bed-1"),
    keys.bed_segment(SITE, "bed-1", "right_forearm"): (SEGMENT, "bed-1"),
    keys.bed_joint(SITE, "bed-1", "right_elbow"): (JOINT, "bed-1"),
    keys.unit_device_quat(SITE, "u2", 0): (DEVICE_QUAT, "bed-2"),
    keys.bed_segment(SITE, "bed-2", "left_forearm"): (SEGMENT, "bed-2"),
}


# The live data travels as bundles, one per stage and publisher (schemas.keys.data).
RAW, SEG, JNT = (keys.data(SITE, stage, "0") for stage in ("raw", "segment", "joint"))
_STAGE_KEY = {IMU: RAW, DEVICE_QUAT: RAW, SEGMENT: SEG, JOINT: JNT}


def _stream_id(topic: str) -> tuple[str, str]:
    """The (owner, name) of the stream recorded under `topic`."""
    p = keys.parse(topic)
    return p.get("unit") or p["bed"], p.get("sensor") or p["name"]


def _put_bundles(pubs: dict, items: list[tuple[str, BatchKind, np.ndarray]]) -> None:
    """(topic, kind, samples) of one round as the services publish them: one bundle per stage
    with every stream of that stage."""
    by_key: dict[str, list] = {}
    for topic, kind, arr in items:
        by_key.setdefault(_STAGE_KEY[kind], []).append((kind, *_stream_id(topic), arr))
    for key, streams in by_key.items():
        pubs[key].put(bundle(streams))


def _records(payloads: list[bytes]) -> bytes:
    """Batch payloads' samples joined: what a topic holds, however it is cut into messages."""
    return b"".join(p[HEADER_SIZE:] for p in payloads)


def _publishers(zsession, topics) -> dict:
    pubs = {k: zsession.declare_publisher(k) for k in topics}
    # The bound is for a failure only: a recorder starting on a loaded host (imports, Zenoh
    # routes) took over 20 s once.
    assert wait_for(lambda: all(p.matching_status.matching for p in pubs.values()), timeout=90), (
        "the recorder's subscriber was not seen"
    )
    return pubs


def _count_on_disk(path: Path) -> int:
    """Samples in the batch messages on disk so far (-1: not readable yet)."""
    try:
        return sum(
            int.from_bytes(m.data[4:8], "little")
            for _, ch, m in scan(path)
            if ch.message_encoding == BATCH_ENCODING
        )
    except Exception:
        return -1


def _session_file(data: Path, bed: str) -> Path | None:
    files = sorted((data / SITE / bed).glob("*.mcap")) if (data / SITE / bed).is_dir() else []
    return files[0] if files else None


_STARTED: list[subprocess.Popen] = []


@pytest.fixture(autouse=True)
def _no_leftovers():
    """A failed assertion must not leave a recorder running."""
    yield
    while _STARTED:
        proc = _STARTED.pop()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def _recorder(tmp_path: Path, anchor: str, *extra: str) -> subprocess.Popen:
    args = ["recorder", "--config", str(_clinic(tmp_path)), "--data-dir", str(tmp_path / "data")]
    proc = kinestream([*args, "--chunk-period", "0.2", *extra], env=service_env(anchor))
    _STARTED.append(proc)
    return proc


def _json_messages(t0: int) -> dict[str, list[bytes]]:
    cal = Calibration(site=SITE, bed="bed-1", t_ns=t0 + 1, ok=False, reason="patient moved")
    an = Analytics(
        site=SITE,
        bed="bed-2",
        t_ns=t0 + 2,
        joint="left_elbow",
        motions=[
            MotionAnalytics(
                column="left_elbow_flexion_deg", min_deg=1, max_deg=95, peak_velocity_deg_s=80.0
            )
        ],
    )
    ev = SessionEvent(site=SITE, bed="bed-1", t_ns=t0 + 3, kind="calibration_refused")
    st = UnitStatus(site=SITE, unit="u1", t_host_ns=t0 + 4, t_us=99, seq=7, fields={"bat": "87"})
    hl = IngestHealth(
        site=SITE,
        instance="0",
        t_ns=t0 + 5,
        uptime_s=2.0,
        datagrams=1,
        records=1,
        rejected={},
        oversize_datagrams=0,
        sensors=[],
    )
    return {
        keys.bed_calibration(SITE, "bed-1"): [cal.to_bytes()],
        keys.bed_analytics(SITE, "bed-2"): [an.to_bytes()],
        keys.bed_event(SITE, "bed-1"): [ev.to_bytes()],
        keys.unit_status(SITE, "u1"): [st.to_bytes()],
        keys.health(SITE, "ingest", "0"): [hl.to_bytes()],
    }


def test_two_beds_every_sample_in_order_one_file_per_bed(tmp_path, anchor, zsession):
    announced: list[tuple[str, bytes]] = []
    watch = zsession.declare_subscriber(
        keys.bed_any(SITE),
        lambda s: (
            announced.append((str(s.key_expr), s.payload.to_bytes()))
            if str(s.key_expr).endswith(("/event", "/summary"))
            else None
        ),
    )
    proc = _recorder(tmp_path, anchor)
    t0 = time.time_ns()
    json_msgs = _json_messages(t0)
    pubs = _publishers(zsession, [RAW, SEG, JNT, *json_msgs])
    sent: dict[str, list[bytes]] = {}
    nb, n = 40, 3
    for b in range(nb):
        items = [(key, kind, _batch(kind, b * n, n, t0)) for key, (kind, _) in STREAMS.items()]
        _put_bundles(pubs, items)
        for key, kind, arr in items:
            sent.setdefault(key, []).append(encode(kind, arr))
        if b == 5:  # control messages once the sessions run
            for key, msgs in json_msgs.items():
                pubs[key].put(msgs[0])
        time.sleep(0.002)
    data = tmp_path / "data"
    per_bed = {
        b: n * sum(len(v) for k, v in sent.items() if STREAMS[k][1] == b)
        for b in ("bed-1", "bed-2")
    }
    for bed, count in per_bed.items():
        assert wait_for(
            lambda bed=bed, count=count: (
                (f := _session_file(data, bed)) is not None and _count_on_disk(f) >= count
            ),
            timeout=20,
        ), f"{bed}: not all on disk"
    out = stop(proc)
    assert proc.returncode == 0, out
    files = {bed: sorted((data / SITE / bed).glob("*.mcap")) for bed in ("bed-1", "bed-2")}
    assert {b: len(f) for b, f in files.items()} == {"bed-1": 1, "bed-2": 1}, out
    for bed, (path,) in files.items():
        rs = open_recording(path)
        assert not rs.torn
        got: dict[str, list[bytes]] = {}
        got_json: dict[str, list[bytes]] = {}
        for r in rs.records():
            if r.encoding == BATCH_ENCODING:
                got.setdefault(r.topic, []).append(r.data)
            if r.encoding != JSON_ENCODING or r.topic.endswith("/summary"):
                continue
            if r.topic.endswith("/event") and f'"session_id":"{path.stem}"' in r.data.decode():
                continue  # the recorder's own start/stop events
            got_json.setdefault(r.topic, []).append(r.data)
        want = {k: v for k, v in sent.items() if STREAMS[k][1] == bed}
        mine = {k: v for k, v in json_msgs.items() if bed in k or "/health/" in k}
        if bed == "bed-1":
            mine[keys.unit_status(SITE, "u1")] = json_msgs[keys.unit_status(SITE, "u1")]
        # Each stream of the bundles on its own topic, every sample byte for byte in order.
        assert {k: _records(v) for k, v in got.items()} == {
            k: _records(v) for k, v in want.items()
        }, f"{bed}: recorded != published"
        assert got_json == mine, f"{bed}: recorded != published"
        assert rs.metadata["kinestream.session"]["patient"] == (
            "p-001" if bed == "bed-1" else "p-002"
        )
        assert rs.summary() is not None and rs.summary().samples[next(iter(want))] == nb * n
    # the recorder announced each session (start, stop) and published its summary
    assert wait_for(lambda: sum(k.endswith("/summary") for k, _ in announced) == 2, timeout=10)
    watch.undeclare()
    for bed, (path,) in files.items():
        evs = [
            SessionEvent.model_validate_json(p)
            for k, p in announced
            if k == keys.bed_event(SITE, bed) and b'"session_id"' in p
        ]
        mine = [(e.kind, e.session_id) for e in evs if e.session_id == path.stem]
        assert mine == [("start", path.stem), ("stop", path.stem)]
    assert open_recording(files["bed-1"][0]).calibrations()[0].reason == "patient moved"
    assert (
        open_recording(files["bed-2"][0]).messages(Analytics, leaf="analytics")[0].joint
        == "left_elbow"
    )


def test_kill_9_then_recover_loses_at_most_one_second(tmp_path, anchor, zsession):
    proc = _recorder(tmp_path, anchor, "--chunk-period", "0.5")
    key = keys.bed_joint(SITE, "bed-1", "right_elbow")
    pub = _publishers(zsession, [JNT])[JNT]
    sent: list[tuple[float, bytes]] = []  # (when, the one sample's record bytes)
    i = 0
    t_start = time.monotonic()
    while time.monotonic() - t_start < 3.0:
        x = _batch(JOINT, i, 1, time.time_ns())
        pub.put(bundle([(JOINT, "bed-1", "right_elbow", x)]))
        sent.append((time.monotonic(), x.tobytes()))
        i += 1
        time.sleep(0.01)
    t_kill = time.monotonic()
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    path = _session_file(tmp_path / "data", "bed-1")
    assert path is not None
    assert open_recording(path).torn  # no footer: the recorder died
    rec = subprocess.run(
        [sys.executable, "-m", "services.cli", "recover", str(path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert rec.returncode == 0, rec.stderr
    assert "recovered" in rec.stdout
    rs = open_recording(path)
    assert not rs.torn
    got = _records([r.data for r in rs.records(topic=lambda t: t == key)])
    n_got = len(got) // JOINT.dtype.itemsize  # one sample per batch sent
    assert got == b"".join(p for _, p in sent[:n_got])  # in order, no gaps
    must = sum(1 for t, _ in sent if t < t_kill - 1.0)
    assert n_got >= must, f"lost {len(sent) - n_got} of {len(sent)} batches"
    lost_s = sent[-1][0] - sent[n_got - 1][0] if n_got else float("inf")
    print(f"kill -9: {n_got}/{len(sent)} batches recovered, {lost_s:.2f} s lost")
    assert lost_s <= 1.0
    rerun = rerun_cli()
    if rerun is not None:  # the recovered file is whole for viewers too
        chk = subprocess.run(
            [rerun, "mcap", "check", str(path)], capture_output=True, text=True, timeout=60
        )
        assert chk.returncode == 0, chk.stdout + chk.stderr


def test_a_restarted_recorder_recovers_the_torn_file_of_the_killed_one(tmp_path, anchor, zsession):
    from services.recorder.recover import is_complete

    proc = _recorder(tmp_path, anchor)
    key = keys.bed_joint(SITE, "bed-1", "right_elbow")
    pub = _publishers(zsession, [JNT])[JNT]
    sent = []
    for i in range(150):
        x = _batch(JOINT, i, 1, time.time_ns())
        sent.append(encode(JOINT, x))
        pub.put(bundle([(JOINT, "bed-1", "right_elbow", x)]))
        time.sleep(0.01)
    # Killed once everything sent is on disk in whole chunks (one closes every 0.5 s).
    data = tmp_path / "data"
    assert wait_for(
        lambda: (f := _session_file(data, "bed-1")) is not None and _count_on_disk(f) >= 150,
        timeout=20,
    )
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    path = _session_file(data, "bed-1")
    assert path is not None and not is_complete(path)
    env = {"KINESTREAM_RECORDER_RECOVER_AFTER_S": "1", "KINESTREAM_RECORDER_RECOVER_EVERY_S": "0.5"}
    args = ["recorder", "--config", str(_clinic(tmp_path)), "--data-dir", str(tmp_path / "data")]
    proc = kinestream(args, env=service_env(anchor, **env))
    _STARTED.append(proc)
    assert wait_for(lambda: is_complete(path), timeout=20), "the torn file was not recovered"
    lines = [proc.stdout.readline()]  # its log line follows the rename
    while "recovered" not in lines[-1] and lines[-1]:
        lines.append(proc.stdout.readline())
    out = "".join(lines) + stop(proc)
    assert "recovered" in out and f"{path.name}.torn" in out, out
    rs = open_recording(path)
    assert not rs.torn
    assert _records([r.data for r in rs.records(topic=lambda t: t == key)]) == _records(sent)


def test_unwritable_bed_directory_is_reported_and_the_other_bed_records(tmp_path, anchor, zsession):
    blocked = tmp_path / "data" / SITE / "bed-2"
    blocked.parent.mkdir(parents=True)
    blocked.write_text("not a directory")
    proc = _recorder(tmp_path, anchor)
    k1 = keys.bed_joint(SITE, "bed-1", "right_elbow")
    pub = _publishers(zsession, [JNT])[JNT]
    t0 = time.time_ns()
    sent = []
    for b in range(20):  # both beds' joints in each bundle, as one kinematics pass has them
        x1, x2 = _batch(JOINT, b * 2, 2, t0), _batch(JOINT, b * 2 + 1, 2, t0)
        pub.put(bundle([(JOINT, "bed-1", "right_elbow", x1), (JOINT, "bed-2", "left_elbow", x2)]))
        sent.append(encode(JOINT, x1))
        time.sleep(0.005)
    data = tmp_path / "data"
    assert wait_for(
        lambda: (f := _session_file(data, "bed-1")) is not None and _count_on_disk(f) >= 40,
        timeout=20,
    )
    out = stop(proc)
    assert proc.returncode == 1, out  # it ran, but reports the failed bed
    assert "bed-2" in out and str(blocked) in out and "error" in out.lower(), out
    rs = open_recording(_session_file(data, "bed-1"))
    assert _records([r.data for r in rs.records(topic=lambda t: t == k1)]) == _records(sent)


def _recorded_raw(tmp_path: Path) -> tuple[Path, dict[str, list[bytes]]]:
    """A recording made in-process from bundles as ingest and fusion publish them: raw streams
    (imu, quat) and status, and segments, 1.2 s of receive times. Returns the file and the
    batches (and statuses) fed per topic."""
    from schemas.config import load_clinic_config
    from services.recorder.recorder import Recorder
    from services.recorder.settings import RecorderSettings

    mono = [100.0]  # the recorder's clock follows the receive times
    rec = Recorder(
        RecorderSettings(site=SITE, data_dir=tmp_path / "rec"),
        config=load_clinic_config(_clinic(tmp_path)),
        mono=lambda: mono[0],
    )
    t0 = time.time_ns()
    held: dict[str, list[bytes]] = {}
    streams = {
        keys.unit_imu(SITE, "u1", 0): IMU,
        keys.unit_imu(SITE, "u1", 1): IMU,
        keys.unit_device_quat(SITE, "u1", 0): DEVICE_QUAT,
        keys.bed_segment(SITE, "bed-1", "right_forearm"): SEGMENT,
    }
    steps = 60
    for b in range(steps):
        recv = t0 + b * 20_000_000  # one bundle per stage every 20 ms
        mono[0] = 100.0 + b * 0.020
        by_stage: dict[str, list] = {}
        for key, kind in streams.items():
            x = _batch(kind, b * 2, 2, t0)
            stage = "segment" if kind is SEGMENT else "raw"
            by_stage.setdefault(stage, []).append((kind, *_stream_id(key), x))
            held.setdefault(key, []).append(encode(kind, x))
        for stage, items in by_stage.items():
            rec.handle_bundle(stage, bundle(items), recv)
        if b % 20 == 0:
            st = UnitStatus(site=SITE, unit="u1", t_host_ns=recv, t_us=b, seq=b, fields={})
            rec.handle(keys.unit_status(SITE, "u1"), st.to_bytes(), recv)
            held.setdefault(keys.unit_status(SITE, "u1"), []).append(st.to_bytes())
    rec.close()
    assert rec.decode_errors == 0 and rec.unrouted == 0
    paths = [p for p, _, _ in rec.closed_files if p.parent.name == "bed-1"]
    return paths[0], held


def _span_s(path: Path, source: str) -> float:
    """From the first to the last message replay sends, in recorded time (s)."""
    from services.recorder.replay_core import selects

    t = [
        r.publish_time or r.log_time
        for r in open_recording(path).records()
        if selects(r.topic, source)
    ]
    return (max(t) - min(t)) / 1e9


def _recorded(path: Path, source: str) -> dict[str, list[bytes]]:
    """The messages of a recording that `kinestream replay --from source` sends, per topic."""
    from services.recorder.replay_core import selects

    out: dict[str, list[bytes]] = {}
    for r in open_recording(path).records():
        if selects(r.topic, source):
            out.setdefault(r.topic, []).append(r.data)
    return out


def _unbundled(got: list[tuple[str, bytes]], data_key: str) -> dict[str, list[bytes]]:
    """Replayed messages per topic: each bundle on `data_key` must hold one stream, taken as
    its batch under its recorded topic; anything else as it came."""
    per: dict[str, list[bytes]] = {}
    for key, payload in got:
        if key == data_key:
            ((topic, _),) = per_stream(key, payload)
            (st,) = bundles.decode_streams(payload)
            key, payload = topic, st.batch()
        per.setdefault(key, []).append(payload)
    return per


def _replay(anchor: str, path: Path, *args: str) -> tuple[subprocess.CompletedProcess, float]:
    t = time.monotonic()
    cp = subprocess.run(
        [sys.executable, "-m", "services.cli", "replay", str(path), *args],
        cwd=ROOT,
        env=service_env(anchor),
        capture_output=True,
        text=True,
        timeout=60,
    )
    return cp, time.monotonic() - t


def test_replay_republishes_exactly_the_recorded_batches_with_scaled_timing(
    tmp_path, anchor, zsession
):
    path, held = _recorded_raw(tmp_path)
    span = _span_s(path, "raw")
    assert span >= 0.5  # long enough to tell 1x from 4x (however the recorder groups batches)
    status = keys.unit_status(SITE, "u1")
    recorded = _recorded(path, "raw")
    # The recording holds every raw sample fed, and every status (the segments are not raw).
    assert set(recorded) == {k for k in held if "/unit/" in k}
    assert recorded[status] == held[status]
    for k, v in recorded.items():
        if k != status:
            assert _records(v) == _records(held[k]), k
    lock = threading.Lock()
    got: list[tuple[str, bytes, float]] = []

    def on_sample(s) -> None:
        with lock:
            got.append((str(s.key_expr), s.payload.to_bytes(), time.monotonic()))

    sub = zsession.declare_subscriber(keys.site_all(SITE), on_sample)
    spans = {}
    data_key = keys.data(SITE, "raw", "replay")
    for speed in ("1", "4"):
        got.clear()
        cp, _ = _replay(anchor, path, "--speed", speed, "--from", "raw")
        assert cp.returncode == 0, cp.stderr
        said = re.search(r"replayed (\d+) messages \((\d+) bytes\) from raw", cp.stdout)
        assert said, cp.stdout
        n_msgs, n_bytes = int(said[1]), int(said[2])
        assert "100%" in cp.stderr and "msgs" in cp.stderr  # the progress bar
        assert wait_for(lambda: len(got) >= n_msgs, timeout=10)  # noqa: B023
        time.sleep(0.2)
        with lock:
            items = [(k, d) for k, d, _ in got]
            times = [t for *_, t in got]
        assert len(items) == n_msgs and sum(len(d) for _, d in items) == n_bytes
        assert {k for k, _ in items} == {data_key, status}
        # Every recorded raw sample, per stream and in order, sent at the instant it first
        # arrived: one arrival time per bundle, bundles in time order; statuses as recorded.
        samples: dict[str, list[bytes]] = {}
        arrivals = []
        for k, d in items:
            if k == data_key:
                streams = per_stream(k, d)
                t = {int(t) for _, arr in streams for t in arr["t_host_ns"]}
                assert len(t) == 1, t
                arrivals.append(t.pop())
                for topic, arr in streams:
                    samples.setdefault(topic, []).append(arr.tobytes())
        assert arrivals == sorted(arrivals) and len(arrivals) < n_msgs
        want = {k: _records(v) for k, v in recorded.items() if k != status}
        assert {k: b"".join(v) for k, v in samples.items()} == want
        assert [d for k, d in items if k == status] == recorded[status]
        spans[speed] = max(times) - min(times)
    print(f"replay: recorded span {span:.2f} s, at 1x {spans['1']:.2f} s, at 4x {spans['4']:.2f} s")
    assert 0.85 * span <= spans["1"] <= span + 0.5
    assert spans["4"] <= spans["1"] / 2.5
    sub.undeclare()
    # orientation replay, retargeted to another site, as fast as possible
    other: list[tuple[str, bytes]] = []
    sub2 = zsession.declare_subscriber(
        keys.site_all("replay-lab"), lambda s: other.append((str(s.key_expr), s.payload.to_bytes()))
    )
    cp, _ = _replay(anchor, path, "--speed", "max", "--from", "orientation", "--site", "replay-lab")
    assert cp.returncode == 0, cp.stderr
    seg = keys.bed_segment(SITE, "bed-1", "right_forearm")
    want = _recorded(path, "orientation")
    assert list(want) == [seg] and _records(want[seg]) == _records(held[seg])
    n_seg = len(_records(want[seg])) // SEGMENT.dtype.itemsize
    assert wait_for(
        lambda: sum(len(a) for k, d in list(other) for _, a in per_stream(k, d)) >= n_seg,
        timeout=10,
    )
    time.sleep(0.2)
    data_key = keys.data("replay-lab", "segment", "replay")
    assert {k for k, _ in other} == {data_key}
    got_seg = _unbundled(other, data_key)  # one stream per bundle: only one segment recorded
    assert {k: _records(v) for k, v in got_seg.items()} == {
        keys.bed_segment("replay-lab", "bed-1", "right_forearm"): _records(want[seg])
    }
    sub2.undeclare()


def _wait_line(proc: subprocess.Popen, text: str, timeout: float = 20.0) -> bool:
    """Read the process's output until a line contains `text` (the rest stays for `stop`)."""
    seen = threading.Event()

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            if text in line:
                seen.set()
                return

    threading.Thread(target=read, daemon=True).start()
    return seen.wait(timeout)


def _moved(cfg):
    """The clinic with unit u9 added to bed-2 (its left upper arm)."""
    bed2 = cfg.beds[1]
    u9 = bed2.sensors[0].model_copy(update={"unit": "u9", "segment": "left_upper_arm"})
    return cfg.model_copy(
        update={"beds": [cfg.beds[0], bed2.model_copy(update={"sensors": [*bed2.sensors, u9]})]}
    )


def test_assignment_change_at_run_time_reroutes_unit_data(tmp_path, anchor, zsession):
    from schemas.config import load_clinic_config
    from schemas.messages import AssignmentReply, RecorderHealth, from_bytes

    cfg = load_clinic_config(_clinic(tmp_path))
    moved = _moved(cfg)
    queried = threading.Event()
    current = [cfg]  # what "fusion" answers: the clinic file's assignment, then the moved one

    def on_query(q) -> None:
        q.reply(keys.assignment(SITE), AssignmentReply(ok=True, config=current[0]).to_bytes())
        queried.set()

    qbl = zsession.declare_queryable(keys.assignment(SITE), on_query)
    proc = _recorder(tmp_path, anchor)
    # At start the recorder asks fusion for the assignment in force.
    assert queried.wait(20), "the recorder did not ask for the assignment at start"
    queried.clear()
    k9 = keys.unit_imu(SITE, "u9", 0)
    pubs = _publishers(zsession, [RAW, keys.assignment_current(SITE)])

    def put_u9(x: np.ndarray) -> bytes:
        pubs[RAW].put(bundle([(IMU, "u9", 0, x)]))
        return encode(IMU, x)

    health: list[RecorderHealth] = []
    hsub = zsession.declare_subscriber(
        keys.health(SITE, "recorder", "0"),
        lambda s: health.append(from_bytes(RecorderHealth, s.payload.to_bytes())),
    )
    t0 = time.time_ns()
    put_u9(_batch(IMU, 0, 2, t0))  # nobody claims u9 yet: not recorded
    assert wait_for(lambda: any(h.unrouted >= 1 for h in health), timeout=20)
    hsub.undeclare()
    current[0] = moved
    # Fusion publishes the change (no query follows: the publication carries it).
    pubs[keys.assignment_current(SITE)].put(AssignmentReply(ok=True, config=moved).to_bytes())
    assert _wait_line(proc, "sensor assignment from fusion"), "the publication was not taken"
    later = [put_u9(_batch(IMU, 2 + 2 * i, 2, t0)) for i in range(5)]
    data = tmp_path / "data"
    assert wait_for(
        lambda: (f := _session_file(data, "bed-2")) is not None and _count_on_disk(f) >= 10,
        timeout=20,
    )
    stop(proc)
    assert not queried.is_set()  # the change came by the publication
    rs = open_recording(_session_file(data, "bed-2"))
    assert _records([r.data for r in rs.records(topic=lambda t: t == k9)]) == _records(later)
    # Restarted with the same (old) clinic file, the recorder takes fusion's assignment at
    # start: u9 goes to bed-2 from its first batch, no announcement needed.
    proc = _recorder(tmp_path, anchor)
    assert queried.wait(20), "the restarted recorder did not ask for the assignment"
    # The reply may take another path than the data (through the anchor): wait until it is in.
    assert _wait_line(proc, "sensor assignment from fusion"), "the reply was not taken"
    pubs[RAW].undeclare()
    pubs = _publishers(zsession, [RAW])  # matched by the new recorder's subscriber
    again = [put_u9(_batch(IMU, 20 + 2 * i, 2, t0)) for i in range(3)]

    def second() -> Path | None:
        files = sorted((data / SITE / "bed-2").glob("*.mcap"))
        return files[-1] if len(files) >= 2 and _count_on_disk(files[-1]) >= 6 else None

    assert wait_for(lambda: second() is not None, timeout=20)
    stop(proc)
    qbl.undeclare()
    rs = open_recording(second())
    assert _records([r.data for r in rs.records(topic=lambda t: t == k9)]) == _records(again)


def test_an_assignment_changed_mid_session_is_the_next_sessions_metadata(
    tmp_path, anchor, zsession
):
    """Nobody answers the start query (the clinic file's assignment holds); fusion then
    publishes a new one: the open session keeps the metadata it started with, the next one
    (a start command) records the new assignment in `kinestream.assignment`."""
    import json

    from recording.format import META_ASSIGNMENT
    from schemas.config import load_clinic_config
    from schemas.messages import AssignmentReply, SessionCommand

    moved = _moved(load_clinic_config(_clinic(tmp_path)))
    proc = _recorder(tmp_path, anchor)
    cmd = keys.session_command(SITE, "bed-2")
    pubs = _publishers(zsession, [RAW, cmd, keys.assignment_current(SITE)])
    t0 = time.time_ns()
    pubs[RAW].put(bundle([(IMU, "u2", 0, _batch(IMU, 0, 2, t0))]))  # opens bed-2's session
    data = tmp_path / "data"
    assert wait_for(
        lambda: (f := _session_file(data, "bed-2")) is not None and _count_on_disk(f) >= 2,
        timeout=20,
    )
    first_file = _session_file(data, "bed-2")
    pubs[keys.assignment_current(SITE)].put(AssignmentReply(ok=True, config=moved).to_bytes())
    assert _wait_line(proc, "sensor assignment from fusion"), "the publication was not taken"

    def files() -> list[Path]:
        return sorted((data / SITE / "bed-2").glob("*.mcap"))

    pubs[cmd].put(SessionCommand(action="start").to_bytes())  # the next session begins
    assert wait_for(lambda: len(files()) == 2, timeout=20), "no second session"
    pubs[RAW].put(bundle([(IMU, "u9", 0, _batch(IMU, 2, 3, t0))]))
    second_file = next(f for f in files() if f != first_file)
    assert wait_for(lambda: _count_on_disk(second_file) >= 3, timeout=20)
    stop(proc)
    first, second = open_recording(first_file), open_recording(second_file)

    def units(rs) -> list[tuple[str, str]]:
        sensors = json.loads(rs.metadata[META_ASSIGNMENT]["sensors"])
        return [(s["unit"], s["segment"]) for s in sensors]

    assert units(first) == [("u2", "left_forearm")]
    assert units(second) == [("u2", "left_forearm"), ("u9", "left_upper_arm")]
    assert json.loads(second.metadata[META_ASSIGNMENT]["bed"])["sensors"][1]["unit"] == "u9"
    assert second.session_info()["trigger"] == "command"
    k9 = keys.unit_imu(SITE, "u9", 0)
    got = _records([r.data for r in second.records(topic=lambda t: t == k9)])
    assert got == encode(IMU, _batch(IMU, 2, 3, t0))[HEADER_SIZE:]
