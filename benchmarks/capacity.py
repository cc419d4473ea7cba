"""Capacity of the whole pipeline: offered load ramped through a real `kinestream run`.

    python benchmarks/capacity.py [--shape arm|body] [--beds 4,50,100,250] [--seconds 20]
                                  [--inproc-seconds 5] [--keep DIR]

Per step (one fresh `kinestream run --config clinic.toml --data DIR` each, default settings:
separate processes, MCAP with viewer channels; loopback, explicit tcp/127.0.0.1 Zenoh endpoints,
no multicast scouting) a clinic file of N beds and a sender process replaying IMC1 kind-R
datagrams to ingest's UDP port for `--seconds`, paced to real time in 1 ms bursts:

- `--shape arm`: N beds x 1 unit x 2 sensors (right upper arm, forearm) x 120 Hz, one datagram
  per unit frame;
- `--shape body`: N beds x 1 unit x 15 sensors (every segment of schemas.joints) x 120 Hz,
  datagrams <= 1472 bytes, so a frame takes two.

The sender costs little: the motion (`--cycle-s` of the simulator's Table 4 session per unit,
starting with its still pose, from a pool of `--patterns` sessions) is encoded into datagrams up
front; the replay loops over that buffer with fresh seq and t_us (fixed-width fields patched in
place, vectorised, a block at a time), so sending is one `sendmmsg` call per burst in its own
process.

Printed per step, every stage COUNTED:
- sent: the records of the datagrams the sender's system calls took;
- ingest received: the sum of `received` over its sensors in ingest's last health report
  (`kinestream/<site>/health/ingest/0`, schemas.messages.IngestHealth), with its `lost` and
  rejects, and the host-wide kernel UDP RcvbufErrors over the step (/proc/net/snmp: other users
  of the machine count too);
- recorded raw: IMU samples per bed in the bed's MCAP file(s) after the stop;
- joint: joint samples with t_ns at or after the bed's first static calibration, received live
  by a Zenoh subscriber and recorded, against every frame sent after that calibration, for
  every joint of the bed (a joint sample has its distal segment's time: each sent frame's t_us
  is mapped to the session clock by that sensor's recorded orientation (t_us, t_ns) pairs); an
  uncalibrated bed is counted from its first frame;
- latency UDP in -> joint angles on Zenoh: receive wall time - the newest t_ns of each joint
  message, p50/p90/p99 over every message of the step; with `--stages`, the same up to
  ingest's raw bundles (the newest kernel receive stamp) and fusion's segment bundles, so a
  step's latency splits by stage (each is one more subscriber: ingest and fusion send more);
- CPU ms per 1,000 samples received by ingest (= µs per sample; per 1,000 sent in the JSON too)
  of each child of `kinestream run` (utime + stime from /proc/<pid>/stat) from the start of
  sending until the pipeline has drained, and each one's CPU use (% of a core, mean and max
  over 1 s) while sending: the stage near 100 % is the bottleneck;
- in-process ceiling, same run: the first `--inproc-seconds` of the step's datagrams through
  one process on one core without Zenoh (ingest's `Ingest.process` publishing into a list,
  `FusionEngine`, the kinematics `Engine`, the `Recorder` with viewer channels), on a virtual
  clock that advances by the CPU time each round took (rounds grow under load as the services'
  do); CPU per sample, per stage too; ratio = pipeline capacity / in-process capacity =
  in-process CPU per sample / the services' CPU per sample (capacity on given cores is the
  inverse of the cost). Latency is also given from `--warmup-s` after the first datagram on.

The last line is one JSON object with every figure. Every process started here is stopped at
the end of its step (SIGINT, then SIGKILL of its process group), also on errors and Ctrl-C.
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import ctypes
import ctypes.util
import gc
import itertools
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from _local import ROOT, free_port

sys.path.insert(0, str(ROOT))

SITE = "capacity"
RATE_HZ = 120
SEQ_BASE = 1_000_000_000  # seq stays 10 digits (< 2^32) for any step length
T_US_BASE = 1_000_000_000_000  # unit clock ~11.6 days after power-on: 13 digits
SEQ_W, T_US_W = 10, 13
MAX_DATAGRAM = 1472
BURST_S = 0.001  # the sender wakes at most this often
BLOCK_S = 0.25  # seq/t_us are patched this much of a cycle at a time

ARM_SEGMENTS = (("right_upper_arm", 0), ("right_forearm", 1))  # (segment, simulator sensor)


# --- the live key space and the recordings: the only two places that know them ------------------
def joint_selector(site: str) -> str:
    """The Zenoh selector of every joint-angle message of a site: kinematics' bundles."""
    from schemas import keys

    return keys.data_any(site, "joint")


def joint_streams(key: str, payload: bytes) -> list[tuple[str, str, np.ndarray]]:
    """One joint message -> [(bed, joint id, t_ns (N,) int64)]: a bundle of JOINT streams on
    `keys.data(site, "joint", instance)` (`schemas.bundles`)."""
    from schemas import bundles

    return [(s.owner, s.name, s.samples["t_ns"]) for s in bundles.decode_streams(payload)]


@dataclass
class Recorded:
    """What one bed's recording holds, counted."""

    raw: dict[tuple[str, int], int] = field(default_factory=dict)  # (unit, sensor) -> IMU samples
    # (unit, sensor) -> (t_us, t_ns) of the fused orientation samples: the session clock map
    clock: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    joints: dict[str, np.ndarray] = field(default_factory=dict)  # joint id -> t_ns
    calibration_ns: int | None = None  # t_ns of the first accepted static calibration
    files: int = 0
    torn: int = 0


def read_recordings(bed_dir: Path) -> Recorded:
    """Count raw IMU samples per sensor, joint samples and the calibration in every MCAP file of
    a bed (one linear scan per file, recording.reader)."""
    from recording.format import BATCH_ENCODING
    from recording.reader import ScanResult, scan
    from schemas import batches, keys
    from schemas.messages import Calibration, from_bytes

    out = Recorded()
    clock: dict[tuple[str, int], list[np.ndarray]] = {}
    joints: dict[str, list[np.ndarray]] = {}
    for path in sorted(bed_dir.glob("*.mcap")):
        out.files += 1
        res = ScanResult()
        for _, ch, msg in scan(path, result=res):
            try:
                p = keys.parse(ch.topic)
            except ValueError:
                continue  # viewer channels
            leaf = p.get("leaf")
            if ch.message_encoding == BATCH_ENCODING:
                if p["scope"] == "unit" and leaf == "imu":
                    k = (p["unit"], int(p["sensor"]))
                    out.raw[k] = out.raw.get(k, 0) + batches.peek(msg.data)[1]
                elif p["scope"] == "unit" and leaf == "orientation":
                    _, a = batches.decode(msg.data, expect=batches.ORIENTATION)
                    clock.setdefault((p["unit"], int(p["sensor"])), []).append(
                        a[["t_us", "t_ns"]].copy()
                    )
                elif p["scope"] == "bed" and leaf == "joint":
                    _, a = batches.decode(msg.data, expect=batches.JOINT)
                    joints.setdefault(p["name"], []).append(a["t_ns"].copy())
            elif p["scope"] == "bed" and leaf == "calibration":
                cal = from_bytes(Calibration, msg.data)
                if cal.ok and cal.method == "static" and out.calibration_ns is None:
                    out.calibration_ns = cal.t_ns
        out.torn += res.torn
    for k, parts in clock.items():
        a = np.concatenate(parts)
        a = a[np.argsort(a["t_us"], kind="stable")]
        out.clock[k] = (a["t_us"].astype(np.int64), a["t_ns"].astype(np.int64))
    out.joints = {j: np.concatenate(v) for j, v in joints.items()}
    return out


