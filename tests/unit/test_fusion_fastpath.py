"""The engine's vectorised pass locked against the simple per-sensor path it replaces.

A simulated clinic (three units: raw data with reordering, loss, a resync hole, a duplicate and a
late sample; raw data with a unit reboot and one sensor pausing; device quaternions) goes through
`FusionEngine` as ingest bundles (one per arrival, holding every stream that arrived then), and
through `Reference` beside it: per sensor and batch the
session clock, `FilterBank.push` and `segment_quat`, exactly the pre-optimisation engine's
sequence (checked, when this test was written, against the pre-optimisation `FusionEngine`
itself: the same outputs bit for bit, the same calibrations and events). Orientation outputs
must be identical, segment quaternions within 1e-12, and each pass's published orientation and
segment bundles exactly its outputs, stream for stream; in 9D and 6D.
"""

from __future__ import annotations

from collections import defaultdict
from itertools import groupby
from operator import itemgetter

import numpy as np
import pytest

from schemas import bundles
from schemas.batches import (
    DEVICE_QUAT,
    FLAG_CALIBRATED,
    IMU,
    ORIENTATION,
    SEGMENT,
    BatchKind,
    concat,
    encode,
)
from schemas.config import parse_clinic_config
from schemas.quat import qconj, qmul
from services.fusion.assignment import Assignment, Slot
from services.fusion.clock import SessionClock
from services.fusion.engine import (
    BatchesOut,
    CalibrationOut,
    FusionEngine,
    OrientationOut,
    SegmentOut,
    expand,
)
from services.fusion.filters import FilterBank, Orientations
from services.fusion.settings import FusionSettings
from services.simulator.core import simulate_session
from tests.bundles_support import bundle, one

# benchmarks/fusion_digest.py takes three_beds from here.
from tests.fusion_support import (
    HOST0,
    SITE,
    bed,
    bundle_streams,
    messages,
    passes,
)


def segment_quat(q_es: np.ndarray, q_as: np.ndarray) -> np.ndarray:
    """R_EA = R_ES * R_AS⁻¹ for one mount, as the pre-optimisation engine had it (one matrix
    product: the rows of the (4, 4) right-multiplication matrix of R_AS⁻¹); the engine
    multiplies row by row. q_es (N, 4) sensor -> ENU, q_as (4,) sensor -> segment; w >= 0."""
    q = np.asarray(q_es, dtype=np.float64) @ qmul(np.eye(4), qconj(q_as))
    np.negative(q, out=q, where=q[:, :1] < 0)
    return q


