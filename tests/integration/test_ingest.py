"""A real `kinestream ingest` process: IMC1 over loopback UDP in, Zenoh batches out."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from schemas import keys
from schemas.messages import IngestHealth, UnitStatus, from_bytes
from tests.bundles_support import per_stream
from tests.conftest import ROOT, free_port, kinestream, service_env, stop, wait_for
from tests.seq_support import reference_counts

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

SITE = "itest"
G = 9.80665
DEG = math.pi / 180
SEQ_MOD = 2**32


class Collector:
    """Every sample of the site, by stream (its per-stream topic), in arrival order."""

    def __init__(self, session, instance: str = "0") -> None:
        self.instance = instance  # the ingest heard: its data key and health only
        self.lock = threading.Lock()
        self.batches: dict[str, list[np.ndarray]] = defaultdict(list)
        self.bundles: dict[str, list[int]] = defaultdict(list)  # data key -> streams per bundle
        self.other: list[str] = []  # keys that are none of the above
        self.status: list[UnitStatus] = []
        self.health: list[IngestHealth] = []
        self.sub = session.declare_subscriber(keys.site_all(SITE), self._on)

    def _on(self, sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        leaf = key.rsplit("/", 1)[1]
        if ("/health/" in key or "/data/" in key) and not key.endswith(f"/{self.instance}"):
            return
        with self.lock:
            if "/health/" in key:
                self.health.append(from_bytes(IngestHealth, payload))
            elif leaf == "status":
                self.status.append(from_bytes(UnitStatus, payload))
            elif "/data/" in key:  # one bundle per drain: every stream of it
                streams = per_stream(key, payload)
                self.bundles[key].append(len(streams))
                for topic, arr in streams:
                    self.batches[topic].append(arr.copy())
            else:
                self.other.append(key)

    def samples(self, key: str) -> np.ndarray:
        with self.lock:
            parts = list(self.batches.get(key, []))
        return np.concatenate(parts) if parts else np.zeros(0)

    def count(self) -> int:
        with self.lock:
            return sum(len(a) for parts in self.batches.values() for a in parts)

    def last_health(self) -> IngestHealth | None:
        with self.lock:
            return self.health[-1] if self.health else None


@pytest.fixture
def start_ingest(anchor, zsession):
    """Starts ingests (extra KINESTREAM_INGEST_* settings as keyword arguments) on free UDP
    ports, each with a collector that has heard its health; stops them all at the end."""
    procs = []

    def start(**settings: str):
        port = free_port(socket.SOCK_DGRAM)
        extra = {f"KINESTREAM_INGEST_{k.upper()}": v for k, v in settings.items()}
        env = service_env(anchor, KINESTREAM_INGEST_HEALTH_PERIOD_S="0.2", **extra)
        instance = str(len(procs))
        col = Collector(zsession, instance)
        proc = kinestream(
            ["ingest", "--host", "127.0.0.1", "--port", str(port), "--site", SITE,
             "--instance", instance], env=env,
        )  # fmt: skip
        procs.append(proc)
        assert wait_for(lambda: col.last_health() is not None, timeout=30), stop(proc)
        return proc, port, col

    yield start
    for proc in procs:
        out = stop(proc)
        assert "Traceback" not in out, out


@pytest.fixture
def ingest(start_ingest):
    """A running ingest on a free UDP port, and a collector that has heard its health."""
    return start_ingest()


def send(port: int, datagrams: list[bytes]) -> tuple[int, int]:
    """Send to the ingest; returns the wall-clock window (ns) around the sending."""
    t0 = time.time_ns()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for i, d in enumerate(datagrams):
            s.sendto(d, ("127.0.0.1", port))
            if i % 50 == 49:
                time.sleep(0.002)  # a modest pace: this test is about content, not speed
    return t0, time.time_ns()


def health_when(col: Collector, cond, timeout: float = 20.0) -> IngestHealth:
    assert wait_for(lambda: (h := col.last_health()) is not None and cond(h), timeout=timeout), (
        col.last_health()
    )
    h = col.last_health()
    assert h is not None
    return h


def sensors_of(h: IngestHealth) -> dict[tuple[str, int], object]:
    return {(s.unit, s.sensor): s for s in h.sensors}


# --- (1) known records -> exactly those samples, in SI units ------------------------------------
def test_known_records_arrive_exactly_in_si(ingest) -> None:
    _, port, col = ingest
    rng = np.random.default_rng(7)
    expected: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    datagrams: list[bytes] = []
    unit = "imocap-3f2a9c"
    for k in range(120):  # two sensors per datagram, kind R, seq wrapping at 2^32
        lines = []
        t_us = 20_000_000 + k * 16_667
        for sensor in (0, 1):
            seq = (SEQ_MOD - 60 + k) % SEQ_MOD
            v = rng.uniform(-1, 1, 9) * [2, 2, 2, 300, 300, 300, 60, 60, 60]
            txt = [f"{x:.6g}" for x in v]
            f = [float(x) for x in txt]
            lines.append(f"IMC1,{unit},{sensor},{seq},{t_us},R,{','.join(txt)}")
            e = expected[keys.unit_imu(SITE, unit, sensor)]
            e["seq"].append(seq)
            e["t_us"].append(t_us)
            e["acc"].append([x * G for x in f[:3]])
            e["gyr"].append([x * DEG for x in f[3:6]])
            e["mag"].append(f[6:])
        if k % 10 == 3:  # a bad record beside the good ones: only it is rejected
            lines.insert(1, f"IMC1,{unit},0,{k},{t_us},R,nan,0,0,0,0,0,0,0,0")
        datagrams.append(("\r\n" if k % 2 else "\n").join(lines).encode())
    for k in range(40):  # kind Q on one sensor, kind E on another, same datagram
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        qt = [repr(float(x)) for x in q]
        eul = [f"{x:.4f}" for x in rng.uniform([-180, -89, -180], [180, 89, 180])]
        t_us = 1_000 + k * 8_333
        datagrams.append(
            f"IMC1,unit-B,4,{k},{t_us},Q,{','.join(qt)}\nIMC1,unit-B,5,{k},{t_us},E,{','.join(eul)}\n".encode()
        )
        eq = expected[keys.unit_device_quat(SITE, "unit-B", 4)]
        eq["seq"].append(k), eq["t_us"].append(t_us), eq["quat"].append([float(x) for x in qt])
        ee = expected[keys.unit_device_euler(SITE, "unit-B", 5)]
        ee["seq"].append(k), ee["t_us"].append(t_us)
        ee["euler"].append([float(x) * DEG for x in eul])
    datagrams.append(b"IMC1,unit-B,9,0,5,S,battery=87,rate=60,mode=STA")
    datagrams.append(b"IMC1,unit-B,4,3,4,Q,1,0,0,0\n" * 60)  # > 1472 bytes: rejected whole
    datagrams.append(b"IMC1,unit-B,4,99,9,Q,2,0,0,0\nIMC1,unit-B,\xff,1,2,Q,1,0,0,0")
    t0, t1 = send(port, datagrams)

    n_samples = sum(len(e["seq"]) for e in expected.values())
    assert wait_for(lambda: col.count() >= n_samples and col.status, timeout=20), col.count()
    # Nothing more may come: once ingest has counted every datagram, the health report after
    # that one follows whatever it published of them.
    health_when(col, lambda h: h.datagrams == len(datagrams))
    reports = len(col.health)
    assert wait_for(lambda: len(col.health) > reports, timeout=10)
    assert col.count() == n_samples
    assert set(col.batches) == set(expected)
    # All of it in bundles on ingest's one data key; a drain's streams share a bundle.
    assert list(col.bundles) == [keys.data(SITE, "raw", "0")] and col.other == []
    sizes = col.bundles[keys.data(SITE, "raw", "0")]
    assert max(sizes) >= 2 and len(sizes) < sum(sizes)  # fewer messages than streams
    for key, e in expected.items():
        got = col.samples(key)
        assert got["seq"].tolist() == e["seq"], key
        assert got["t_us"].tolist() == e["t_us"], key
        assert ((got["t_host_ns"] >= t0) & (got["t_host_ns"] <= time.time_ns())).all()
        for name in ("acc", "gyr", "mag", "quat", "euler"):
            if name in e:
                np.testing.assert_array_equal(got[name], np.array(e[name]), err_msg=key)
    (st,) = col.status
    assert (st.unit, st.seq, st.t_us, st.fields) == (
        "unit-B", 0, 5, {"battery": "87", "rate": "60", "mode": "STA"}
    )  # fmt: skip
    assert t0 <= st.t_host_ns <= t1 + 1_000_000_000
    h = health_when(col, lambda h: h.datagrams == len(datagrams))
    assert h.rejected == {"bad_number": 12, "oversize": 60, "quat_norm": 1, "non_ascii": 1}
    assert h.oversize_datagrams == 1
    assert h.records == n_samples + 1  # + the status record
    c = sensors_of(h)
    assert (c[unit, 0].received, c[unit, 0].lost, c[unit, 0].kind) == (120, 0, "R")
    assert (c["unit-B", 4].kind, c["unit-B", 5].kind, c["unit-B", 5].received) == ("Q", "E", 40)


# --- (1b) hostile input: nothing stops the process, nothing good is lost ------------------------
def test_hostile_datagrams_never_stop_ingest_and_every_good_record_arrives(ingest) -> None:
    proc, port, col = ingest
    rng = np.random.default_rng(11)
    values = "0.01,0.02,1.0,0.5,-0.5,0.25,20,-5,40"
    good = [f"IMC1,good-1,0,{k},{1_000_000 + k * 16_667},R,{values}".encode() for k in range(400)]
    valid = f"IMC1,mutant,0,7,1234,R,{values}".encode()
    hostile: list[bytes] = [b"", b"\n\n\r\n", b"\x00" * 100, b"IMC1," * 300, b"x" * 65_000]
    for _ in range(600):  # random bytes, random lengths
        hostile.append(rng.integers(0, 256, int(rng.integers(1, 1400)), dtype=np.uint8).tobytes())
    for _ in range(900):  # valid records of another unit with bytes flipped, cut or doubled
        b = bytearray(valid * int(rng.integers(1, 4)))
        for i in rng.integers(0, len(b), int(rng.integers(1, 6))):
            b[i] = int(rng.integers(0, 256))
        hostile.append(bytes(b[: int(rng.integers(1, len(b) + 1))]))
    for _ in range(300):  # printable junk shaped like records
        fields = [
            "IMC1",
            "u",
            str(rng.integers(-5, 300)),
            str(rng.integers(-9, 2**33)),
            "1",
            str(rng.choice(list("RQESX"))),
            *(f"{rng.normal():.3g}" for _ in range(9)),
        ]
        hostile.append(",".join(fields[: int(rng.integers(1, len(fields) + 1))]).encode())
    # The good datagrams in order, the hostile ones between them.
    order = np.sort(rng.integers(0, len(hostile) + 1, len(good)))
    datagrams, h_i = [], 0
    for k, pos in enumerate(order):
        datagrams += [*hostile[h_i:pos], good[k]]
        h_i = pos
    datagrams += hostile[h_i:]
    send(port, datagrams)

    key = keys.unit_imu(SITE, "good-1", 0)
    assert wait_for(lambda: len(col.samples(key)) >= 400, timeout=20), len(col.samples(key))
    h = health_when(col, lambda h: h.datagrams == len(datagrams))
    assert proc.poll() is None  # still running
    got = col.samples(key)
    assert got["seq"].tolist() == list(range(400))
    np.testing.assert_array_equal(got["acc"][:, 2], np.full(400, 1.0 * G))
    c = sensors_of(h)[("good-1", 0)]
    assert (c.received, c.lost, c.duplicate, c.late) == (400, 0, 0, 0)
    assert sum(h.rejected.values()) > 1000 and h.oversize_datagrams >= 1
    assert h.publish_errors == 0
    print(f"{len(datagrams)} datagrams, rejected: {h.rejected}")


# --- (2) injected loss, duplication, reordering, reboot: exact counters -------------------------
def test_loss_dup_reorder_counters_are_exact(ingest) -> None:
    _, port, col = ingest
    n, start = 600, SEQ_MOD - 250  # wraps
    sent = [k for k in range(n) if k % 23 != 5]  # loss
    i = 0
    while i + 1 < len(sent):  # adjacent swaps
        if sent[i] % 29 == 10:
            sent[i], sent[i + 1] = sent[i + 1], sent[i]
            i += 2
        else:
            i += 1
    wire = [x for k in sent for x in ([k, k] if k % 17 == 3 else [k])]  # duplicates
    want = reference_counts(wire)
    assert want["lost"] > 20 and want["duplicate"] > 20 and want["late"] > 10  # a real test

    def line(k: int, seq: int, t_us: int) -> bytes:
        return f"IMC1,lossy,3,{seq},{t_us},R,0,0,1,0.5,0,0,20,0,-40".encode()

    datagrams = [line(k, (start + k) % SEQ_MOD, 5_000_000 + k * 8_333) for k in wire]
    # Then the unit reboots: seq from 0, its clock from ~0.
    datagrams += [line(0, s, 300_000 + s * 8_333) for s in range(50)]
    send(port, datagrams)
    total = want["received"] + 50
    h = health_when(
        col, lambda h: sum(s.received + s.duplicate for s in h.sensors) >= total + want["duplicate"]
    )
    (c,) = h.sensors
    assert (c.unit, c.sensor) == ("lossy", 3)
    assert (c.received, c.lost, c.duplicate, c.late, c.reboots) == (
        total, want["lost"], want["duplicate"], want["late"], 1
    )  # fmt: skip
    assert c.last_t_us == 300_000 + 49 * 8_333
    got = col.samples(keys.unit_imu(SITE, "lossy", 3))
    first_copies = list(dict.fromkeys(wire))  # wire order without the duplicates
    assert got["seq"].tolist() == [(start + k) % SEQ_MOD for k in first_copies] + list(range(50))


# --- (3) the simulator into ingest ---------------------------------------------------------------
def unwrap_span(seqs: list[int]) -> int:
    """Positions from first to last sent, across the 2^32 wrap (seqs in wire order)."""
    p = [((s - seqs[0] + 2**31) % SEQ_MOD) - 2**31 for s in seqs]
    return max(p) - min(p) + 1


def test_simulator_into_ingest(ingest, tmp_path: Path) -> None:
    _, port, col = ingest
    summary, sent_log = tmp_path / "summary.json", tmp_path / "sent.txt"
    sim = subprocess.run(
        [sys.executable, "-m", "services.cli", "simulate", "--port", str(port), "--speed", "max",
         "--duration", "5", "--loss", "0.02", "--dup", "0.02", "--reorder", "0.02", "--seed", "3",
         "--summary-json", str(summary), "--sent-log", str(sent_log)],
        cwd=ROOT, capture_output=True, text=True, timeout=45,
    )  # fmt: skip
    assert sim.returncode == 0, sim.stdout + sim.stderr
    s = json.loads(summary.read_text())
    lines = sent_log.read_text().splitlines()
    assert len(lines) == s["records"]
    # What the wire carried, per sensor: seq in wire order; data lines by seq.
    wire_seqs: dict[tuple[str, int], list[int]] = defaultdict(list)
    data: dict[tuple[str, int], dict[int, list[str]]] = defaultdict(dict)
    for ln in lines:
        f = ln.split(",")
        key = (f[1], int(f[2]))
        wire_seqs[key].append(int(f[3]))
        if f[5] == "R":
            data[key][int(f[3])] = f
    expected = {}
    for u in s["units"]:
        for sen in u["sensors"]:
            key = (u["unit"], sen["sensor"])
            # Losses before the first or after the last record sent cannot be seen as gaps.
            unseen = sen["generated"] - unwrap_span(wire_seqs[key])
            expected[key] = (sen["sent_unique"], sen["dropped"] - unseen, sen["duplicated"],
                             sen["reordered"], 0)  # fmt: skip
    assert sum(e[1] for e in expected.values()) > 0 and sum(e[2] for e in expected.values()) > 0

    h = health_when(
        col, lambda h: sum(x.received + x.duplicate for x in h.sensors) >= len(lines), timeout=30
    )
    got = {
        (x.unit, x.sensor): (x.received, x.lost, x.duplicate, x.late, x.reboots) for x in h.sensors
    }
    assert got == expected
    assert h.rejected == {} and h.datagrams == s["datagrams"] and h.records == s["records"]
    # Every unique R record arrived once, in SI units.
    for (unit, sensor), by_seq in data.items():
        arr = col.samples(keys.unit_imu(SITE, unit, sensor))
        assert sorted(arr["seq"].tolist()) == sorted(by_seq)
        for row in arr:
            f = [float(x) for x in by_seq[int(row["seq"])][6:]]
            assert row["t_us"] == int(by_seq[int(row["seq"])][4])
            np.testing.assert_array_equal(row["acc"], np.array(f[:3]) * G)
            np.testing.assert_array_equal(row["gyr"], np.array(f[3:6]) * DEG)
            np.testing.assert_array_equal(row["mag"], f[6:])
    status_sent = {(ln.split(",")[1], int(ln.split(",")[3])) for ln in lines if ",S," in ln}
    assert sorted((x.unit, x.seq) for x in col.status) == sorted(status_sent)


# --- (4) hostile senders (issue 11): table exhaustion, far-ahead seq, huge t_us, allowlists -------
VALUES = "0.01,0.02,1.0,0.5,-0.5,0.25,20,-5,40"


def good(unit: str, sensor: int, k: int) -> bytes:
    return f"IMC1,{unit},{sensor},{k},{1_000_000 + k * 8_333},R,{VALUES}".encode()


def test_made_up_units_no_longer_lock_real_units_out(start_ingest) -> None:
    # Finding 5: datagrams with made-up unit ids filled the sensor table and every real unit
    # switched on afterwards was rejected (sensor_limit) until a restart.
    proc, port, col = start_ingest(max_sensors="64", evict_idle_s="1")
    junk = ["\n".join(f"IMC1,fake{u},{s},1,5,R,{VALUES}" for s in range(16)).encode()
            for u in range(4)]  # fmt: skip
    send(port, junk)
    h = health_when(col, lambda h: h.datagrams == 4)
    assert len(h.sensors) == 64 and h.rejected == {}
    send(port, [good("imocap-real", 0, 0)])  # at once: the junk is not idle yet
    h = health_when(col, lambda h: h.datagrams == 5)
    assert h.rejected == {"sensor_limit": 1}
    k = 1
    # Once the junk has been idle for evict_idle_s, the real unit gets in (and stays).
    while not wait_for(lambda: len(col.samples(keys.unit_imu(SITE, "imocap-real", 0))), 0.2):
        send(port, [good("imocap-real", 0, k)])
        k += 1
        assert k < 100, col.last_health()
    first = k - 1  # the first record accepted
    send(port, [good("imocap-real", 0, j) for j in range(k, k + 20)])
    h = health_when(col, lambda h: h.datagrams == 4 + k + 20)
    c = sensors_of(h)[("imocap-real", 0)]
    assert (c.received, c.lost) == (21, 0)
    got = col.samples(keys.unit_imu(SITE, "imocap-real", 0))["seq"].tolist()
    assert got == list(range(first, k + 20))
    assert h.rejected == {"sensor_limit": first}  # only while the junk was fresh
    assert proc.poll() is None


def test_spoofed_far_ahead_seq_does_not_report_millions_lost(ingest) -> None:
    # Finding 10: a spoofed record with a far-ahead seq set lost to 2,038,184 after 600 records.
    _, port, col = ingest
    dgrams = [good("imocap-v", 0, k) for k in range(300)]
    dgrams.append(
        f"IMC1,imocap-v,0,{300 + 2_038_000},{1_000_000 + 300 * 8_333},R,{VALUES}".encode()
    )
    dgrams += [good("imocap-v", 0, k) for k in range(300, 600)]
    send(port, dgrams)
    h = health_when(col, lambda h: h.datagrams == 601)
    c = sensors_of(h)[("imocap-v", 0)]
    assert c.lost == 0 and c.received == 601 and c.duplicate == 0
    got = col.samples(keys.unit_imu(SITE, "imocap-v", 0))["seq"].tolist()
    assert got == [*range(300), 300 + 2_038_000, *range(300, 600)]  # every good record


def test_t_us_beyond_2_53_is_refused_at_the_boundary(ingest) -> None:
    # Finding 1: t_us near 2^63 (legal on the wire) overflowed fusion's clock arithmetic and
    # stopped the recorder. Ingest refuses t_us > 2^53 (285 years of uptime) as bad_t_us.
    _, port, col = ingest
    dgrams = [good("imocap-t", 0, k) for k in range(20)]
    dgrams.insert(10, f"IMC1,imocap-t,1,0,9223372036000000000,R,{VALUES}".encode())
    dgrams.insert(11, f"IMC1,imocap-t,1,1,{2**53 + 1},R,{VALUES}".encode())
    dgrams.append(f"IMC1,imocap-t,1,2,{2**53},R,{VALUES}".encode())  # the largest accepted
    send(port, dgrams)
    h = health_when(col, lambda h: h.datagrams == 23)
    assert h.rejected == {"bad_t_us": 2}
    assert col.samples(keys.unit_imu(SITE, "imocap-t", 0))["seq"].tolist() == list(range(20))
    assert col.samples(keys.unit_imu(SITE, "imocap-t", 1))["t_us"].tolist() == [2**53]


def test_unit_allowlist_and_source_networks(start_ingest) -> None:
    _, port, col = start_ingest(allow_units='["imocap-ok"]')
    send(port, [good("imocap-ok", 0, 0), good("stranger", 0, 0), good("imocap-ok", 0, 1)])
    h = health_when(col, lambda h: h.datagrams == 3)
    assert h.rejected == {"unit_not_allowed": 1} and [s.unit for s in h.sensors] == ["imocap-ok"]
    assert col.samples(keys.unit_imu(SITE, "imocap-ok", 0))["seq"].tolist() == [0, 1]
    # Loopback is not in 10.0.0.0/8: everything refused, counted per record.
    _, port, col = start_ingest(allow_sources='["10.0.0.0/8"]')
    send(port, [good("imocap-ok", 0, 0), good("imocap-ok", 0, 1) + b"\n" + good("x", 1, 0)])
    h = health_when(col, lambda h: h.datagrams == 2)
    assert h.rejected == {"source_not_allowed": 3} and h.sensors == [] and col.count() == 0
    _, port, col = start_ingest(allow_sources='["10.0.0.0/8", "127.0.0.0/8"]')
    send(port, [good("imocap-ok", 0, 0)])
    h = health_when(col, lambda h: h.datagrams == 1)
    assert h.rejected == {} and col.count() == 1