# --- shapes, clinic file and the pre-encoded datagrams -----------------------------------------
@dataclass(frozen=True)
class Shape:
    name: str
    # per unit sensor: (segment, simulator sensor whose signals it carries: 0 upper arm, 1 forearm)
    sensors: tuple[tuple[str, int], ...]


def make_shape(name: str) -> Shape:
    from schemas.joints import SEGMENTS

    if name == "arm":
        return Shape("arm", ARM_SEGMENTS)
    # Every segment; the forearms carry forearm signals (the calibration's reference), the rest
    # alternate. Mounts follow the signals, so the still pose is a valid calibration pose.
    return Shape(
        "body",
        tuple((s, 1 if s.endswith("forearm") else i % 2) for i, s in enumerate(SEGMENTS)),
    )


def unit_id(i: int) -> str:
    return f"imocap-{i:04d}"


def bed_id(i: int) -> str:
    return f"bed-{i + 1}"


def clinic_toml(shape: Shape, beds: int, *, port: int) -> str:
    """A clinic file (docs/clinic.example.toml): one unit per bed, auto-calibration on."""
    from services.simulator.core import MOUNT_NOMINAL_DEG

    out = [f'site = "{SITE}"', "auto_calibrate = true", "", "[ingest]"]
    out += ['host = "127.0.0.1"', f"port = {port}", ""]
    for b in range(beds):
        out += ["[[beds]]", f'id = "{bed_id(b)}"', f'patient = "p-{b + 1:04d}"']
        for s, (seg, src) in enumerate(shape.sensors):
            mount = ", ".join(f"{v:g}" for v in MOUNT_NOMINAL_DEG[src])
            out += ["[[beds.sensors]]", f'unit = "{unit_id(b)}"', f"sensor = {s}"]
            out += [f'segment = "{seg}"', f"mount_deg = [{mount}]"]
        out.append("")
    return "\n".join(out)