class Reference:
    """The simple path: one sensor at a time, one numpy call chain per batch."""

    def __init__(self, config, settings: FusionSettings) -> None:
        self.s = settings
        self.assignment = Assignment(config)
        self.bank = FilterBank(
            mode9d=settings.mode == "9d",
            resync_gap_s=settings.resync_gap_s,
            reorder_window_s=settings.reorder_window_s,
        )
        self.clocks: dict[str, SessionClock] = {}
        # calibrated R_AS and the session time it applies from
        self.mounts: dict[tuple[str, int], tuple[np.ndarray, int]] = {}
        self.inbox: dict[tuple[str, int], list[tuple[BatchKind, np.ndarray]]] = {}
        self.arrival: dict[tuple[str, int], int] = {}
        self.ori: dict[tuple[str, int], list[np.ndarray]] = defaultdict(list)
        self.seg: dict[tuple[str, str], list[np.ndarray]] = defaultdict(list)

    def handle(self, unit: str, sensor: int, kind: BatchKind, data: np.ndarray, now: int) -> None:
        if (unit, sensor) in self.assignment.slots:
            self.inbox.setdefault((unit, sensor), []).append((kind, data))
            self.arrival[(unit, sensor)] = now

    def tick(self, now: int) -> None:
        inbox, self.inbox = self.inbox, {}
        results: list[tuple[Slot, Orientations]] = []
        for key, parts in inbox.items():
            slot = self.assignment.slots[key]
            i = 0
            while i < len(parts):
                j = i + 1
                while (
                    j < len(parts)
                    and parts[j][0] is parts[i][0]
                    and parts[j][1]["t_us"][0] >= parts[j - 1][1]["t_us"][-1] - 1_000_000
                ):
                    j += 1
                data = concat(parts[i][0], [p[1] for p in parts[i:j]])
                self.run(slot, parts[i][0], data, self.arrival[key], results)
                i = j
        self.emit(results)
        stale = int(max(self.s.reorder_window_s, self.s.stale_flush_s) * 1e9)
        for key, outs in self.bank.flush_stale(now, after_ns=stale).items():
            self.emit([(self.assignment.slots[key], o) for o in outs])

    def run(self, slot: Slot, kind: BatchKind, data: np.ndarray, now: int, results: list) -> None:
        clock = self.clocks.setdefault(
            slot.unit, SessionClock(window_s=self.s.clock_window_s, slew_s=self.s.clock_slew_s)
        )
        jumped = clock.restarts_with(data["t_us"], data["t_host_ns"])
        if jumped:  # the old epoch is mapped with the old clock first
            for key in [k for k in self.bank.streams if k[0] == slot.unit]:
                results += [(self.assignment.slots[key], o) for o in self.bank.flush(*key)]
            self.emit(results)
            results.clear()
        clock.observe(data["t_us"], data["t_host_ns"], jumped=jumped)
        outs = self.bank.push(slot.unit, slot.sensor, kind, data, now_ns=now)
        results += [(slot, o) for o in outs]

    def emit(self, results: list[tuple[Slot, Orientations]]) -> None:
        for slot, o in results:
            key = (slot.unit, slot.sensor)
            t_ns = self.clocks[slot.unit].map(o.t_us)
            ori = np.zeros(len(o), dtype=ORIENTATION.dtype)
            ori["t_us"], ori["t_ns"], ori["quat"] = o.t_us, t_ns, o.quat
            ori["bias"], ori["flags"] = o.bias, o.flags
            self.ori[key].append(ori)
            seg = np.zeros(len(o), dtype=SEGMENT.dtype)
            seg["t_ns"] = t_ns
            seg["quat"] = segment_quat(o.quat, slot.mount)
            seg["flags"] = o.flags
            if key in self.mounts:  # calibrated from the message's t_ns on
                mount, from_ns = self.mounts[key]
                late = t_ns >= from_ns
                seg["quat"][late] = segment_quat(o.quat[late], mount)
                seg["flags"][late] |= FLAG_CALIBRATED
            self.seg[(slot.bed, slot.segment)].append(seg)


def three_beds() -> tuple[list, list[dict]]:
    """Three beds' messages in arrival order (clock drift, loss and reordering, a reboot and a
    pause, a device-quaternion unit) and the beds; also benchmarks/fusion_digest.py's input."""
    rng = np.random.default_rng(5)
    sims = [
        simulate_session(seed=61, duration_s=16.0, clock_drift_ppm=80.0),
        simulate_session(seed=62, duration_s=16.0, clock_drift_ppm=-60.0, arm="left"),
        simulate_session(seed=63, duration_s=16.0),
    ]
    msgs = sorted(
        messages(sims[0], "ua", kind=IMU, rng=rng, impair=True)
        + messages(sims[1], "ub", kind=IMU, rng=rng, reboot_at=420, pause=(1, 500, 550))
        + messages(sims[2], "uc", kind=DEVICE_QUAT, rng=rng),
        key=lambda m: m[0],
    )
    return msgs, [bed(1, "ua", "right"), bed(2, "ub", "left"), bed(3, "uc", "right")]


