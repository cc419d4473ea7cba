"""Per-sensor seq accounting: exact counts with loss, duplicates, reordering, wrap and reboots;
batching and the rejection log."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.ingest.batcher import DrainPolicy, bundle
from services.ingest.health import DrainRejectLog, IngestStats
from services.ingest.protocol import parse_datagram, parse_datagrams
from services.ingest.tracker import SEQ_MOD, SeqTracker, TrackerSet
from tests.seq_support import reference_counts

PERIOD_US = 16_667  # 60 Hz
VALUES = "0,0,1,0,0,0,20,0,-40"


def feed(tr: SeqTracker, seq, t_us=None, *, chunks=None) -> np.ndarray:
    seq = np.asarray(seq, dtype=np.int64) % SEQ_MOD
    t_us = np.asarray(t_us if t_us is not None else seq * PERIOD_US, dtype=np.int64)
    if chunks is None:
        return tr.update(seq, t_us)
    out, i = [], 0
    for n in chunks:
        out.append(tr.update(seq[i : i + n], t_us[i : i + n]))
        i += n
    out.append(tr.update(seq[i:], t_us[i:]))
    return np.concatenate(out)


def counts(tr: SeqTracker) -> tuple[int, int, int, int, int]:
    c = tr.counts
    return c.received, c.lost, c.duplicate, c.late, c.reboots


def test_in_order_stream() -> None:
    tr = SeqTracker()
    assert feed(tr, range(100, 200)).all()
    assert counts(tr) == (100, 0, 0, 0, 0)
    assert tr.counts.last_t_us == 199 * PERIOD_US


def test_loss_gaps() -> None:
    tr = SeqTracker()
    feed(tr, [0, 1, 2, 5, 6, 10])  # 3, 4 and 7, 8, 9 missing
    assert counts(tr) == (6, 5, 0, 0, 0)


def test_duplicates_are_dropped() -> None:
    tr = SeqTracker()
    keep = feed(tr, [0, 1, 1, 2, 0, 3, 3, 3])
    assert keep.tolist() == [True, True, False, True, False, True, False, False]
    assert counts(tr) == (4, 0, 4, 0, 0)


def test_late_record_uncounts_loss() -> None:
    tr = SeqTracker()
    keep = feed(tr, [0, 2, 1, 3, 5, 4, 4])
    assert keep.tolist() == [True] * 6 + [False]
    assert counts(tr) == (6, 0, 1, 2, 0)


def test_late_before_the_first_record() -> None:
    tr = SeqTracker()
    feed(tr, [11, 10, 12, 8])  # 10 and 8 arrive after a newer one; 9 never does
    assert counts(tr) == (4, 1, 0, 2, 0)


def test_wrap_around_is_not_loss() -> None:
    tr = SeqTracker()
    start = SEQ_MOD - 3
    seq = np.arange(start, start + 8)  # ..., 2^32-1, 0, 1, ...
    t = (np.arange(8) + 1000) * PERIOD_US
    feed(tr, seq, t)
    assert counts(tr) == (8, 0, 0, 0, 0)
    # loss, a duplicate and a late record across the wrap
    tr = SeqTracker()
    order = [SEQ_MOD - 2, 0, SEQ_MOD - 1, 0, 3]
    t = [(s - (SEQ_MOD - 2)) % SEQ_MOD * PERIOD_US for s in order]
    keep = feed(tr, order, t)
    assert keep.tolist() == [True, True, True, False, True]
    assert counts(tr) == (4, 2, 1, 1, 0)  # 1 and 2 lost


def test_reboot_seq_restarts_and_time_goes_back() -> None:
    tr = SeqTracker()
    feed(tr, range(5000, 5100), np.arange(100) * PERIOD_US + 60_000_000)
    keep = feed(tr, range(0, 10), np.arange(10) * PERIOD_US + 500_000)  # power cycle
    assert keep.all()
    assert counts(tr) == (110, 0, 0, 0, 1)
    feed(tr, [12], [500_000 + 12 * PERIOD_US])
    assert (tr.counts.lost, tr.counts.reboots) == (2, 1)  # 10, 11: the new epoch is tracked


def test_reboot_seq_forward_time_back() -> None:
    tr = SeqTracker()
    feed(tr, [10, 11, 12], [10_000_000, 10_016_667, 10_033_333])
    feed(tr, [400], [2_000])  # random new start ahead of the old seq, clock restarted
    assert counts(tr) == (4, 0, 0, 0, 1)


def test_reboot_short_uptime_same_seq_other_time() -> None:
    tr = SeqTracker()
    feed(tr, [0, 1, 2, 3], [100, 16_767, 33_434, 50_101])
    feed(tr, [0, 1], [120, 16_787])  # seq 0 seen, but with another t_us: a restart
    assert counts(tr) == (6, 0, 0, 0, 1)


def test_behind_by_a_window_is_a_reboot() -> None:
    tr = SeqTracker(window=64)
    feed(tr, range(1000, 1100))
    feed(tr, [1099 - 63])  # the oldest position still remembered: a duplicate
    assert (tr.counts.duplicate, tr.counts.reboots) == (1, 0)
    feed(tr, [1099 - 64])  # seen long ago or not: too old to tell -> a restart
    assert tr.counts.reboots == 1


def test_late_record_must_fit_in_time() -> None:
    tr = SeqTracker()
    feed(tr, [0, 1, 3, 4], [0, 100, 300, 400])
    feed(tr, [2], [250])  # fits between 1 (100) and 3 (300): late
    assert counts(tr) == (5, 0, 0, 1, 0)
    tr = SeqTracker()
    feed(tr, [0, 1, 3, 4], [0, 100, 300, 400])
    feed(tr, [2], [50])  # earlier than seq 1: cannot be seq 2 of this run
    assert tr.counts.reboots == 1


def test_window_validation() -> None:
    with pytest.raises(ValueError):
        SeqTracker(window=0)


# --- property: an independent reference model --------------------------------------------------
@st.composite
def impaired_streams(draw):
    """(wire seq list, expected counts) for a stream with loss, duplication and adjacent swaps."""
    n = draw(st.integers(1, 300))
    start = draw(st.one_of(st.integers(0, SEQ_MOD - 1), st.integers(SEQ_MOD - 300, SEQ_MOD - 1)))
    flags = draw(st.lists(st.integers(0, 9), min_size=n, max_size=n))
    sent = [i for i in range(n) if flags[i] != 0]  # 0: dropped
    i = 0
    while i + 1 < len(sent):  # 1: swapped with its successor (never overlapping)
        if flags[sent[i]] == 1:
            sent[i], sent[i + 1] = sent[i + 1], sent[i]
            i += 2
        else:
            i += 1
    wire = []
    for k in sent:
        wire += [k, k] if flags[k] == 2 else [k]  # 2: duplicated
    want = reference_counts(wire)  # on the unwrapped axis
    expect = (want["received"], want["lost"], want["duplicate"], want["late"], 0)
    seq = [(start + k) % SEQ_MOD for k in wire]
    t = [1_000_000 + k * PERIOD_US for k in wire]
    return seq, t, expect, draw(st.lists(st.integers(0, 40), max_size=8))


@settings(max_examples=150, deadline=None)
@given(impaired_streams())
def test_counts_match_reference_model(stream) -> None:
    seq, t, expect, chunks = stream
    tr = SeqTracker()
    keep = feed(tr, seq, t, chunks=chunks)
    assert counts(tr) == expect
    assert int((~keep).sum()) == expect[2]  # exactly the duplicates are dropped
    # One record at a time gives the same result as vectorised runs.
    one = SeqTracker()
    keep1 = [bool(one.update(np.array([s]), np.array([u]))[0]) for s, u in zip(seq, t, strict=True)]
    assert counts(one) == expect and keep1 == keep.tolist()


# --- TrackerSet over parsed drains --------------------------------------------------------------
def rec(unit: str, sensor: int, seq: int, kind: str = "R") -> str:
    vals = {"R": "0,0,1,0,0,0,20,0,-40", "Q": "1,0,0,0", "S": "battery=80"}[kind]
    return f"IMC1,{unit},{sensor},{seq},{seq * PERIOD_US},{kind},{vals}"


def test_trackerset_merges_kinds_in_wire_order_and_drops_duplicates() -> None:
    spec = [("u", 0, 10, "R"), ("u", 0, 11, "S"), ("u", 0, 12, "R"), ("u", 1, 10, "R"),
            ("u", 0, 11, "S"), ("u", 0, 12, "R"), ("u", 1, 10, "R"), ("v", 0, 5, "Q")]  # fmt: skip
    lines = [rec(*x) for x in spec]
    p = parse_datagrams([ln.encode() for ln in lines], t_host_ns=list(range(len(lines))))
    ts = TrackerSet()
    assert ts.apply(p) == 3
    assert p.batches[("u", 0, "R")]["seq"].tolist() == [10, 12]
    assert p.batches[("u", 0, "R")]["t_host_ns"].tolist() == [0, 2]
    assert p.batches[("u", 1, "R")]["seq"].tolist() == [10]
    assert [s.seq for s in p.status] == [11]
    c = {(x.unit, x.sensor): x for x in ts.counters()}
    assert (c["u", 0].received, c["u", 0].lost, c["u", 0].duplicate, c["u", 0].kind) == (
        3,
        0,
        2,
        "R",
    )
    assert (c["u", 1].received, c["u", 1].duplicate) == (1, 1)
    assert (c["v", 0].kind, c["v", 0].received) == ("Q", 1)


def test_trackerset_counts_across_drains() -> None:
    ts = TrackerSet()
    for seqs in ([0, 1, 3], [2, 5], [5, 6]):
        p = parse_datagram("\n".join(rec("u", 0, s) for s in seqs).encode())
        ts.apply(p)
    (c,) = ts.counters()
    assert (c.received, c.lost, c.duplicate, c.late) == (6, 1, 1, 1)


# --- batching -----------------------------------------------------------------------------------
def test_bundle_groups_streams_and_splits() -> None:
    from schemas.bundles import decode_streams

    lines = (
        [rec("u", 0, s) for s in (1, 2, 3)] + [rec("v", 1, 9)] + [rec("u", 0, s) for s in (4, 5, 6)]
    )
    p = parse_datagram("\n".join(lines).encode())
    out = decode_streams(bundle(p, max_batch=4).finish())
    assert [(s.kind.name, s.owner, s.name, s.samples["seq"].tolist()) for s in out] == [
        ("imu", "u", "0", [1, 2, 3, 4]),
        ("imu", "u", "0", [5, 6]),
        ("imu", "v", "1", [9]),
    ]
    np.testing.assert_array_equal(out[0].samples, p.batches[("u", 0, "R")][:4])
    # One record per stream (a small drain's usual shape): the same streams, in arrival order.
    lines = [rec(u, s, 7) for u in ("a", "b") for s in (0, 1)] + [rec("c", 0, 1, "Q")]
    p = parse_datagram("\n".join(lines).encode())
    out = decode_streams(bundle(p).finish())
    assert [(s.kind.name, s.owner, s.name) for s in out] == [
        ("imu", "a", "0"), ("imu", "a", "1"), ("imu", "b", "0"), ("imu", "b", "1"),
        ("device_quat", "c", "0"),
    ]  # fmt: skip
    for s in out:
        key = (s.owner, int(s.name), "Q" if s.kind.name == "device_quat" else "R")
        np.testing.assert_array_equal(s.samples, p.batches[key])
    assert len(bundle(parse_datagram(b"junk"))) == 0
    with pytest.raises(ValueError):
        bundle(p, max_batch=0)


def test_drain_policy() -> None:
    pol = DrainPolicy(flush_ms=5.0, batch_ms=2.0, max_datagrams=10)
    assert not pol.done(datagrams=9, elapsed_ns=4_999_999)
    assert pol.done(datagrams=10, elapsed_ns=0)
    assert pol.done(datagrams=1, elapsed_ns=5_000_000)
    # After the first datagram, wait for more up to batch_ms (capped by flush_ms).
    assert pol.wait_ns(elapsed_ns=500_000) == 1_500_000
    assert pol.wait_ns(elapsed_ns=2_000_000) <= 0
    assert DrainPolicy(flush_ms=1.0, batch_ms=2.0).wait_ns(elapsed_ns=0) == 1_000_000
    assert DrainPolicy(batch_ms=0).wait_ns(elapsed_ns=0) == 0
    with pytest.raises(ValueError):
        DrainPolicy(batch_ms=-1)
    with pytest.raises(ValueError):
        DrainPolicy(batch_per_sensor_ms=-0.01)


def test_drain_window_grows_with_the_sensors_streaming() -> None:
    pol = DrainPolicy(flush_ms=25.0, batch_ms=2.0, batch_per_sensor_ms=0.04)
    # A small clinic keeps the short window (its latency); 500 sensors at 120 Hz get 20 ms,
    # about 2.4 samples per stream per bundle; the latency cap bounds it.
    assert pol.window_ns(sensors=0) == 2_000_000
    assert pol.window_ns(sensors=40) == 2_000_000
    assert pol.window_ns(sensors=500) == 20_000_000
    assert pol.window_ns(sensors=10_000) == 25_000_000
    assert pol.wait_ns(elapsed_ns=5_000_000, sensors=500) == 15_000_000
    assert DrainPolicy(batch_ms=0, batch_per_sensor_ms=0.04).window_ns(sensors=500) == 0


# --- statistics and the rate-limited log --------------------------------------------------------
def test_stats_report() -> None:
    p = parse_datagram(
        ("\n".join([rec("u", 0, 1), rec("u", 0, 1), "junk", "IMC1,u,0,2,3,R,nan"])).encode()
    )
    valid = p.accepted
    ts = TrackerSet()
    ts.apply(p)
    stats = IngestStats()
    stats.add(p, valid=valid)
    h = stats.report(site="s", instance="0", t_ns=5, uptime_s=1.0, trackers=ts)
    assert (h.datagrams, h.records, h.rejected) == (1, 2, {"bad_magic": 1, "field_count": 1})
    assert (h.sensors[0].received, h.sensors[0].duplicate) == (1, 1)


def test_reject_log_one_line_per_reason_per_period() -> None:
    log = DrainRejectLog(period_s=10.0)
    bad = parse_datagram(b"junk\nIMC1,u,0,1,2,R,nan,0,0,0,0,0,0,0,0")
    log.add(bad, sources=["10.0.0.7:5000"])
    first = log.lines(100.0)
    assert len(first) == 2 and "10.0.0.7:5000" in first[0] and "[bad_magic]" in first[0]
    for _ in range(50):
        log.add(bad, sources=["10.0.0.7:5000"])
    assert log.lines(105.0) == []  # within the period: nothing
    later = log.lines(110.0)
    assert len(later) == 2 and later[0].startswith("rejected 50 record(s) [bad_magic]")
    assert log.lines(200.0) == []  # nothing pending


def test_sensor_limit_bounds_memory() -> None:
    ts = TrackerSet(max_sensors=2)
    lines = [rec("a", 0, 1), rec("b", 0, 1), rec("c", 0, 1), rec("c", 0, 2, "S"), rec("a", 0, 2)]
    p = parse_datagram("\n".join(lines).encode())
    assert ts.apply(p) == 0
    assert set(p.batches) == {("a", 0, "R"), ("b", 0, "R")} and p.status == []
    assert p.rejected == {"sensor_limit": 2}
    assert p.accepted == 3 and len(ts) == 2
    p = parse_datagram(rec("a", 0, 3).encode())  # known sensors keep working
    ts.apply(p)
    assert p.accepted == 1 and ts.counts("a", 0).received == 3


# --- settings -----------------------------------------------------------------------------------
def test_settings_layering(tmp_path, monkeypatch) -> None:
    from runtime.settings import load_settings
    from schemas.errors import ConfigError
    from services.ingest.settings import IngestSettings

    clinic = tmp_path / "clinic.toml"
    clinic.write_text(
        'site = "clinic-a"\n[ingest]\nhost = "127.0.0.1"\nport = 7711\nflush_ms = 2\n'
    )
    s = load_settings(IngestSettings, config=clinic)
    assert (s.site, s.host, s.port, s.flush_ms, s.rcvbuf) == (
        "clinic-a",
        "127.0.0.1",
        7711,
        2,
        16 << 20,
    )
    monkeypatch.setenv("KINESTREAM_INGEST_PORT", "7722")
    assert load_settings(IngestSettings, config=clinic).port == 7722
    assert load_settings(IngestSettings, config=clinic, port=7733).port == 7733
    monkeypatch.delenv("KINESTREAM_INGEST_PORT")
    clinic.write_text('site = "clinic-a"\n[ingest]\nport = 70000\n')
    with pytest.raises(ConfigError, match="port"):
        load_settings(IngestSettings, config=clinic)


# --- hostile input (issue 11): resync, eviction, allowlists ---------------------------------------
def test_far_ahead_seq_is_a_resync_not_millions_lost() -> None:
    # The reproduced attack: a spoofed record with a seq far ahead of the unit's, at a normal
    # time; then the real unit goes on. Before: lost = 2,038,184 after 600 records.
    tr = SeqTracker()
    feed(tr, range(300), np.arange(300) * 8_333 + 1_000_000)
    feed(tr, [300 + 2_038_000], [1_000_000 + 300 * 8_333])  # 8 ms later, 2 million ahead
    feed(tr, range(300, 600), np.arange(300, 600) * 8_333 + 1_000_000)
    c = tr.counts
    assert c.lost == 0 and c.resyncs == 1 and c.reboots == 1  # back behind the window: a reboot
    assert c.received == 601 and c.duplicate == 0
    # A real gap of 2 s at 120 Hz (239 records lost) is still loss, not a resync.
    tr = SeqTracker()
    feed(tr, [0, 1, 241], [0, 8_333, 241 * 8_333])
    assert (tr.counts.lost, tr.counts.resyncs) == (239, 0)
    # The bound: one record per ms of elapsed time plus a slack of 64.
    tr = SeqTracker()
    feed(tr, [0, 10 + 64], [0, 10_000])  # 10 ms: at most 74 steps
    assert (tr.counts.lost, tr.counts.resyncs) == (73, 0)
    feed(tr, [74 + 10 + 64 + 1], [20_000])  # one step more than 10 ms allows
    assert (tr.counts.lost, tr.counts.resyncs, tr.counts.received) == (73, 1, 3)


HOST0 = 1_765_000_000_000_000_000
HOST_STEP_NS = 2_000_000  # one datagram every 2 ms on the host


def drains_of(
    rng: np.random.Generator, n_units: int = 6, n: int = 400
) -> tuple[list[list[bytes]], list[list[int]]]:
    """Datagrams of several units with loss, duplicates, swaps, reboots, far jumps and spoofed
    records (seq and t_us both far ahead, the real unit going on), split into drains of random
    sizes; and their host receive times (one datagram every 2 ms)."""
    lines: list[tuple[int, str]] = []
    state = {u: [int(rng.integers(0, SEQ_MOD)), 1_000_000] for u in range(n_units)}
    for _ in range(n):
        u = int(rng.integers(0, n_units))
        seq, t = state[u]
        r = rng.random()
        if r < 0.05:
            seq += int(rng.integers(2, 30))  # loss
        elif r < 0.07:
            seq, t = int(rng.integers(0, 100)), int(rng.integers(0, 1000))  # reboot
        elif r < 0.09:
            seq += 5_000_000  # far ahead: a resync
        elif r < 0.11:  # a spoof whose t_us "explains" its seq: no loss (fuzz finding 2)
            spoof = (seq + 2_000_000_000) % SEQ_MOD, t + 2**50
            lines.append((u, f"IMC1,u{u},{u % 3},{spoof[0]},{spoof[1]},R,{VALUES}"))
        seq %= SEQ_MOD
        kind = "S" if rng.random() < 0.05 else "R"
        vals = "battery=80" if kind == "S" else "0,0,1,0,0,0,20,0,-40"
        lines.append((u, f"IMC1,u{u},{u % 3},{seq},{t},{kind},{vals}"))
        if rng.random() < 0.05:
            lines.append(lines[-1])  # duplicate
        state[u] = [seq + 1, t + 8_333]
    for i in range(len(lines) - 1):  # a few swaps: late records
        if rng.random() < 0.05:
            lines[i], lines[i + 1] = lines[i + 1], lines[i]
    dgrams = [ln.encode() for _, ln in lines]
    hosts = [HOST0 + i * HOST_STEP_NS for i in range(len(dgrams))]
    out, out_h, i = [], [], 0
    while i < len(dgrams):
        k = int(rng.integers(1, 90))
        out.append(dgrams[i : i + k])
        out_h.append(hosts[i : i + k])
        i += k
    return out, out_h


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31))
def test_vector_and_small_paths_agree_with_one_tracker_per_sensor(seed: int) -> None:
    """TrackerSet's numpy path, its plain-Python path and a SeqTracker fed record by record
    give the same counters and drop the same duplicates."""
    rng = np.random.default_rng(seed)
    drains, hosts = drains_of(rng)
    sets = [TrackerSet(vector_from=1), TrackerSet(vector_from=10**9)]
    kept: list[list[tuple]] = [[], []]
    for drain, host in zip(drains, hosts, strict=True):
        for ts, out in zip(sets, kept, strict=True):
            p = parse_datagrams(drain, t_host_ns=host)
            ts.apply(p)
            out += sorted((k, int(s)) for k, a in p.batches.items() for s in a["seq"])
            out += sorted(("S", r.unit, r.seq) for r in p.status)
    ref: dict[tuple[str, int], SeqTracker] = {}
    ref_kept = []
    for drain, host in zip(drains, hosts, strict=True):
        got = []
        for d, h in zip(drain, host, strict=True):
            f = d.decode().split(",")
            tr = ref.setdefault((f[1], int(f[2])), SeqTracker())
            if tr.update(np.array([int(f[3])]), np.array([int(f[4])]), np.array([h]))[0]:
                got.append(((f[1], int(f[2]), "R"), int(f[3])) if f[5] == "R" else
                           ("S", f[1], int(f[3])))  # fmt: skip
        ref_kept += sorted(x for x in got if x[0] != "S") + sorted(x for x in got if x[0] == "S")
    assert kept[0] == kept[1] == ref_kept
    want = {k: tr.counts for k, tr in ref.items()}
    for ts in sets:
        got = {(u, s): ts.counts(u, s) for u, s in want}
        assert got == want
    assert sum(c.resyncs for c in want.values()) > 0  # the case is exercised
    # Spoofed seq and t_us jumps are resyncs: loss stays what the real gaps lost (< 30 each).
    assert all(c.lost < 30 * 400 for c in want.values())


def test_sensor_table_evicts_idle_sensors() -> None:
    # Finding 5: made-up unit ids fill the table; a real unit switched on later got
    # sensor_limit until a restart. Now the idle ones make room.
    ts = TrackerSet(max_sensors=64, evict_idle_s=10.0)
    junk = [rec(f"fake{i}", i % 16, 1) for i in range(64)]
    p = parse_datagrams([ln.encode() for ln in junk], t_host_ns=[0] * 64)
    ts.apply(p, now_s=100.0)
    assert len(ts) == 64 and p.accepted == 64
    real = parse_datagram(rec("imocap-real", 0, 5).encode())
    ts.apply(real, now_s=105.0)  # the junk is only 5 s idle: still refused
    assert real.rejected == {"sensor_limit": 1} and ts.evicted == 0
    p = parse_datagram(rec("fake3", 3, 2).encode())
    ts.apply(p, now_s=108.0)  # fake3 is seen again: most recently seen now
    for k in range(3):
        real = parse_datagram(rec("imocap-real", 0, 6 + k).encode())
        ts.apply(real, now_s=111.0 + k)
        assert real.rejected == {} and real.accepted == 1
    assert ("imocap-real", 0) in ts and ("fake3", 3) in ts
    assert ts.evicted == 16 and len(ts) == 64 - 16 + 1  # a batch of the oldest idle ones
    c = ts.counts("imocap-real", 0)
    assert (c.received, c.lost) == (3, 0)  # starts afresh
    # A sensor that comes back after eviction is a new sensor: its counters restart.
    back = parse_datagram(rec("fake0", 0, 9).encode())
    ts.apply(back, now_s=112.0)
    assert back.accepted == 1 and ts.counts("fake0", 0).received == 1
    # The health report says so (kinestream status, the recorder).
    from services.ingest.health import IngestStats

    h = IngestStats().report(site="s", instance="0", t_ns=1, uptime_s=1.0, trackers=ts)
    assert h.evicted == 16 and len(h.sensors) == len(ts)


def test_unit_allowlist_rejects_others_and_counts() -> None:
    ts = TrackerSet(allow_units=frozenset({"imocap-a"}))
    lines = [rec("imocap-a", 0, 1), rec("intruder", 0, 1), rec("intruder", 1, 7, "S"),
             rec("imocap-a", 1, 1), rec("intruder", 0, 2)]  # fmt: skip
    p = parse_datagram("\n".join(lines).encode())
    ts.apply(p)
    assert set(p.batches) == {("imocap-a", 0, "R"), ("imocap-a", 1, "R")} and p.status == []
    assert p.rejected == {"unit_not_allowed": 3}
    assert p.examples["unit_not_allowed"][1] == "unit intruder sensor 0"
    assert len(ts) == 2 and ("intruder", 0) not in ts


def test_allowed_units_setting() -> None:
    import tomllib

    from schemas.config import parse_clinic_config
    from schemas.errors import ConfigError
    from services.ingest.sources import allowed_units

    cfg = parse_clinic_config(
        tomllib.loads(
            'site = "s"\n[[beds]]\nid = "bed-1"\npatient = "p1"\n'
            '[[beds.sensors]]\nunit = "imocap-1"\nsensor = 0\nsegment = "right_upper_arm"\n'
            '[[beds.sensors]]\nunit = "imocap-1"\nsensor = 1\nsegment = "right_forearm"\n'
        )
    )
    assert allowed_units("assigned", clinic=cfg) == {"imocap-1"}
    assert allowed_units(["a", "b"], clinic=None) == {"a", "b"}
    assert allowed_units(None, clinic=cfg) is None
    with pytest.raises(ConfigError, match="clinic file"):
        allowed_units("assigned", clinic=None)


def test_source_filter_and_blocked_datagrams() -> None:
    from ipaddress import ip_network

    from services.ingest.sources import SourceFilter

    f = SourceFilter([ip_network("10.0.0.0/8"), ip_network("192.168.1.0/24")])
    assert f.allowed("10.1.2.3") and f.allowed("192.168.1.200")
    assert not f.allowed("192.168.2.1") and not f.allowed("127.0.0.1")
    assert not f.allowed("not an address")
    dgrams = [rec("u", 0, 1).encode(), "\n".join([rec("u", 0, 2), rec("u", 0, 3)]).encode()]
    p = parse_datagrams(dgrams, t_host_ns=[0, 0], blocked={1})
    assert p.batches[("u", 0, "R")]["seq"].tolist() == [1]
    assert p.rejected == {"source_not_allowed": 2} and p.records == 3
    assert p.examples["source_not_allowed"][0] == 1  # names the datagram (its sender)


def test_settings_allowlists(tmp_path) -> None:
    from runtime.settings import load_settings
    from schemas.errors import ConfigError
    from services.ingest.settings import IngestSettings

    clinic = tmp_path / "clinic.toml"
    clinic.write_text(
        'site = "c"\n[ingest]\nallow_units = "assigned"\n'
        'allow_sources = ["10.0.0.0/8", "fd00::/8"]\nevict_idle_s = 5\n'
    )
    s = load_settings(IngestSettings, config=clinic)
    assert s.allow_units == "assigned" and s.evict_idle_s == 5 and s.batch_ms == 2.0
    assert [str(n) for n in s.allow_sources] == ["10.0.0.0/8", "fd00::/8"]
    clinic.write_text('site = "c"\n[ingest]\nallow_units = ["imocap-1", "bad unit!"]\n')
    with pytest.raises(ConfigError, match="allow_units"):
        load_settings(IngestSettings, config=clinic)
    clinic.write_text('site = "c"\n[ingest]\nallow_sources = ["10.0.0.300/8"]\n')
    with pytest.raises(ConfigError, match="allow_sources"):
        load_settings(IngestSettings, config=clinic)


def test_drain_reads_queued_datagrams_with_kernel_receive_times() -> None:
    import select
    import socket
    import sys
    import time

    from services.ingest.batcher import DrainPolicy
    from services.ingest.settings import IngestSettings
    from services.ingest.udp import drain, enable_timestamps, open_socket

    settings = IngestSettings(host="127.0.0.1", port=0, batch_ms=1.0)
    sock, _ = open_socket(settings)
    with sock, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        stamped = enable_timestamps(sock)
        assert stamped == (sys.platform == "linux")
        policy = DrainPolicy(flush_ms=settings.flush_ms, batch_ms=settings.batch_ms)
        for attempt in range(2):  # the kernel may stamp the very first one late: try again
            sent = [f"IMC1,u,0,{k},{k * 8_333},R,{VALUES}".encode() for k in range(5)]
            t_send = time.time_ns()
            for d in sent:
                tx.sendto(d, sock.getsockname())
            deadline = time.monotonic() + 5
            while len(select.select([sock], [], [], 0.05)[0]) == 0:
                assert time.monotonic() < deadline
            t_read = time.time_ns()
            got, t_host, sources = drain(sock, policy, stamped=stamped)
            while len(got) < len(sent):  # all five queued: the next drain has the rest
                more = drain(sock, policy, stamped=stamped)
                got, t_host = got + more[0], t_host + more[1]
            assert got == sent and all(s[0] == "127.0.0.1" for s in sources)
            assert t_host == sorted(t_host) and t_send <= t_host[0]
            if not stamped or t_host[0] <= t_read or attempt:
                break
        if stamped:  # stamped on arrival, before the loop read them
            assert t_host[0] <= t_read


def test_spoofed_seq_and_t_us_jump_is_a_resync_bounded_by_host_time() -> None:
    """Fuzz finding 2: a spoofed record for a real unit with `seq` AND `t_us` far ahead (t_us
    "explaining" the gap) added ~2^31 to `lost` each time (live: 53,701,235,275 after ~600
    spoofs). A step may claim no more unit time than the host time that passed (+1 %, +1 s)."""
    tr = SeqTracker()
    seq, t, h = [], [], []
    for k in range(600):
        seq.append(k)
        t.append(1_000_000 + k * 8_333)
        h.append(HOST0 + k * 8_333_000)
        if k % 6 == 3:  # 100 spoofs, each right after a real record
            seq.append((k + 2**31 - 1) % SEQ_MOD)
            t.append(2**53 - 1)
            h.append(HOST0 + k * 8_333_000 + 1_000)
    for i in range(0, len(seq), 7):  # in drains of a few records
        tr.update(np.array(seq[i : i + 7]), np.array(t[i : i + 7]), np.array(h[i : i + 7]))
    c = tr.counts
    assert (c.lost, c.resyncs, c.reboots, c.received, c.duplicate) == (0, 100, 100, 700, 0)
    # A real gap is still loss: 3 s without records (359 lost at 120 Hz), 3 s of host time.
    tr = SeqTracker()
    tr.update(np.array([0, 1, 361]), np.array([0, 8_333, 361 * 8_333]),
              np.array([HOST0, HOST0 + 8_333_000, HOST0 + 361 * 8_333_000]))  # fmt: skip
    assert (tr.counts.lost, tr.counts.resyncs) == (359, 0)
    # ... but not if the host saw only 0.5 s of it (the unit's clock cannot run 6x fast):
    # the step may claim 0.5 s * 1.01 + 1 s, 1,569 records at most.
    tr = SeqTracker()
    tr.update(np.array([0, 1, 1600, 1601]), np.array([0, 8_333, 10**7, 10**7 + 8_333]),
              np.array([HOST0, HOST0 + 1, HOST0 + 5 * 10**8, HOST0 + 5 * 10**8 + 1]))  # fmt: skip
    assert (tr.counts.lost, tr.counts.resyncs) == (0, 1)


@pytest.mark.parametrize("vector_from", [1, 10**9])
def test_trackerset_spoofed_jumps_add_no_loss(vector_from: int) -> None:
    """The same through TrackerSet (numpy and plain-Python paths) on parsed datagrams."""
    ts = TrackerSet(vector_from=vector_from)
    drain, host = [], []
    for k in range(600):
        drain.append(f"IMC1,victim,0,{k},{1_000_000 + k * 8_333},R,{VALUES}".encode())
        host.append(HOST0 + k * 8_333_000)
        if k % 6 == 3:
            drain.append(f"IMC1,victim,0,{k + 2**31 - 1},{2**53 - 1},R,{VALUES}".encode())
            host.append(HOST0 + k * 8_333_000 + 1_000)
        if len(drain) >= 50:
            ts.apply(parse_datagrams(drain, t_host_ns=host))
            drain, host = [], []
    ts.apply(parse_datagrams(drain, t_host_ns=host))
    c = ts.counts("victim", 0)
    assert (c.lost, c.resyncs, c.reboots, c.received) == (0, 100, 100, 700)