def patterns(shape: Shape, n: int, cycle_s: float) -> list[list[list[str]]]:
    """`n` motion patterns: [pattern][unit sensor][frame] -> the R value fields (6 digits),
    from simulated Table 4 sessions (5 s still pose first) of `cycle_s` at RATE_HZ."""
    from services.simulator.core import simulate_session
    from services.simulator.wire import sensor_values

    out = []
    per = math.ceil(len(shape.sensors) / 2)  # a session gives two sensors
    for p in range(n):
        sessions = [
            simulate_session(rate_hz=RATE_HZ, seed=1000 * p + k, duration_s=cycle_s)
            for k in range(per)
        ]
        rng = np.random.default_rng(p)
        vals = []
        for i, (_, src) in enumerate(shape.sensors):
            sess = sessions[i // 2]
            v = sensor_values(sess, sensor=src, kind="R", q_noise_deg=0.0, rng=rng)
            vals.append(v[: round(cycle_s * RATE_HZ)])
        out.append(vals)
    return out


def put_digits(buf: np.ndarray, pos: np.ndarray, values: np.ndarray, width: int) -> None:
    """Write `values` (R,) as exactly `width` decimal digits at byte offsets `pos` (R,) of
    `buf` (uint8). The caller keeps every value within `width` digits."""
    p10 = 10 ** np.arange(width - 1, -1, -1, dtype=np.int64)
    digits = (values.astype(np.int64)[:, None] // p10) % 10 + 48
    buf[pos[:, None] + np.arange(width)] = digits.astype(np.uint8)


@dataclass
class Wire:
    """One cycle of every unit's datagrams, in send order, as one byte buffer.

    `buf` uint8; datagram d is buf[off[d]:off[d+1]], due `due[d]` s into the cycle, of unit
    `unit[d]` with `nrec[d]` records. Record r (datagram order) has its seq field at byte
    `seq_pos[r]`, its t_us at `t_pos[r]`, and in cycle c carries seq0[r] + c * frames and
    t0[r] + c * cycle_us. `t_us0[u]` unit u's t_us of frame 0 (frame k: + round(k * 1e6 / rate)).
    """

    buf: np.ndarray
    off: np.ndarray
    due: np.ndarray
    unit: np.ndarray
    nrec: np.ndarray
    seq_pos: np.ndarray
    t_pos: np.ndarray
    seq0: np.ndarray
    t0: np.ndarray
    t_us0: np.ndarray
    frames: int
    cycle_us: int
    cycle_s: float
    sensors: int

    def datagrams(self, n: int | None = None) -> list[bytes]:
        off = self.off.tolist()
        raw = self.buf.tobytes()
        return [raw[off[d] : off[d + 1]] for d in range(len(self.due) if n is None else n)]

    def patch(self, cycle: int, r0: int = 0, r1: int | None = None) -> None:
        """Set records r0..r1-1 to their seq and t_us of `cycle`."""
        sl = slice(r0, r1)
        put_digits(self.buf, self.seq_pos[sl], self.seq0[sl] + cycle * self.frames, SEQ_W)
        put_digits(self.buf, self.t_pos[sl], self.t0[sl] + cycle * self.cycle_us, T_US_W)


def pack(records: list[bytes], limit: int = MAX_DATAGRAM) -> list[list[int]]:
    """Greedy split of one frame's records into datagrams of at most `limit` bytes (records
    joined by newlines): lists of record indices."""
    out: list[list[int]] = [[]]
    size = 0
    for i, r in enumerate(records):
        add = len(r) + (1 if out[-1] else 0)
        if out[-1] and size + add > limit:
            out.append([])
            size, add = 0, len(r)
        out[-1].append(i)
        size += add
    return out


def build_wire(shape: Shape, units: int, *, cycle_s: int, n_patterns: int, seed: int) -> Wire:
    frames = int(cycle_s * RATE_HZ)
    cycle_us = cycle_s * 1_000_000
    pats = patterns(shape, min(units, n_patterns), cycle_s)
    rng = np.random.default_rng(seed)
    period_us = 1e6 / RATE_HZ
    k_us = np.round(np.arange(frames) * period_us).astype(np.int64)
    dgrams: list[tuple[float, int, bytes, list[tuple[int, int, int, int]]]] = []
    n_s = len(shape.sensors)
    t_us0 = T_US_BASE + rng.integers(0, 10**11, units)
    for u in range(units):
        uid = unit_id(u)
        vals = pats[u % len(pats)]
        seq0 = SEQ_BASE + rng.integers(0, SEQ_BASE, n_s)
        phase = rng.uniform(0.0, 1.0 / RATE_HZ)  # units are not in step
        heads = [f"IMC1,{uid},{s}," for s in range(n_s)]
        for k in range(frames):
            t = int(t_us0[u] + k_us[k])
            recs = [
                f"{heads[s]}{seq0[s] + k},{t},R,{vals[s][k]}".encode("ascii") for s in range(n_s)
            ]
            for idx in pack(recs):
                meta, pos = [], 0
                for i in idx:
                    h = len(heads[i])
                    meta.append((pos + h, pos + h + SEQ_W + 1, int(seq0[i] + k), t))
                    pos += len(recs[i]) + 1
                dgrams.append((phase + k / RATE_HZ, u, b"\n".join(recs[i] for i in idx), meta))
    dgrams.sort(key=lambda d: d[0])
    lens = np.array([len(d[2]) for d in dgrams], dtype=np.int64)
    off = np.concatenate([[0], np.cumsum(lens)])
    buf = np.frombuffer(b"".join(d[2] for d in dgrams), dtype=np.uint8).copy()
    meta = [(off[j] + a, off[j] + b, s, t) for j, d in enumerate(dgrams) for a, b, s, t in d[3]]
    m = np.array(meta, dtype=np.int64).reshape(-1, 4)
    return Wire(
        buf=buf,
        off=off,
        due=np.array([d[0] for d in dgrams]),
        unit=np.array([d[1] for d in dgrams], dtype=np.int32),
        nrec=np.array([len(d[3]) for d in dgrams], dtype=np.int32),
        seq_pos=m[:, 0],
        t_pos=m[:, 1],
        seq0=m[:, 2],
        t0=m[:, 3],
        t_us0=t_us0.astype(np.int64),
        frames=frames,
        cycle_us=cycle_us,
        cycle_s=float(cycle_s),
        sensors=n_s,
    )


def save_wire(w: Wire, path: Path) -> None:
    np.savez(path, **{k: getattr(w, k) for k in Wire.__dataclass_fields__})


def load_wire(path: Path) -> Wire:
    with np.load(path) as z:
        d = {k: z[k] for k in z.files}
    for k in ("frames", "cycle_us", "sensors"):
        d[k] = int(d[k])
    d["cycle_s"] = float(d["cycle_s"])
    return Wire(**d)


# --- the sender process --------------------------------------------------------------------------
class BatchSend:
    """Datagrams d of the wire's buffer sent by index ranges, with Linux `sendmmsg` (one
    system call per burst: on two shared cores the sender's per-call cost is CPU the pipeline
    under test would otherwise have) on a connected socket; `send` per datagram elsewhere.
    The buffer is patched in place between cycles, so the headers point into it once."""

    def __init__(self, sock: socket.socket, buf: np.ndarray, off: list[int]) -> None:
        from services.ingest.udp import Iovec, Mmsghdr  # ingest's recvmmsg structures

        self.sock, self.off, self.mv = sock, off, memoryview(buf)
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        self._mmsg = getattr(libc, "sendmmsg", None)
        if self._mmsg is None:
            return
        self._mmsg.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int]
        n = len(off) - 1
        self._iov = (Iovec * n)()
        self._msgs = (Mmsghdr * n)()
        base, iov0, size = buf.ctypes.data, ctypes.addressof(self._iov), ctypes.sizeof(Iovec)
        for d in range(n):
            self._iov[d].base, self._iov[d].len = base + off[d], off[d + 1] - off[d]
            self._msgs[d].hdr.iov, self._msgs[d].hdr.iovlen = iov0 + d * size, 1
        self._m0, self._msize = ctypes.addressof(self._msgs), ctypes.sizeof(Mmsghdr)

    def send(self, lo: int, hi: int) -> list[int]:
        """Send datagrams lo..hi-1; returns those that failed."""
        failed = []
        if self._mmsg is None:
            for d in range(lo, hi):
                try:
                    self.sock.send(self.mv[self.off[d] : self.off[d + 1]])
                except OSError:
                    failed.append(d)
            return failed
        fd, d = self.sock.fileno(), lo
        while d < hi:
            k = self._mmsg(fd, self._m0 + d * self._msize, min(hi - d, 1024), 0)
            if k < 0:  # the datagram at d failed (errno): count it, go on with the next
                failed.append(d)
                k = 1
            d += k
        return failed


def sender_main(wire_path: str, port: int, seconds: float, out_path: str) -> int:
    """Replay the wire to 127.0.0.1:port for `seconds` in real time; write the counts."""
    w = load_wire(Path(wire_path))
    off, due = w.off.tolist(), w.due.tolist()
    n_d = len(due)
    rec_start = np.concatenate([[0], np.cumsum(w.nrec)]).tolist()  # datagram -> first record
    edges = np.searchsorted(w.due, np.arange(0.0, w.cycle_s + BLOCK_S, BLOCK_S)).tolist()
    blocks = [(a, b) for a, b in itertools.pairwise(edges) if b > a]
    if edges[-1] < n_d:
        blocks.append((edges[-1], n_d))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
    sock.connect(("127.0.0.1", port))
    sender = BatchSend(sock, w.buf, off)
    failed: list[tuple[int, int]] = []  # (cycle, datagram)
    n_cycles = math.ceil(seconds / w.cycle_s)
    print("ready", flush=True)
    sys.stdin.readline()
    gc.disable()
    cpu0 = time.process_time()
    t0_wall = time.time_ns()
    t0 = time.perf_counter()
    late_max = 0.0
    sent = 0
    last_c, last_d = 0, 0
    for c in range(n_cycles):
        base = c * w.cycle_s
        end_due = seconds - base  # this cycle's datagrams due before the end of the step
        for lo, hi in blocks:
            if due[lo] >= end_due:
                break
            if c:
                w.patch(c, rec_start[lo], rec_start[hi])
            i = lo
            hi = min(hi, bisect.bisect_left(due, end_due, lo, hi))
            while i < hi:
                now = time.perf_counter() - t0 - base
                if due[i] > now:
                    time.sleep(max(due[i] - now, BURST_S))
                    continue
                j = bisect.bisect_right(due, now, i, hi)
                late_max = max(late_max, now - due[i])
                failed += [(c, d) for d in sender.send(i, j)]
                sent += j - i
                i = j
            last_c, last_d = c, hi
    t_end_wall = time.time_ns()
    cpu = time.process_time() - cpu0
    # Per unit: the records of every datagram sent (whole cycles, then the last one's part);
    # the datagrams of a frame share its due time, so a frame is sent whole or not at all.
    n_u = len(w.t_us0)
    attempted = np.bincount(w.unit, weights=w.nrec, minlength=n_u) * last_c
    attempted += np.bincount(w.unit[:last_d], weights=w.nrec[:last_d], minlength=n_u)
    records = attempted.copy()
    for _, d in failed:
        records[w.unit[d]] -= w.nrec[d]
    doc = {
        "datagrams": sent - len(failed),
        "failed": len(failed),
        "records": int(records.sum()),
        "records_per_unit": records.astype(int).tolist(),
        "frames_per_unit": (attempted // w.sensors).astype(int).tolist(),
        "late_max_s": late_max,
        "t0_wall_ns": t0_wall,
        "t_end_wall_ns": t_end_wall,
        "cpu_s": cpu,
    }
    Path(out_path).write_text(json.dumps(doc))
    return 0


# --- the in-process ceiling ----------------------------------------------------------------------
class _Sink:
    """What `Ingest` gives to publish, until the next stage takes it."""

    def __init__(self) -> None:
        self.out: list[tuple[str, bytes]] = []


class InProcess:
    """The pipeline's work in one process on one core, without Zenoh: each message handed to
    the next stage as its service edge would (`Ingest.process` publishing into a list,
    `FusionEngine.handle_bundle` and passes, the kinematics `Engine`, the `Recorder`).

    Timing as a dedicated core would see it: a virtual clock advances by the CPU time each
    round of work took (at least `ROUND_NS`, the idle wake-up), so data arriving meanwhile
    waits for the next round, and rounds grow under load exactly as the services' do; the
    shortest round is ingest's batching window for the clinic's sensors (at least 5 ms)."""

    FUSION_TICK_NS = 20_000_000  # fusion's process_interval_s (timers, auto-calibration)
    TICK_NS = 50_000_000  # kinematics' and the recorder's timers

    def __init__(self, clinic: Path, data_dir: Path) -> None:
        from schemas import keys
        from schemas.config import load_clinic_config
        from services.fusion.engine import FusionEngine
        from services.fusion.settings import FusionSettings
        from services.ingest.batcher import DrainPolicy
        from services.ingest.core import Ingest
        from services.ingest.settings import IngestSettings
        from services.kinematics.engine import Engine
        from services.kinematics.settings import KinematicsSettings
        from services.recorder.recorder import Recorder
        from services.recorder.settings import RecorderSettings

        cfg = load_clinic_config(clinic)
        self.keys = keys
        self.sink = _Sink()
        ingest = IngestSettings(site=SITE)
        self.ingest = Ingest(ingest)
        self.max_drain = ingest.max_drain  # datagrams per `Ingest.process`
        policy = DrainPolicy(
            flush_ms=ingest.flush_ms,
            batch_ms=ingest.batch_ms,
            batch_per_sensor_ms=ingest.batch_per_sensor_ms,
        )
        sensors = sum(len(b.sensors) for b in cfg.beds)
        self.round_ns = max(5_000_000, policy.window_ns(sensors=sensors))
        self.fusion = FusionEngine(cfg, FusionSettings(site=SITE))
        self.kin = Engine(KinematicsSettings(site=SITE))
        self.rec = Recorder(RecorderSettings(site=SITE, data_dir=data_dir), config=cfg)
        self.rec_ns = self.kin_ns = 0  # CPU ns in the recorder, in kinematics' input

    def record(self, key: str, payload: bytes, now: int) -> None:
        t = time.thread_time_ns()
        parts = key.split("/")  # the recorder edge's dispatch (services/recorder/service.py)
        if len(parts) == 5 and parts[2] == "data":
            self.rec.handle_bundle(parts[3], payload, now)
        else:
            self.rec.handle(key, payload, now)
        self.rec_ns += time.thread_time_ns() - t

    def fusion_out(self, now: int) -> None:
        from services.fusion.outputs import BatchesOut, CalibrationOut, EventOut

        k = self.keys
        for o in self.fusion.drain_batches():
            if isinstance(o, BatchesOut):
                ori, seg = o.bundles()
                self.record(k.data(SITE, "orientation", "0"), ori, now)
                self.record(k.data(SITE, "segment", "0"), seg, now)
                t = time.thread_time_ns()
                self.kin.on_segments(seg, now_ns=now)
                self.kin_ns += time.thread_time_ns() - t
            elif isinstance(o, CalibrationOut):
                key, payload = k.bed_calibration(SITE, o.msg.bed), o.msg.to_bytes()
                self.record(key, payload, now)
                self.kin.on_calibration(key, payload)
            elif isinstance(o, EventOut):
                self.record(k.bed_event(SITE, o.msg.bed), o.msg.to_bytes(), now)

    def run(self, datagrams: list[bytes], due_s: np.ndarray, *, t0_ns: int) -> dict:
        """Every datagram through, then 1 s of virtual time without data (stale buffers
        flushed); then, untimed, the recorder closes its files. Returns CPU s, per stage too,
        and counts; `lag_s`: how long after its arrival the last datagram was through ingest
        (beyond a few rounds: one core did not keep up)."""
        t_host = (t0_ns + np.rint(due_s * 1e9)).astype(np.int64).tolist()
        src = [("127.0.0.1", 7700)] * self.max_drain
        n = len(datagrams)
        end = (t_host[-1] if n else t0_ns) + 1_000_000_000
        i = 0
        now = t0_ns
        next_fusion = next_tick = now
        lag = None
        clock = time.thread_time_ns
        gc.collect()
        cpu0 = time.process_time()
        spent = dict.fromkeys(("ingest", "fusion", "kinematics", "recorder"), 0)
        while now <= end:
            c0 = clock()
            j = bisect.bisect_right(t_host, now, i, n)
            for a in range(i, j, self.max_drain):
                b = min(a + self.max_drain, j)
                self.sink.out += self.ingest.process(datagrams[a:b], t_host[a:b], src[: b - a])
            i = j
            c1 = clock()
            spent["ingest"] += c1 - c0
            r0 = self.rec_ns
            for _, payload in self.sink.out:
                self.fusion.handle_bundle(payload, now_ns=now)
            for key, payload in self.sink.out:
                self.record(key, payload, now)
            got = bool(self.sink.out)
            self.sink.out.clear()
            if now >= next_fusion:
                self.fusion.tick(now)
                next_fusion = now + self.FUSION_TICK_NS
            elif got:
                self.fusion.process(now)
            self.fusion_out(now)
            c3 = clock()
            spent["fusion"] += c3 - c1 - (self.rec_ns - r0) - self.kin_ns
            spent["kinematics"] += self.kin_ns
            r0, self.kin_ns = self.rec_ns, 0
            for key, payload in self.kin.process(now_ns=now):
                self.record(key, payload, now)
            if now >= next_tick:
                for key, payload in self.kin.tick(now_ns=now):
                    self.record(key, payload, now)
                t = clock()
                self.rec.tick()
                self.rec_ns += clock() - t
                next_tick = now + self.TICK_NS
            c4 = clock()
            spent["kinematics"] += c4 - c3 - (self.rec_ns - r0)
            now += max(c4 - c0, self.round_ns)
            if lag is None and i == n:  # the round that took the last datagram is done
                lag = (now - t_host[-1]) / 1e9 if n else 0.0
        spent["recorder"] = self.rec_ns
        cpu = time.process_time() - cpu0
        self.rec.close("shutdown")  # not timed: the pipeline's window ends before its stop
        return {
            "cpu_s": cpu,
            "samples": sum(len(p.split(b"\n")) for p in datagrams),
            "joint_samples": sum(b.angles_out for b in self.kin.beds.values()),
            "write_errors": len(self.rec.errors),
            "lag_s": lag,
            "stage_cpu_s": {k: v / 1e9 for k, v in spent.items()},
        }


def in_process(wire: Wire, clinic: Path, data_dir: Path, seconds: float) -> dict:
    n = int(np.searchsorted(wire.due, min(seconds, wire.cycle_s)))
    dgrams = wire.datagrams(n)
    return InProcess(clinic, data_dir).run(dgrams, wire.due[:n], t0_ns=time.time_ns())


# --- processes ------------------------------------------------------------------------------------
_TICK = os.sysconf("SC_CLK_TCK")


def children(pid: int) -> dict[int, str]:
    """pid -> name (`ingest`, `fusion`, ...) of the direct children of a process (/proc)."""
    kids: dict[int, str] = {}
    for task in Path(f"/proc/{pid}/task").glob("*"):
        with contextlib.suppress(OSError):
            for p in map(int, (task / "children").read_text().split()):
                kids[p] = _service_name(p)
    return kids


def _service_name(pid: int) -> str:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return "?"
    i = argv.index(b"services.cli") if b"services.cli" in argv else -1
    return argv[i + 1].decode() if 0 <= i < len(argv) - 1 else "?"


def cpu_s(pid: int) -> float:
    """utime + stime of a process, s (NaN once it is gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return float("nan")
    fields = stat[stat.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / _TICK  # fields 14 and 15 of proc(5)


def udp_rcvbuf_errors() -> int:
    """Host-wide UDP receive-buffer drops (/proc/net/snmp `Udp: RcvbufErrors`)."""
    lines = [ln.split() for ln in Path("/proc/net/snmp").read_text().splitlines()]
    head, vals = [ln for ln in lines if ln[0] == "Udp:"][:2]
    return int(vals[head.index("RcvbufErrors")])


def start_time(pid: int) -> int | None:
    """The process's start time (clock ticks after boot; None once gone): with the pid, an
    identity that a recycled pid does not share."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat[stat.rindex(")") + 2 :].split()[19])  # field 22 of proc(5)


def kill_group(pid: int, sig: int = signal.SIGKILL) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, sig)