@pytest.fixture(scope="module", params=["9d", "6d"])
def run(request):
    msgs, beds = three_beds()
    cfg = parse_clinic_config({"site": SITE, "beds": beds})
    settings = FusionSettings(site=SITE, mode=request.param)
    eng, ref = FusionEngine(cfg, settings), Reference(cfg, settings)
    outs: list = []
    published: list = []  # per pass: (its outputs, its orientation bundle, its segment bundle)
    for end, arrived in passes(msgs):
        # What arrived together goes in one bundle, as one ingest drain publishes it.
        for arrival, same in groupby(arrived, key=itemgetter(0)):
            group = list(same)
            for _, unit, s, kind, x in group:
                ref.handle(unit, s, kind, x, arrival)
            eng.handle_bundle(bundle(bundle_streams(group)), now_ns=arrival)
        eng.tick(end)
        ref.tick(end)
        drained: list = []
        for o in eng.drain_batches():
            if isinstance(o, BatchesOut):
                expanded = o.expand()
                published.append((expanded, *o.bundles()))
                drained += expanded
            else:
                drained.append(o)
        outs += drained
        for o in drained:
            if isinstance(o, CalibrationOut) and o.msg.ok:
                for c in o.msg.sensors:
                    ref.mounts[(c.unit, c.sensor)] = (np.array(c.sensor_to_segment), o.msg.t_ns)
    assert eng.decode_errors == 0 and eng.unassigned == 0
    return eng, ref, outs, published


def test_orientation_outputs_are_identical_to_the_simple_path(run) -> None:
    eng, ref, outs, _ = run
    got: dict = defaultdict(list)
    for o in outs:
        if isinstance(o, OrientationOut):
            got[(o.unit, o.sensor)].append(o.data)
    assert set(got) == set(ref.ori) and len(got) == 6
    for key in got:
        a, b = np.concatenate(got[key]), np.concatenate(ref.ori[key])
        assert len(a) > 800, key
        assert a.tobytes() == b.tobytes(), key  # bit for bit, every field
    c = eng.bank.counters()
    # The impairments took the careful paths: late drops, resync, filled steps, the reboot.
    assert c["late_dropped"] >= 1 and c["resyncs"] >= 2 and c["resets"] >= 2
    assert eng.bank.streams[("ua", 0)].filt.filled == 3 + 1  # the 3 lost and the late one
    assert eng.bank.streams[("ua", 0)].buffer.duplicates == 1


def test_segment_outputs_match_the_simple_path(run) -> None:
    _, ref, outs, _ = run
    got: dict = defaultdict(list)
    for o in outs:
        if isinstance(o, SegmentOut):
            got[(o.bed, o.segment)].append(o.data)
    assert set(got) == set(ref.seg) and len(got) == 6
    for key in got:
        a, b = np.concatenate(got[key]), np.concatenate(ref.seg[key])
        assert np.array_equal(a["t_ns"], b["t_ns"]) and np.array_equal(a["flags"], b["flags"])
        assert np.abs(a["quat"] - b["quat"]).max() <= 1e-12, key
    # Every bed calibrated itself (auto) and its segments say so from then on.
    cals = [o.msg for o in outs if isinstance(o, CalibrationOut)]
    assert {c.bed for c in cals if c.ok} == {"bed-1", "bed-2", "bed-3"}
    for key in got:
        assert np.concatenate(got[key])["flags"][-50:].min() & FLAG_CALIBRATED, key


def test_published_bundles_are_the_outputs(run) -> None:
    """Each pass publishes one orientation and one segment bundle (`BatchesOut.bundles`): their
    streams are that pass's outputs, in order, sample for sample; and each output's batch
    payload is the `schemas.batches.encode` of its data."""
    _, _, outs, published = run
    n = 0
    for expanded, ori, seg in published:
        o_outs = [o for o in expanded if isinstance(o, OrientationOut) and len(o.data)]
        s_outs = [o for o in expanded if isinstance(o, SegmentOut) and len(o.data)]
        got_o, got_s = bundles.decode_streams(ori), bundles.decode_streams(seg)
        assert [(s.kind, s.owner, s.name) for s in got_o] == [
            (ORIENTATION, o.unit, str(o.sensor)) for o in o_outs
        ]
        assert [(s.kind, s.owner, s.name) for s in got_s] == [
            (SEGMENT, o.bed, o.segment) for o in s_outs
        ]
        for st, o in zip(got_o + got_s, o_outs + s_outs, strict=True):
            assert st.samples.tobytes() == o.data.tobytes()
        n += len(o_outs)
    assert n > 1000 and len(published) > 300
    for o in outs:
        if isinstance(o, OrientationOut):
            assert o.payload == encode(ORIENTATION, o.data)
        elif isinstance(o, SegmentOut):
            assert o.payload == encode(SEGMENT, o.data)