class CpuSampler(threading.Thread):
    """Each service's CPU use, % of one core, every `period_s` while the step runs: which one
    saturates (the bottleneck) shows as a service near 100 %."""

    def __init__(self, kids: dict[int, str], period_s: float = 1.0) -> None:
        super().__init__(daemon=True, name="cpu-sampler")
        self.kids, self.period_s = kids, period_s
        self.done = threading.Event()
        self.use: dict[str, list[float]] = {n: [] for n in kids.values()}

    def run(self) -> None:
        last = {p: cpu_s(p) for p in self.kids}
        t = time.monotonic()
        while not self.done.wait(self.period_s):
            now = {p: cpu_s(p) for p in self.kids}
            dt, t = time.monotonic() - t, time.monotonic()
            for p, name in self.kids.items():
                self.use[name].append(100.0 * (now[p] - last[p]) / dt)
            last = now

    def summary(self) -> dict[str, dict[str, float]]:
        self.done.set()
        self.join(timeout=5)
        return {
            n: {"mean": float(np.mean(u)), "max": float(np.max(u))}
            for n, u in self.use.items()
            if u
        }


class Pipeline:
    """`kinestream run` on its own anchor; stopped with SIGINT, killed if it does not stop."""

    def __init__(
        self, clinic: Path, data: Path, anchor: str, log: Path, extra: tuple[str, ...] = ()
    ) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "run", "--config", str(clinic),
             "--data", str(data), "--connect", anchor, "--log-level", "WARNING", *extra],
            cwd=ROOT, stdout=log.open("w"), stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
        self.kids: dict[int, str] = {}  # every child seen, so none is left behind
        self.started: dict[int, int | None] = {}  # child pid -> its start time

    def refresh(self) -> dict[int, str]:
        for p, name in children(self.proc.pid).items():
            if p not in self.kids:
                self.kids[p], self.started[p] = name, start_time(p)
        return {p: n for p, n in self.kids.items() if Path(f"/proc/{p}").exists()}

    def stop(self, timeout_s: float) -> float:
        """SIGINT, wait; then SIGKILL whatever is left (each child is its own session leader,
        so its group is its pid). Returns how long the stop took."""
        t0 = time.monotonic()
        if self.proc.poll() is None:
            self.refresh()
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(signal.SIGINT)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=timeout_s)
        if self.proc.poll() is None:
            kill_group(self.proc.pid)
        for p in self.kids:  # each its own session leader; only if the pid is still ours
            if self.started[p] is not None and start_time(p) == self.started[p]:
                kill_group(p)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=5)
        return time.monotonic() - t0


class Sender:
    """The sender process: loads its wire, says ready, sends on `go()`."""

    def __init__(self, wire: Path, port: int, seconds: float, out: Path) -> None:
        self.out = out
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--sender", str(wire), str(port),
             str(seconds), str(out)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, start_new_session=True,
        )  # fmt: skip
        assert self.proc.stdout is not None
        if self.proc.stdout.readline().strip() != "ready":
            raise RuntimeError("the sender did not start")

    def go(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write("\n")
        self.proc.stdin.flush()

    def result(self, timeout_s: float) -> dict:
        self.proc.wait(timeout=timeout_s)
        return json.loads(self.out.read_text())

    def kill(self) -> None:
        if self.proc.poll() is None:
            kill_group(self.proc.pid)
            self.proc.wait(timeout=5)


def wait_port(port: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s, contextlib.suppress(OSError):
            s.connect(("127.0.0.1", port))
            return
        time.sleep(0.05)
    raise RuntimeError(f"nothing listens on tcp/127.0.0.1:{port} after {timeout_s:g} s")


# --- live observation -----------------------------------------------------------------------------
class Live:
    """A Zenoh client of the site: joint messages (kept raw, decoded after the step), health
    reports and calibrations. The callbacks only append: the step's CPU goes to the pipeline."""

    def __init__(self, anchor: str, *, stages: bool = False) -> None:
        from runtime.transport import ZenohSettings, open_session
        from schemas import keys

        self.session = open_session(ZenohSettings(connect=[anchor], listen=["tcp/127.0.0.1:0"]))
        self.lock = threading.Lock()
        self.joints: list[tuple[int, str, bytes]] = []
        self.health: dict[str, tuple[int, dict]] = {}  # service/instance -> (recv ns, report)
        self.calibrations: dict[str, int] = {}  # bed -> t_ns of its first static calibration
        self.changed = threading.Condition(self.lock)
        # With `stages`: every raw (ingest) and segment (fusion) bundle too, (recv ns, payload).
        self.stage_msgs: dict[str, list[tuple[int, bytes]]] = {}
        self.subs = [
            self.session.declare_subscriber(joint_selector(SITE), self._on_joint),
            self.session.declare_subscriber(keys.health_any(SITE), self._on_health),
            self.session.declare_subscriber(
                keys.bed_leaf_any(SITE, "calibration"), self._on_calibration
            ),
        ]
        for stage in ("raw", "segment") if stages else ():
            got = self.stage_msgs.setdefault(stage, [])
            self.subs.append(
                self.session.declare_subscriber(
                    keys.data_any(SITE, stage),
                    lambda s, got=got: got.append((time.time_ns(), s.payload.to_bytes())),
                )
            )

    def _on_joint(self, sample) -> None:
        self.joints.append((time.time_ns(), str(sample.key_expr), sample.payload.to_bytes()))

    def _on_health(self, sample) -> None:
        parts = str(sample.key_expr).split("/")
        doc = json.loads(sample.payload.to_bytes())
        with self.changed:
            self.health[f"{parts[-2]}/{parts[-1]}"] = (time.time_ns(), doc)
            self.changed.notify_all()

    def _on_calibration(self, sample) -> None:
        doc = json.loads(sample.payload.to_bytes())
        if doc.get("ok") and doc.get("method", "static") == "static":
            with self.lock:
                self.calibrations.setdefault(str(sample.key_expr).split("/")[-2], doc["t_ns"])

    def wait(self, pred, timeout_s: float) -> bool:
        """Wait (on health reports) until `pred(self.health)` holds."""
        with self.changed:
            return self.changed.wait_for(lambda: pred(self.health), timeout_s)

    def close(self) -> None:
        for s in self.subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        self.session.close()


# --- one step -------------------------------------------------------------------------------------
def percentiles(values: np.ndarray) -> dict[str, float]:
    """p50/p90/p99/max of `values` (NaN when empty)."""
    if not len(values):
        return {k: float("nan") for k in ("p50", "p90", "p99", "max")}
    p50, p90, p99 = np.percentile(values, [50, 90, 99])
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(values.max())}


def stage_latency(msgs: list[tuple[int, bytes]], since_ns: int) -> np.ndarray:
    """Receive time - the newest sample time of each bundle received at or after `since_ns`
    (ns): t_host_ns for raw streams (the kernel's receive stamp), t_ns (session clock) else."""
    from schemas.bundles import iter_raw

    out = []
    for t_rx, payload in msgs:
        if t_rx < since_ns:
            continue
        newest = None
        for s in iter_raw(payload):
            a = np.frombuffer(s.records, dtype=s.kind.dtype, count=s.n)
            t = a["t_host_ns"] if "t_host_ns" in a.dtype.names else a["t_ns"]
            newest = int(t.max()) if newest is None else max(newest, int(t.max()))
        if newest is not None:
            out.append(t_rx - newest)
    return np.array(out, dtype=np.int64)


def frames_after(t_us: np.ndarray, clock: tuple[np.ndarray, np.ndarray] | None, cal_ns: int | None):
    """How many of a unit's sent frames (unit clock `t_us`) fall at or after `cal_ns` on the
    session clock; `clock` the recorded (t_us, t_ns) pairs of one of its sensors."""
    if cal_ns is None:
        return len(t_us)
    if clock is None or not len(clock[0]):
        return 0
    # Relative to the clock's first t_ns: float64 has 53 bits, and session times of ~1.8e18 ns
    # would round to 256 ns, so a frame just before the calibration could count as after it.
    base = int(clock[1][0])
    rel = np.interp(t_us, clock[0], (clock[1] - base).astype(np.float64))
    return int((rel >= cal_ns - base).sum())


def run_step(a, shape: Shape, beds: int, root: Path) -> dict:
    from schemas.joints import joints_for, split_joint_id

    root.mkdir(parents=True)
    udp, anchor_port = free_port(socket.SOCK_DGRAM), free_port()
    anchor = f"tcp/127.0.0.1:{anchor_port}"
    clinic = root / "clinic.toml"
    clinic.write_text(clinic_toml(shape, beds, port=udp))
    t_build = time.monotonic()
    wire = build_wire(shape, beds, cycle_s=a.cycle_s, n_patterns=a.patterns, seed=beds)
    save_wire(wire, root / "wire.npz")
    t_build = time.monotonic() - t_build
    sensor_of = {seg: i for i, (seg, _) in enumerate(shape.sensors)}
    joint_ids = joints_for(list(sensor_of))
    distal = {}  # joint id -> the unit sensor on its distal segment
    for j in joint_ids:
        side, joint = split_joint_id(j)
        distal[j] = sensor_of[joint.segments(side)[1]]
    offered = beds * len(shape.sensors) * RATE_HZ
    print(
        f"\n== {shape.name}: {beds} beds x 1 unit x {len(shape.sensors)} sensors x {RATE_HZ} Hz"
        f" = {offered:,} samples/s offered for {a.seconds:g} s "
        f"({len(wire.due) / a.cycle_s:,.0f} datagrams/s; wire built in {t_build:.1f} s)",
        flush=True,
    )
    pipe = live = sender = None
    try:
        pipe = Pipeline(clinic, root / "data", anchor, root / "run.log", tuple(a.run_args))
        wait_port(anchor_port, 30.0)
        live = Live(anchor, stages=a.stages)
        services = ("ingest/0", "fusion/0", "kinematics/0", "recorder/0")
        if not live.wait(lambda h: all(s in h for s in services), 60.0):
            raise RuntimeError(f"services did not report: {sorted(live.health)}; see run.log")
        sender = Sender(root / "wire.npz", udp, a.seconds, root / "sent.json")
        kids = pipe.refresh()
        cpu0 = {p: cpu_s(p) for p in kids} | {pipe.proc.pid: cpu_s(pipe.proc.pid)}
        me0, drops0 = time.process_time(), udp_rcvbuf_errors()
        load0 = os.getloadavg()[0]
        sampler = CpuSampler(kids)
        sampler.start()
        t_go = time.monotonic()
        sender.go()
        sent = sender.result(a.seconds + 60.0)
        t_sent_ns = time.time_ns()
        use = sampler.summary()  # while sending
        load1 = os.getloadavg()[0]
        # Drained: no joint message for 1 s and the recorder's queue empty in a report after.
        deadline = time.monotonic() + a.drain_s
        last = -1
        while time.monotonic() < deadline:
            n = len(live.joints)
            rec = live.health.get("recorder/0", (0, {}))
            if n == last and rec[0] > t_sent_ns and rec[1].get("queue", 1) == 0:
                break
            last = n
            time.sleep(1.0)
        drained = time.monotonic() < deadline
        window_s = time.monotonic() - t_go
        kids = pipe.refresh()
        cpu = {p: cpu_s(p) - cpu0.get(p, 0.0) for p in cpu0}
        me, drops = time.process_time() - me0, udp_rcvbuf_errors() - drops0
        # The last ingest report counts everything it received (reports come every second).
        t_asked = time.time_ns()
        live.wait(lambda h: h.get("ingest/0", (0,))[0] > t_asked, 3.0)
        health = {k: v[1] for k, v in live.health.items()}
        stop_s = pipe.stop(a.stop_s)
        joints_live = list(live.joints)
        stage_msgs = {k: list(v) for k, v in live.stage_msgs.items()}
        calibrations = dict(live.calibrations)
    finally:
        if sender is not None:
            sender.kill()
        if live is not None:
            live.close()
        if pipe is not None:
            pipe.stop(5.0)
    log = (root / "run.log").read_text(errors="replace")

    # --- counting --------------------------------------------------------------------------
    ing = health.get("ingest/0", {})
    received = sum(s.get("received", 0) for s in ing.get("sensors", []))
    lost = sum(s.get("lost", 0) for s in ing.get("sensors", []))
    live_t: dict[str, list[np.ndarray]] = {}
    lat = []
    for t_rx, key, payload in joints_live:
        streams = joint_streams(key, payload)
        newest = max((int(t.max()) for _, _, t in streams if len(t)), default=None)
        if newest is not None:
            lat.append((t_rx, t_rx - newest))
        for bed, _, t in streams:
            live_t.setdefault(bed, []).append(t)
    lat_a = np.array(lat, dtype=np.int64).reshape(-1, 2)
    np.save(root / "latency_ns.npy", lat_a)  # (receive ns, latency ns) per joint message
    steady_from = sent["t0_wall_ns"] + int(a.warmup_s * 1e9)
    steady = lat_a[lat_a[:, 0] >= steady_from, 1]
    stage_ms = {
        stage: {k: v / 1e6 for k, v in percentiles(stage_latency(msgs, steady_from)).items()}
        for stage, msgs in stage_msgs.items()
    }
    per_bed = []
    k_us = np.round(np.arange(max(sent["frames_per_unit"], default=0)) * (1e6 / RATE_HZ))
    for b in range(beds):
        r = read_recordings(root / "data" / SITE / bed_id(b))
        cal = calibrations.get(bed_id(b), r.calibration_ns)
        n_frames = sent["frames_per_unit"][b]
        t_us = wire.t_us0[b] + k_us[:n_frames].astype(np.int64)
        # A joint sample carries its distal segment's time: map through that sensor's clock.
        expected = sum(
            frames_after(t_us, r.clock.get((unit_id(b), distal[j])), cal) for j in joint_ids
        )
        lt = np.concatenate(live_t.get(bed_id(b), [np.zeros(0, np.int64)]))
        rt = np.concatenate([*r.joints.values(), np.zeros(0, np.int64)])
        since = cal if cal is not None else np.iinfo(np.int64).min
        per_bed.append(
            {
                "bed": bed_id(b),
                "sent": sent["records_per_unit"][b],
                "recorded_raw": sum(r.raw.values()),
                "calibrated": cal is not None,
                "joint_expected": expected,
                "joint_live": int((lt >= since).sum()),
                "joint_recorded": int((rt >= since).sum()),
                "files": r.files,
                "torn": r.torn,
            }
        )
    names: dict[str, float] = {}
    for p, c in cpu.items():
        name = "run" if p == pipe.proc.pid else kids.get(p, pipe.kids.get(p, "?"))
        names[name] = names.get(name, 0.0) + c
    total = sent["records"]
    # Cost per sample the pipeline actually took in (what ingest received; = sent when nothing
    # is lost), so that loss does not make it look cheap.
    took = received or total
    per_k = {n: 1e6 * c / took for n, c in sorted(names.items())} if took else {}
    per_k_sent = {n: 1e6 * c / total for n, c in sorted(names.items())} if total else {}
    services_cpu = sum(c for n, c in names.items() if n != "run")

    # --- the in-process ceiling on the same datagrams ----------------------------------------
    ip = in_process(wire, clinic, root / "inproc", a.inproc_seconds)
    ip_dirs = sorted((root / "inproc" / SITE).glob("*"))
    ip_rec = [read_recordings(d) for d in ip_dirs]  # it did the whole work: count it too
    ip["recorded_raw"] = sum(sum(r.raw.values()) for r in ip_rec)
    ip["recorded_joint"] = sum(sum(map(len, r.joints.values())) for r in ip_rec)
    ip_us = 1e6 * ip["cpu_s"] / ip["samples"]
    pipe_us = 1e6 * services_cpu / took if took else float("nan")

    def share(key: str) -> float:
        return sum(x[key] for x in per_bed)

    out = {
        "shape": shape.name,
        "beds": beds,
        "sensors_per_unit": len(shape.sensors),
        "rate_hz": RATE_HZ,
        "seconds": a.seconds,
        "warmup_s": a.warmup_s,
        "offered_samples_s": offered,
        "datagrams_s": len(wire.due) / a.cycle_s,
        "sent": total,
        "sent_datagrams": sent["datagrams"],
        "send_failed": sent["failed"],
        "sender_late_max_ms": 1e3 * sent["late_max_s"],
        "sender_cpu_s": sent["cpu_s"],
        "ingest_received": received,
        "ingest_lost": lost,
        "ingest_rejected": sum(ing.get("rejected", {}).values()),
        "kernel_rcvbuf_errors": drops,
        "recorded_raw": share("recorded_raw"),
        "worst_bed_raw": min((x["recorded_raw"] / max(x["sent"], 1) for x in per_bed), default=0),
        "beds_calibrated": sum(x["calibrated"] for x in per_bed),
        "joint_expected": share("joint_expected"),
        "joint_live": share("joint_live"),
        "joint_recorded": share("joint_recorded"),
        "worst_bed_joint": min(
            (x["joint_recorded"] / max(x["joint_expected"], 1) for x in per_bed), default=0
        ),
        "latency_ms": {k: v / 1e6 for k, v in percentiles(lat_a[:, 1]).items()},
        "latency_steady_ms": {k: v / 1e6 for k, v in percentiles(steady).items()},
        "latency_stage_steady_ms": stage_ms,  # with --stages: UDP in -> raw / segment on Zenoh
        "joint_messages": len(joints_live),
        "cpu_ms_per_1k": per_k,  # per 1,000 samples received by ingest
        "cpu_ms_per_1k_sent": per_k_sent,
        "cpu_use_pct": use,
        "loadavg_1min": [load0, load1],
        "pipeline_us_per_sample": pipe_us,
        "window_s": window_s,
        "drained": drained,
        "stop_s": stop_s,
        "bench_cpu_s": me,
        "fusion": {k: health.get("fusion/0", {}).get(k) for k in ("late_dropped", "resyncs")},
        "kinematics_stale_skipped": health.get("kinematics/0", {}).get("stale_skipped"),
        "recorder_decode_errors": health.get("recorder/0", {}).get("decode_errors"),
        "torn_files": share("torn"),
        "log_tracebacks": log.count("Traceback"),
        "inproc_samples": ip["samples"],
        "inproc_lag_s": ip["lag_s"],
        "inproc_ms_per_1k": {k: 1e6 * v / ip["samples"] for k, v in ip["stage_cpu_s"].items()},
        "inproc_recorded_raw": ip["recorded_raw"],
        "inproc_joint_samples": ip["joint_samples"],
        "inproc_recorded_joint": ip["recorded_joint"],
        "joint_key_forms": sorted({k.split("/")[2] for _, k, _ in joints_live}),
        "inproc_us_per_sample": ip_us,
        "inproc_samples_s_per_core": 1e6 / ip_us,
        "pipeline_samples_s_per_core": 1e6 / pipe_us if pipe_us else float("nan"),
        "capacity_ratio": ip_us / pipe_us if pipe_us else float("nan"),
    }
    print_step(out)
    return out


def _pct(n: float, d: float) -> str:
    return f"{100.0 * n / d:8.3f} %" if d else "       - "


def print_step(s: dict) -> None:
    sent = s["sent"]
    print(
        f"sent {sent:,} samples in {s['sent_datagrams']:,} datagrams ({s['send_failed']} "
        f"send errors; sender at most {s['sender_late_max_ms']:.1f} ms late, "
        f"{s['sender_cpu_s']:.2f} s CPU)"
    )
    print(f"  {'stage':<24} {'samples':>12} {'of sent/expected':>16}   notes")
    print(f"  {'sent':<24} {sent:>12,} {_pct(sent, sent):>16}")
    print(
        f"  {'ingest received':<24} {s['ingest_received']:>12,} "
        f"{_pct(s['ingest_received'], sent):>16}   ingest lost {s['ingest_lost']:,}, rejected "
        f"{s['ingest_rejected']:,}; kernel UDP RcvbufErrors {s['kernel_rcvbuf_errors']:,} "
        f"(host-wide)"
    )
    print(
        f"  {'recorded raw (MCAP)':<24} {s['recorded_raw']:>12,} "
        f"{_pct(s['recorded_raw'], sent):>16}   worst bed {100 * s['worst_bed_raw']:.2f} %; "
        f"torn files {s['torn_files']}"
    )
    je = s["joint_expected"]
    print(
        f"  {'joint expected':<24} {je:>12,} {'':>16}   frames after calibration x joints; "
        f"{s['beds_calibrated']}/{s['beds']} beds calibrated"
    )
    print(f"  {'joint live (Zenoh)':<24} {s['joint_live']:>12,} {_pct(s['joint_live'], je):>16}")
    print(
        f"  {'joint recorded (MCAP)':<24} {s['joint_recorded']:>12,} "
        f"{_pct(s['joint_recorded'], je):>16}   worst bed {100 * s['worst_bed_joint']:.2f} %; "
        f"kinematics stale-skipped {s['kinematics_stale_skipped']}, fusion {s['fusion']}"
    )
    la = s["latency_ms"]
    print(
        f"  latency UDP -> joint on Zenoh: p50 {la['p50']:.1f} ms, p90 {la['p90']:.1f} ms, "
        f"p99 {la['p99']:.1f} ms, max {la['max']:.1f} ms ({s['joint_messages']:,} messages)"
    )
    la = s["latency_steady_ms"]
    print(
        f"  the same from {s['warmup_s']:g} s after the first datagram on: p50 {la['p50']:.1f} ms, "
        f"p90 {la['p90']:.1f} ms, p99 {la['p99']:.1f} ms, max {la['max']:.1f} ms"
    )
    for stage, la in s["latency_stage_steady_ms"].items():
        print(
            f"  UDP -> {stage} on Zenoh, the same span: p50 {la['p50']:.1f} ms, "
            f"p90 {la['p90']:.1f} ms, p99 {la['p99']:.1f} ms, max {la['max']:.1f} ms"
        )
    cpu = "  ".join(f"{n} {v:.1f}" for n, v in s["cpu_ms_per_1k"].items())
    print(
        f"  CPU ms per 1k samples received: {cpu}  | services {s['pipeline_us_per_sample']:.1f} "
        f"(window {s['window_s']:.1f} s{'' if s['drained'] else ', NOT drained'})"
    )
    lag = s["inproc_lag_s"]  # None: the one core never caught up with the last datagram
    lag_text = "never caught up" if lag is None else f"done {1e3 * lag:.0f} ms after it came"
    print(
        f"  in-process (one process, no Zenoh, {s['inproc_samples']:,} samples): "
        f"{s['inproc_us_per_sample']:.1f} ms per 1k samples = "
        f"{s['inproc_samples_s_per_core']:,.0f} samples/s per core (recorded "
        f"{s['inproc_recorded_raw']:,} raw, {s['inproc_recorded_joint']:,} joint; last datagram "
        f"{lag_text}); pipeline "
        f"{s['pipeline_samples_s_per_core']:,.0f}; ratio pipeline/in-process "
        f"{s['capacity_ratio']:.2f}"
    )
    use = "  ".join(
        f"{n} {u['mean']:.0f}/{u['max']:.0f}" for n, u in sorted(s["cpu_use_pct"].items())
    )
    print(
        f"  CPU use while sending, % of a core (mean/max over 1 s): {use}; host load average "
        f"{s['loadavg_1min'][0]:.1f} -> {s['loadavg_1min'][1]:.1f} ({os.cpu_count()} CPUs)"
    )
    stages = "  ".join(f"{n} {v:.1f}" for n, v in s["inproc_ms_per_1k"].items())
    print(f"  in-process CPU ms per 1k samples: {stages}")
    notes = []
    if s["log_tracebacks"]:
        notes.append(f"{s['log_tracebacks']} traceback(s) in run.log")
    if s["stop_s"] > 30:
        notes.append(f"run took {s['stop_s']:.0f} s to stop")
    if notes:
        print("  note: " + "; ".join(notes))
    print(flush=True)


def print_summary(steps: list[dict]) -> None:
    print("summary (% of sent, joints % of expected; latency ms; services ms CPU per 1k samples)")
    head = (
        f"{'shape':>5} {'beds':>5} {'offered/s':>10} {'ingest':>8} {'raw rec':>8} {'joints':>8} "
        f"{'p50':>8} {'p99':>8} {'CPU/1k':>7} {'in-proc':>7} {'ratio':>6}"
    )
    print(head)
    for s in steps:
        sent, je, la = s["sent"], s["joint_expected"], s["latency_ms"]
        print(
            f"{s['shape']:>5} {s['beds']:>5} {s['offered_samples_s']:>10,} "
            f"{100 * s['ingest_received'] / sent:>7.2f}% {100 * s['recorded_raw'] / sent:>7.2f}% "
            f"{100 * s['joint_recorded'] / max(je, 1):>7.2f}% {la['p50']:>8.1f} {la['p99']:>8.1f} "
            f"{s['pipeline_us_per_sample']:>7.1f} {s['inproc_us_per_sample']:>7.1f} "
            f"{s['capacity_ratio']:>6.2f}"
        )


def _interrupt(*_) -> None:
    raise KeyboardInterrupt


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--sender":
        w, port, seconds, out = sys.argv[2:6]
        return sender_main(w, int(port), float(seconds), out)
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--shape", choices=["arm", "body"], default="arm")
    p.add_argument("--beds", help="beds per step (default arm 4,50,100,250; body 2,10,34)")
    p.add_argument("--seconds", type=float, default=20.0, help="sending time per step (20)")
    p.add_argument("--cycle-s", type=int, default=10, help="motion loop per unit, s (10)")
    p.add_argument("--patterns", type=int, default=8, help="distinct simulated sessions (8)")
    p.add_argument("--warmup-s", type=float, default=5.0, help="steady latency from (5)")
    p.add_argument(
        "--stages", action="store_true",
        help="also the latency to ingest's and fusion's bundles (one more subscriber of each)",
    )  # fmt: skip
    p.add_argument("--inproc-seconds", type=float, default=5.0, help="in-process data, s (5)")
    p.add_argument("--drain-s", type=float, default=60.0, help="longest drain wait, s (60)")
    p.add_argument("--stop-s", type=float, default=90.0, help="longest stop wait, s (90)")
    p.add_argument("--keep", help="keep every step's files (clinic, logs, MCAP) under this dir")
    p.add_argument(
        "--run-arg", dest="run_args", action="append", default=[],
        help="one more argument for `kinestream run` (repeatable), e.g. --run-arg=--workers=2",
    )  # fmt: skip
    a = p.parse_args()
    if a.cycle_s < 8:
        p.error("--cycle-s must be >= 8 (5 s still pose, then movement)")
    default = "4,50,100,250" if a.shape == "arm" else "2,10,34"
    beds = [int(b) for b in (a.beds or default).split(",")]
    shape = make_shape(a.shape)
    root = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="kinestream-capacity-"))
    root.mkdir(parents=True, exist_ok=True)
    signal.signal(signal.SIGTERM, _interrupt)  # like Ctrl-C: each step stops what it started
    steps = []
    try:
        for i, n in enumerate(beds):
            steps.append(run_step(a, shape, n, root / f"step-{i}-{a.shape}-{n}"))
    except KeyboardInterrupt:
        print("interrupted: every process of the step stopped", file=sys.stderr)
        return 130
    finally:
        if not a.keep:
            shutil.rmtree(root, ignore_errors=True)
    print_summary(steps)
    print(json.dumps({"benchmark": "capacity", "argv": sys.argv[1:], "steps": steps}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