def test_bundle_input_errors_are_counted_not_raised() -> None:
    cfg = parse_clinic_config({"site": SITE, "beds": [bed(1, "ua", "right")]})
    eng = FusionEngine(cfg, FusionSettings(site=SITE))
    x = IMU.empty(3)
    x["acc"], x["gyr"], x["mag"] = (0, 0, 9.81), 0.0, (20.0, 0, -40.0)
    good = one(IMU, "ua", 0, x)
    eng.handle_bundle(good[:-1], now_ns=0)  # truncated
    eng.handle_bundle(encode(IMU, x), now_ns=0)  # a plain batch, not a bundle
    bad_id = bundles.BundleWriter()
    bad_id.add(IMU, "ua/0", "0", x)  # an owner the key grammar refuses
    eng.handle_bundle(bad_id.finish(), now_ns=0)
    wrong_kind = one(ORIENTATION, "ua", 0, ORIENTATION.empty(2))
    eng.handle_bundle(wrong_kind, now_ns=0)
    assert eng.decode_errors == 4 and eng.samples_in == 0 and eng.unassigned == 0
    eng.handle_bundle(good, now_ns=0)
    eng.handle_bundle(one(IMU, "zz", 0, x), now_ns=0)
    assert eng.samples_in == 3 and eng.unassigned == 3 and eng.decode_errors == 4
    assert eng.unassigned_units == {"zz"}
    # A fault part-way: the bundle is refused whole (as the recorder and kinematics refuse
    # it: what fusion processes is what gets recorded), one error.
    tail = bundle([(IMU, "ua", 1, x), (IMU, "ua", 0, x)])
    eng.handle_bundle(tail[:-5], now_ns=0)
    assert eng.samples_in == 3 and eng.decode_errors == 5
    eng.handle_bundle(good + b"\0", now_ns=0)  # a byte after the last stream
    assert eng.samples_in == 3 and eng.decode_errors == 6
    # A wrong-kind stream among good ones is counted and the others still go in.
    eng.handle_bundle(
        bundle([(ORIENTATION, "ua", 0, ORIENTATION.empty(1)), (IMU, "ua", 0, x)]), now_ns=0
    )
    assert eng.samples_in == 6 and eng.decode_errors == 7


def test_a_raw_stream_without_a_sensor_number_is_a_decode_error() -> None:
    cfg = parse_clinic_config({"site": SITE, "beds": [bed(1, "ua", "right")]})
    eng = FusionEngine(cfg, FusionSettings(site=SITE))
    eng.handle_bundle(one(IMU, "ua", "x", IMU.empty(3)), now_ns=0)
    eng.handle_bundle(one(IMU, "ua", "01", IMU.empty(3)), now_ns=0)  # one spelling per sensor
    assert eng.decode_errors == 2 and eng.unassigned == 0 and not eng.unassigned_units


def test_clock_scalar_observation_equals_the_array_path() -> None:
    """`observe_row` (with its array fallback) maps exactly like restarts_with + observe, over
    drift, jitter, two sensors per unit, bucket boundaries and a forward jump."""
    rng = np.random.default_rng(3)
    t_us = 7_000_000 + np.rint(np.arange(4000) * 1e6 / 120 * (1 + 90e-6)).astype(np.int64)
    t_us[3000:] += 3_600_000_000  # the unit clock jumps an hour: `observe_row` declines
    host = HOST0 + np.arange(4000) * 8_333_333 + 300_000 + rng.exponential(2e6, 4000).astype(int)
    fast, slow = SessionClock(), SessionClock()
    paths = {0: 0, 1: 0, None: 0}
    k = 0
    while k < len(t_us):
        j = min(k + int(rng.integers(1, 12)), len(t_us))
        t, h = t_us[k:j], host[k:j]
        for _ in (0, 1):  # both sensors of the unit: the same frames
            y = h - t * 1000
            i = int(np.argmin(y))
            c = fast.observe_row(int(t[0]), int(t[-1]), int(y[i]), int(t[i]))
            paths[c] += 1
            if c is None:
                fast.observe(t, h, jumped=fast.restarts_with(t, h))
            elif c:
                fast.observe(t, h, jumped=False)
            slow.observe(t, h, jumped=slow.restarts_with(t, h))
            assert np.array_equal(fast.map(t), slow.map(t))
        k = j
    assert paths[0] > 500 and paths[1] > 5 and paths[None] >= 1
    assert fast.drift_ppm == slow.drift_ppm


def test_nan_and_infinity_are_dropped_as_if_never_sent() -> None:
    """A record with NaN or infinity (never from ingest; anyone on the bus can publish) would
    corrupt a filter for good. The engine drops it before the clock and the filter see it:
    the outputs equal those of the same stream without those records, bit for bit."""
    rng = np.random.default_rng(9)
    msgs = sorted(
        messages(simulate_session(seed=71, duration_s=6.0), "ua", kind=IMU, rng=rng)
        + messages(simulate_session(seed=72, duration_s=6.0), "uc", kind=DEVICE_QUAT, rng=rng),
        key=lambda m: m[0],
    )
    poisoned, clean, n_bad = [], [], 0
    for i, (arrival, unit, s, kind, x) in enumerate(msgs):
        bad = np.zeros(len(x), dtype=bool)
        if i < 2 or i % 17 == 5:  # the very first batches too: the per-sensor path
            bad[rng.integers(0, len(x))] = True
        if i % 101 == 50:
            bad[:] = True  # a whole batch
        y = x.copy()
        for j in np.flatnonzero(bad):
            if kind is IMU:
                y[j][str(rng.choice(["acc", "gyr", "mag"]))][int(rng.integers(3))] = rng.choice(
                    [np.nan, np.inf, -np.inf]
                )
            else:
                y[j]["quat"][int(rng.integers(4))] = np.nan
        n_bad += int(bad.sum())
        poisoned.append((arrival, unit, s, kind, y))
        if (~bad).any():
            clean.append((arrival, unit, s, kind, x[~bad]))
    cfg = parse_clinic_config(
        {"site": SITE, "beds": [bed(1, "ua", "right"), bed(3, "uc", "right")]}
    )

    def outputs(stream) -> dict:
        eng = FusionEngine(cfg, FusionSettings(site=SITE))
        got: dict = defaultdict(list)
        for end, arrived in passes(stream):
            for arrival, unit, s, kind, x in arrived:  # one bundle per stream
                eng.handle_bundle(one(kind, unit, s, x), now_ns=arrival)
            eng.tick(end)
            for o in expand(eng.drain_batches()):
                if isinstance(o, OrientationOut):
                    got["orientation", o.unit, o.sensor].append(o.data)
                elif isinstance(o, SegmentOut):
                    got["segment", o.bed, o.segment].append(o.data)
        got["nonfinite"] = eng.nonfinite
        got["health"] = eng.health(end).nonfinite
        return got

    a, b = outputs(poisoned), outputs(clean)
    assert n_bad > 30 and a["nonfinite"] == a["health"] == n_bad and b["nonfinite"] == 0
    assert set(a) == set(b)
    for key in a:
        if key in ("nonfinite", "health"):
            continue
        x, y = np.concatenate(a[key]), np.concatenate(b[key])
        assert len(x) > 300 and np.isfinite(x["quat"]).all(), key
        assert x.tobytes() == y.tobytes(), key
