"""Alignment of two segment streams: SLERP to the distal times, staleness, waiting, flushing."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.quat import from_rotation, to_rotation
from services.kinematics.align import MS, JointAligner

RATE_NS = 16_666_667  # 60 Hz
W = np.deg2rad(90.0)  # the proximal segment turns at 90 °/s about its X axis


def prox_quat(t_ns: np.ndarray) -> np.ndarray:
    return from_rotation(Rotation.from_rotvec(np.outer(t_ns * 1e-9 * W, [1.0, 0.0, 0.0])))


def dist_quat(t_ns: np.ndarray) -> np.ndarray:
    return from_rotation(Rotation.from_rotvec(np.outer(t_ns * 1e-9 * 0.5, [0.0, 0.0, 1.0])))


def grid(n: int, offset_ns: int = 0) -> np.ndarray:
    return offset_ns + np.arange(n, dtype=np.int64) * RATE_NS


def angle_deg(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    return np.rad2deg((to_rotation(qa).inv() * to_rotation(qb)).magnitude())


def test_slerp_to_distal_times_is_exact_for_a_constant_rate_turn() -> None:
    tp, td = grid(120, offset_ns=7 * MS), grid(120)
    al = JointAligner()
    al.push_proximal(tp, prox_quat(tp))
    al.push_distal(td, dist_quat(td))
    out = al.pull(now_ns=0)
    # Emitted on every distal timestamp: 119 are bracketed by the proximal stream, the first
    # lies 7 ms before the first proximal sample and is held (within the 10 ms tolerance).
    np.testing.assert_array_equal(out.t_ns, td)
    np.testing.assert_allclose(angle_deg(out.q_prox[1:], prox_quat(out.t_ns[1:])), 0, atol=1e-6)
    np.testing.assert_allclose(angle_deg(out.q_dist, dist_quat(out.t_ns)), 0, atol=1e-9)
    # The held first sample is the proximal one 7 ms later: 0.63° away, not extrapolated.
    assert angle_deg(out.q_prox[:1], prox_quat(tp[:1]))[0] == pytest.approx(0, abs=1e-9)
    assert out.stale == 0 and al.stale == 0


def test_distal_waits_for_the_proximal_stream() -> None:
    tp, td = grid(60), grid(60, offset_ns=5 * MS)
    al = JointAligner()
    al.push_distal(td, dist_quat(td), now_ns=0)
    assert len(al.pull(now_ns=100 * MS)) == 0  # nothing to pair with yet, still waiting
    assert al.pending == 60
    al.push_proximal(tp[:30], prox_quat(tp[:30]), now_ns=100 * MS)
    out = al.pull(now_ns=100 * MS)
    assert len(out) == 29  # td[k] = tp[k] + 5 ms: bracketed for k < 29
    al.push_proximal(tp[30:], prox_quat(tp[30:]), now_ns=120 * MS)
    out2 = al.pull(now_ns=120 * MS)
    out3 = al.pull(now_ns=0, flush=True)
    assert len(out) + len(out2) + len(out3) == 60  # the last one is held (5 ms < tolerance)
    assert al.stale == 0


@pytest.mark.parametrize("gap_ms", [150, 400])
def test_stale_proximal_emits_nothing_and_counts(gap_ms: int) -> None:
    td = grid(180)
    tp = grid(180, offset_ns=3 * MS)
    hole = (tp > 1_000 * MS) & (tp < (1_000 + gap_ms) * MS)
    tp = tp[~hole]
    al = JointAligner(stale_ns=100 * MS, tolerance_ns=10 * MS)
    al.push_proximal(tp, prox_quat(tp))
    al.push_distal(td, dist_quat(td))
    out = al.pull(now_ns=0, flush=True)
    # Independent expectation: a distal sample is emitted when the proximal samples around it
    # are at most 100 ms apart, or one of them is within 10 ms.
    i = np.searchsorted(tp, td)
    lo = tp[np.clip(i - 1, 0, len(tp) - 1)]
    hi = tp[np.clip(i, 0, len(tp) - 1)]
    inside = (i > 0) & (i < len(tp))
    near = (np.abs(td - lo) <= 10 * MS) | (np.abs(hi - td) <= 10 * MS)
    ok = (inside & (hi - lo <= 100 * MS)) | near
    assert (~ok).sum() > 0
    np.testing.assert_array_equal(out.t_ns, td[ok])
    assert out.stale == al.stale == int((~ok).sum())
    np.testing.assert_allclose(angle_deg(out.q_prox, prox_quat(out.t_ns)), 0, atol=0.9)


def test_lost_samples_shorter_than_stale_are_interpolated() -> None:
    td = grid(120)
    tp = np.delete(grid(120, offset_ns=2 * MS), [40, 41, 42, 43])  # 83 ms hole < 100 ms
    al = JointAligner()
    al.push_proximal(tp, prox_quat(tp))
    al.push_distal(td, dist_quat(td))
    out = al.pull(flush=True)
    assert len(out) == 120 and al.stale == 0
    # (the first distal sample precedes the proximal stream by 2 ms: held, not interpolated)
    np.testing.assert_allclose(angle_deg(out.q_prox[1:], prox_quat(out.t_ns[1:])), 0, atol=1e-6)


def test_proximal_stops_then_distal_times_out_as_stale() -> None:
    td = grid(120)
    tp = grid(60)
    al = JointAligner(max_wait_ns=250 * MS)
    al.push_proximal(tp, prox_quat(tp), now_ns=0)
    al.push_distal(td, dist_quat(td), now_ns=0)
    first = al.pull(now_ns=0)
    assert len(first) == 60 and al.pending == 60  # the rest waits for the proximal segment
    assert len(al.pull(now_ns=200 * MS)) == 0 and al.pending == 60
    late = al.pull(now_ns=300 * MS)  # waited longer than max_wait: decided, all stale
    assert len(late) == 0 and late.stale == 60 and al.stale == 60 and al.pending == 0


def test_stale_distal_counts_the_proximal_samples_it_misses() -> None:
    tp = grid(240)
    td = grid(240, offset_ns=4 * MS)
    td = td[(td < 1_000 * MS) | (td > 2_000 * MS)]  # the distal segment is silent for 1 s
    al = JointAligner()
    al.push_proximal(tp, prox_quat(tp))
    al.push_distal(td, dist_quat(td))
    out = al.pull(flush=True)
    assert len(out) == len(td)  # every distal sample pairs up
    missed = int(((tp > td[td < 1_000 * MS][-1]) & (tp < td[td > 2_000 * MS][0])).sum())
    assert missed > 55 and al.stale == missed


def test_distal_that_stops_while_proximal_goes_on_is_counted() -> None:
    tp, td = grid(200), grid(100, offset_ns=4 * MS)
    al = JointAligner(max_wait_ns=250 * MS)
    al.push_distal(td, dist_quat(td), now_ns=0)
    al.push_proximal(tp, prox_quat(tp), now_ns=0)
    assert len(al.pull(now_ns=0)) == 100
    assert al.pull(now_ns=100 * MS).stale == 0  # too early to tell
    later = al.pull(now_ns=1_000 * MS)
    assert later.stale == int((tp > td[-1]).sum()) == 100


def test_never_extrapolates_beyond_the_tolerance() -> None:
    tp = grid(30)
    td = grid(40, offset_ns=1 * MS)  # 10 samples past the proximal stream's end
    al = JointAligner(tolerance_ns=10 * MS)
    al.push_proximal(tp, prox_quat(tp))
    al.push_distal(td, dist_quat(td))
    out = al.pull(flush=True)
    # td[29] = tp[29] + 1 ms is held; td[30:] are 17.7 ms or more past it: not emitted.
    assert len(out) == 30 and al.stale == 10
    np.testing.assert_allclose(angle_deg(out.q_prox[-1:], prox_quat(tp[-1:])), 0, atol=1e-9)


def test_chunked_input_gives_the_same_output_as_one_batch() -> None:
    rng = np.random.default_rng(0)
    tp = np.sort(rng.choice(grid(600, offset_ns=5 * MS), 520, replace=False))  # losses
    td = np.sort(rng.choice(grid(600), 560, replace=False))
    whole = JointAligner()
    whole.push_proximal(tp, prox_quat(tp))
    whole.push_distal(td, dist_quat(td))
    ref = whole.pull(flush=True)
    al = JointAligner()
    got_t, got_q = [], []
    ip = id_ = 0
    while ip < len(tp) or id_ < len(td):
        n1, n2 = rng.integers(0, 9, size=2)
        al.push_proximal(tp[ip : ip + n1], prox_quat(tp[ip : ip + n1]))
        al.push_distal(td[id_ : id_ + n2], dist_quat(td[id_ : id_ + n2]))
        ip, id_ = ip + n1, id_ + n2
        out = al.pull(now_ns=0)
        got_t.append(out.t_ns)
        got_q.append(out.q_prox)
    out = al.pull(flush=True)
    got_t.append(out.t_ns)
    got_q.append(out.q_prox)
    np.testing.assert_array_equal(np.concatenate(got_t), ref.t_ns)
    np.testing.assert_allclose(np.concatenate(got_q), ref.q_prox, atol=1e-12)
    assert al.stale == whole.stale


def test_duplicates_and_out_of_order_samples_are_dropped() -> None:
    t = grid(10)
    al = JointAligner()
    al.push_distal(t[:6], dist_quat(t[:6]))
    al.push_distal(t[3:], dist_quat(t[3:]))  # 3 repeats
    al.push_proximal(
        t[[1, 0, 2, 2, 3, 4, 5, 6, 7, 8, 9]], prox_quat(t[[1, 0, 2, 2, 3, 4, 5, 6, 7, 8, 9]])
    )
    out = al.pull(flush=True)
    np.testing.assert_array_equal(out.t_ns, t)
    assert al.dropped == 4


# --- the bed pipeline and the engine (pure, bytes in/out) -------------------------------------
def segment_batch(t_ns: np.ndarray, q: np.ndarray, flags: int = 0) -> np.ndarray:
    from schemas.batches import SEGMENT

    x = SEGMENT.empty(len(t_ns))
    x["t_ns"], x["quat"], x["flags"] = t_ns, q, flags
    return x


def test_bed_creates_joints_from_the_segments_it_sees() -> None:
    from services.kinematics.pipeline import BedKinematics

    bed = BedKinematics(site="s", bed="b")
    t = grid(30)
    q = prox_quat(t)
    bed.push("thorax", segment_batch(t, q), now_ns=0)
    assert bed.process(now_ns=0) == []  # no joint yet
    bed.push("right_upper_arm", segment_batch(t, q), now_ns=0)
    out = bed.process(now_ns=0)
    # The shoulder starts at once from the thorax samples already seen.
    assert [jid for jid, _ in out] == ["right_shoulder"] and len(out[0][1]) == 30
    bed.push("right_forearm", segment_batch(t, q), now_ns=0)
    assert [(jid, len(x)) for jid, x in bed.process(now_ns=0)] == [("right_elbow", 30)]
    assert set(bed.joints) == {"right_shoulder", "right_elbow"}
    assert bed.segments_in == 90 and bed.angles_out == 60 and bed.stale_skipped == 0


def test_engine_routes_bytes_and_counts_bad_input() -> None:
    from schemas import bundles, keys
    from schemas.batches import IMU, JOINT, SEGMENT
    from schemas.messages import KinematicsHealth, from_bytes
    from services.kinematics.engine import Engine
    from services.kinematics.settings import KinematicsSettings
    from tests.bundles_support import bundle, one, streams

    eng = Engine(KinematicsSettings(site="s", beds=["b1"]))
    t = grid(12)
    batch = segment_batch(t, prox_quat(t))

    def put(bed: str, seg: str, data: bytes | None = None) -> list:
        eng.on_segments(one(SEGMENT, bed, seg, batch) if data is None else data, now_ns=0)
        return eng.process(now_ns=0)

    assert put("b1", "right_upper_arm") == []
    out = put("b1", "right_forearm")
    # One joint bundle per pass, on this instance's data key.
    assert [k for k, _ in out] == [keys.data("s", "joint", "0")]
    ((kind, bed, jid, angles),) = streams(out[0][1])
    assert (kind, bed, jid, len(angles)) == (JOINT, "b1", "right_elbow", 12)
    np.testing.assert_allclose(angles["angles"][:, :2], 0, atol=1e-12)
    # Another bed is not this process's; garbage is counted, not fatal.
    assert put("b2", "right_forearm") == []
    assert put("b1", "right_forearm", b"junk") == []
    # A stream of another kind is counted, the bundle's segment streams still go in.
    t2 = grid(12, offset_ns=int(t[-1]) + RATE_NS)
    later = segment_batch(t2, prox_quat(t2))
    mixed = bundle(
        [
            (SEGMENT, "b1", "right_upper_arm", later),
            (IMU, "b1", "right_forearm", IMU.empty(2)),
            (SEGMENT, "b1", "right_forearm", later),
        ]
    )
    (out,) = put("b1", "right_forearm", mixed)
    assert [(s.owner, s.name, len(s.samples)) for s in bundles.decode_streams(out[1])] == [
        ("b1", "right_elbow", 12)
    ]
    health = [p for k, p in eng.tick(now_ns=1) if k == keys.health("s", "kinematics", "0")]
    h = from_bytes(KinematicsHealth, health[0])
    assert (h.segments_in, h.angles_out, h.decode_errors) == (48, 24, 2)


def test_engine_takes_every_bed_of_a_bundle_and_answers_in_one_bundle() -> None:
    """One fusion bundle holds many beds' segments: each bed of this worker gets its own, the
    pass answers with one joint bundle holding every bed's joints."""
    from schemas import keys
    from schemas.batches import JOINT, SEGMENT
    from services.kinematics.engine import Engine
    from services.kinematics.settings import KinematicsSettings
    from tests.bundles_support import bundle, streams

    eng = Engine(KinematicsSettings(site="s", beds=["b1", "b2"], instance="k7"))
    t = grid(12)
    up, fore = segment_batch(t, prox_quat(t)), segment_batch(t, dist_quat(t))
    payload = bundle(
        [(SEGMENT, b, "right_upper_arm", up) for b in ("b1", "b2", "b3")]
        + [(SEGMENT, b, "right_forearm", fore) for b in ("b3", "b2", "b1")]
    )
    eng.on_segments(payload, now_ns=0)
    (out,) = eng.process(now_ns=0)
    assert out[0] == keys.data("s", "joint", "k7")
    got = streams(out[1])
    assert [(k, b, j, len(x)) for k, b, j, x in got] == [
        (JOINT, "b1", "right_elbow", 12),
        (JOINT, "b2", "right_elbow", 12),
    ]  # b3 is not this worker's
    assert got[0][3].tobytes() == got[1][3].tobytes()  # the same input, the same angles
    assert np.abs(got[0][3]["angles"][:, 0]).max() > 0.05  # radians: the forearm turns
    assert eng.process(now_ns=0) == []  # nothing new: no empty bundle


def test_workers_share_beds_by_a_stable_hash() -> None:
    from services.kinematics.engine import Engine
    from services.kinematics.settings import KinematicsSettings

    beds = [f"bed-{i}" for i in range(40)]
    owners = [
        [b for b in beds if Engine(KinematicsSettings(workers=3, worker=w)).accepts(b)]
        for w in range(3)
    ]
    assert sorted(b for o in owners for b in o) == sorted(beds) and all(owners)
    with pytest.raises(ValueError):
        KinematicsSettings(workers=2, worker=2)


def test_engine_drops_segment_samples_that_are_no_rotation() -> None:
    from schemas.batches import JOINT, SEGMENT
    from services.kinematics.engine import Engine
    from services.kinematics.settings import KinematicsSettings
    from tests.bundles_support import one, streams

    t = grid(12)
    good = segment_batch(t, prox_quat(t))
    bad = good.copy()
    bad["quat"][3] = np.nan
    bad["quat"][5] = 0.0
    bad["quat"][7] *= 3.0
    bad["quat"][8, 0] = np.inf
    results = {}
    for name, forearm in (("clean", good), ("poisoned", bad)):
        eng = Engine(KinematicsSettings(site="s", beds=["b1"]))
        eng.on_segments(one(SEGMENT, "b1", "right_upper_arm", good), now_ns=0)
        eng.on_segments(one(SEGMENT, "b1", "right_forearm", forearm), now_ns=0)
        (out,) = eng.process(now_ns=0)
        ((kind, _, jid, angles),) = streams(out[1])
        assert (kind, jid) == (JOINT, "right_elbow")
        results[name] = (angles, eng.invalid)
    (clean, n_clean), (poisoned, n_bad) = results["clean"], results["poisoned"]
    assert (n_clean, n_bad) == (0, 4)
    assert np.isfinite(poisoned["angles"][:, :2]).all() and len(poisoned) >= 8
    # What is left equals the clean session's angles at the same times.
    same = np.isin(clean["t_ns"], poisoned["t_ns"])
    np.testing.assert_allclose(poisoned["angles"][:, :2], clean["angles"][same, :2], atol=1e-9)


# --- the engine: any split of the input, hostile input, bounded tables, clocks -------------------
def _arm_beds(n_beds: int, seconds: float, *, two_units: bool = False) -> dict:
    """Per bed (upper arm, forearm) SEGMENT arrays at 120 Hz of a simulated session, each bed
    its own seed; `two_units`: the upper arm on another unit, its times 3 ms later."""
    from schemas.batches import SEGMENT
    from services.simulator.core import simulate_session

    beds = {}
    for b in range(n_beds):
        s = simulate_session(arm="right", seed=b, rate_hz=120.0, noise=0.0, duration_s=seconds)
        t = 1_700_000_000_000_000_000 + (s.t_s * 1e9).astype(np.int64) + b * 1_000
        pair = []
        for seg in s.segments:
            x = SEGMENT.empty(s.n)
            shift = 3_000_000 if two_units and seg == s.segments[0] else 0
            x["t_ns"], x["quat"] = t + shift, s.segment_quat[seg]
            pair.append((seg, x))
        beds[f"bed-{b}"] = pair
    return beds


def _run_engine(
    bundles_in: list[bytes], *, eng=None, settings=None, every: int = 1, joined: bool = False
) -> dict:
    """Feed bundles (process after each, as an idle service does, or after `every`: a
    backlog, `joined` handed over together as the service loop does), flush; joint samples
    per (bed, joint), concatenated."""
    from schemas import bundles
    from services.kinematics.engine import Engine
    from services.kinematics.settings import KinematicsSettings

    eng = eng or Engine(settings or KinematicsSettings(site="s", functional=False))
    out = []
    for k in range(0, len(bundles_in), every if joined else 1):
        if joined:
            eng.on_segment_bundles(bundles_in[k : k + every], now_ns=k)
        else:
            eng.on_segments(bundles_in[k], now_ns=k)
        if joined or k % every == every - 1:
            out += eng.process(now_ns=k)
    for bed in list(eng.beds):
        out += eng._summary(bed, now_ns=len(bundles_in) + 1)
    got: dict = {}
    for key, p in out:
        if "/data/joint/" in key:
            for st in bundles.decode_streams(p):
                got.setdefault((st.owner, st.name), []).append(st.samples)
    return {k: np.concatenate(v) for k, v in got.items()}


def _split(beds: dict, cuts: list[int]) -> list[bytes]:
    """One bundle per stretch between `cuts` (sample indices), every bed's segments in it."""
    from schemas.batches import SEGMENT
    from tests.bundles_support import bundle

    n = len(next(iter(beds.values()))[0][1])
    edges = [0, *[c for c in cuts if 0 < c < n], n]
    return [
        bundle([(SEGMENT, bed, seg, x[a:b]) for bed, pair in beds.items() for seg, x in pair])
        for a, b in itertools.pairwise(edges)
    ]


@pytest.mark.parametrize("two_units", [False, True])
def test_any_split_of_the_segment_bundles_gives_the_same_joint_angles(two_units: bool) -> None:
    """Per sample, all at once, or cut anywhere: the same joint samples, bit for bit (the
    shared-timestamp path and the general one agree, beds computed together or apart)."""
    beds = _arm_beds(4, 8.0, two_units=two_units)
    n = len(beds["bed-0"][0][1])
    rng = np.random.default_rng(7)
    runs = {
        "per sample": _split(beds, list(range(1, n))),
        "all at once": _split(beds, []),
        "random": _split(beds, sorted(rng.choice(n, 200, replace=False).tolist())),
    }
    # And each bed on its own, one sample per bundle, beds interleaved as fusion passes do.
    from schemas.batches import SEGMENT
    from tests.bundles_support import bundle

    runs["one bed per bundle"] = [
        bundle([(SEGMENT, bed, seg, x[k : k + 1]) for seg, x in beds[bed]])
        for k in range(n)
        for bed in beds
    ]
    got = {name: _run_engine(b) for name, b in runs.items()}
    got["per sample, computed every 7 bundles"] = _run_engine(runs["per sample"], every=7)
    got["per sample, 7 bundles handed over together"] = _run_engine(
        runs["one bed per bundle"], every=7, joined=True
    )
    ref = got.pop("all at once")
    assert sorted(ref) == [(f"bed-{b}", "right_elbow") for b in range(4)]
    for (bed, _), x in ref.items():
        assert len(x) == n  # every forearm sample (the last waits for the flush when offset)
        np.testing.assert_array_equal(x["t_ns"], beds[bed][1][1]["t_ns"])
    for name, other in got.items():
        assert sorted(other) == sorted(ref), name
        for k in ref:
            assert other[k].tobytes() == ref[k].tobytes(), (name, k)


def test_hostile_segment_bundles_are_counted_and_the_good_data_comes_out_bit_for_bit() -> None:
    from schemas import bundles as B
    from schemas.batches import IMU, SEGMENT
    from schemas.messages import KinematicsHealth, from_bytes
    from services.kinematics.engine import Engine
    from services.kinematics.settings import KinematicsSettings
    from tests.bundles_support import bundle

    beds = _arm_beds(2, 4.0)
    good = _split(beds, list(range(0, 480, 6)))
    clean = _run_engine(good)
    rng = np.random.default_rng(3)
    x = beds["bed-0"][0][1][:3]
    hostile = [
        b"",
        b"KS",
        rng.bytes(200),
        good[3][:-5],  # truncated
        good[3] + b"\x00",  # trailing bytes
        bundle([(IMU, "bed-0", "right_forearm", IMU.empty(3))]),  # another kind
        bundle([(SEGMENT, "bed-0", "left_tail", x), (SEGMENT, "bed-0", "x" * 64, x)]),
        B.BundleWriter().finish()[:4] + (2**31).to_bytes(4, "little"),  # claims 2^31 streams
    ]
    mixed = []
    for k, p in enumerate(good):
        mixed += [hostile[k % len(hostile)], p]
    eng = Engine(KinematicsSettings(site="s", functional=False))
    got = _run_engine(mixed, eng=eng)
    assert sorted(got) == sorted(clean)
    for k in clean:
        assert got[k].tobytes() == clean[k].tobytes()
    (h,) = [from_bytes(KinematicsHealth, p) for k, p in eng.tick(now_ns=10**12) if "health" in k]
    per = len(good) // len(hostile)  # each hostile payload went in this often (at least)
    assert h.rejected["bundle"] >= 6 * per and h.rejected["kind"] >= per
    assert h.rejected["segment"] >= 2 * per  # unknown segment names: counted, ignored
    assert set(eng.beds) == {"bed-0", "bed-1"}
    assert eng.beds["bed-0"].segments == {"right_upper_arm", "right_forearm"}


def test_control_messages_outside_the_grammar_or_garbage_are_counted() -> None:
    """A bed id Zenoh carries but the key grammar refuses (`a.b`, 70 characters), JSON garbage
    or the wrong message: counted by reason, nothing created, nothing raised later."""
    from schemas import keys
    from schemas.messages import KinematicsHealth, SessionCommand, from_bytes
    from services.kinematics.engine import Engine
    from services.kinematics.settings import KinematicsSettings

    eng = Engine(KinematicsSettings(site="s", analytics_period_s=0.001))
    stop = SessionCommand(action="stop").to_bytes()
    for bed in ("a.b", "..", "x" * 70, "a b"):
        eng.on_command(f"kinestream/s/bed/{bed}/command", stop, now_ns=1)
        eng.on_calibration(f"kinestream/s/bed/{bed}/calibration", b'{"method":"static"}')
    eng.on_command("kinestream/s/bed", stop, now_ns=1)  # too short to hold a bed
    eng.on_command(keys.session_command("s", "b1"), b'{"action":"start"', now_ns=1)
    eng.on_command(keys.session_command("s", "b1"), b'{"action":"explode"}', now_ns=1)
    eng.on_calibration(keys.bed_calibration("s", "b1"), b"\xff\xfe")
    eng.on_calibration(keys.bed_calibration("s", "b1"), stop)  # a command, not a calibration
    assert eng.beds == {}
    out = eng.tick(now_ns=2)
    (h,) = [from_bytes(KinematicsHealth, p) for k, p in out if "health" in k]
    assert h.rejected == {"key": 9, "command": 2, "calibration": 2}
    assert h.decode_errors == 13 and h.beds == 0


def test_bed_table_is_bounded_and_the_longest_idle_bed_goes_first() -> None:
    """Made-up bed ids fill the table at most to max_beds; a real bed fed all along keeps its
    place and its angles come out exactly as without the flood."""
    from schemas.batches import SEGMENT
    from schemas.messages import KinematicsHealth, from_bytes
    from services.kinematics.engine import Engine
    from services.kinematics.settings import KinematicsSettings
    from tests.bundles_support import bundle

    beds = _arm_beds(1, 4.0)
    good = _split(beds, list(range(0, 480, 4)))
    settings = KinematicsSettings(site="s", functional=False, max_beds=8)
    clean = _run_engine(good, settings=settings)
    x = beds["bed-0"][0][1][:2]
    mixed = []
    for k, p in enumerate(good):
        forged = [(SEGMENT, f"forged-{k}-{i}", "right_forearm", x) for i in range(5)]
        mixed += [bundle(forged), p]
    eng = Engine(settings)
    got = _run_engine(mixed, eng=eng)
    assert got[("bed-0", "right_elbow")].tobytes() == clean[("bed-0", "right_elbow")].tobytes()
    assert len(eng.beds) <= 8 and len(eng._open) <= 8 and len(eng._dirty) <= 8
    (h,) = [from_bytes(KinematicsHealth, p) for k, p in eng.tick(now_ns=10**12) if "health" in k]
    assert h.beds == len(eng.beds) and h.beds_evicted == 5 * len(good) + 1 - 8
    # The evicted beds' counters stay in the totals: every forged sample and the real ones.
    n = len(beds["bed-0"][0][1])
    assert h.segments_in == 5 * len(good) * 2 + 2 * n and h.angles_out == n


def test_idle_sessions_are_timed_by_the_monotonic_clock(monkeypatch) -> None:
    """The loop times idleness with its monotonic clock (injected here): the wall clock
    stepping an hour ahead (NTP) ends no session; 10 s of monotonic silence does."""
    import queue
    import time

    from schemas import keys
    from schemas.messages import Analytics, KinematicsHealth, from_bytes
    from services.kinematics.engine import Engine
    from services.kinematics.loop import Loop
    from services.kinematics.settings import KinematicsSettings

    beds = _arm_beds(1, 3.0)
    mono = [5 * 10**9]
    wall = [1_700_000_000 * 10**9]
    monkeypatch.setattr(time, "time_ns", lambda: wall[0])
    settings = KinematicsSettings(site="s", analytics_period_s=600, idle_summary_s=10)
    eng = Engine(settings, wall_ns=lambda: wall[0])
    out: list = []
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    loop = Loop(eng, inbox, out.extend, mono_ns=lambda: mono[0])
    for p in _split(beds, list(range(0, 360, 12))):
        inbox.put(("segment", keys.data("s", "segment", "0"), p))
        loop.step(timeout_s=0)
        mono[0] += 10**8
    summaries = lambda: [k for k, _ in out if k == keys.bed_analytics("s", "bed-0")]  # noqa: E731
    joints = [p for k, p in out if k == keys.data("s", "joint", "0")]
    assert joints and len(summaries()) == 1  # the first live analytics
    for _ in range(20):  # the wall clock jumps an hour ahead, then on; 2 s monotonic pass
        wall[0] += 3600 * 10**9
        mono[0] += 10**8
        loop.step(timeout_s=0)
    assert len(summaries()) == 1 and "bed-0" in eng._open
    mono[0] += 9 * 10**9  # now idle for more than 10 s of the monotonic clock
    loop.step(timeout_s=0)
    assert len(summaries()) == 2 and "bed-0" not in eng._open
    last = [from_bytes(Analytics, p) for k, p in out if k == keys.bed_analytics("s", "bed-0")]
    assert last[-1].t_ns == int(beds["bed-0"][1][1]["t_ns"][-1])  # data time, as before
    health = [from_bytes(KinematicsHealth, p) for k, p in out if "/health/" in k]
    assert health[-1].t_ns == wall[0]  # the report's stamp alone is wall-clock time


def test_a_failing_handler_is_counted_and_the_loop_goes_on(monkeypatch) -> None:
    """Whatever a handler raises on some payload, the loop counts it (`rejected["error"]`)
    and the data before and after comes out as in a clean run."""
    import queue

    from schemas import keys
    from schemas.messages import KinematicsHealth, from_bytes
    from services.kinematics.engine import Engine
    from services.kinematics.loop import Loop
    from services.kinematics.settings import KinematicsSettings

    beds = _arm_beds(1, 2.0)
    good = _split(beds, list(range(0, 240, 6)))
    clean = _run_engine(good)
    settings = KinematicsSettings(site="s", functional=False)
    eng = Engine(settings)
    real = eng._streams

    def fragile(payload: bytes) -> list:
        if payload == b"boom":
            raise RuntimeError("a bug some payload finds")
        return real(payload)

    monkeypatch.setattr(eng, "_streams", fragile)
    out: list = []
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    now = [0]
    loop = Loop(eng, inbox, out.extend, mono_ns=lambda: now[0])
    for p in good:
        for payload in (b"boom", p):
            inbox.put(("segment", keys.data("s", "segment", "0"), payload))
        inbox.put(("command", keys.session_command("s", "bed-0"), b"{"))
        for _ in range(3):
            loop.step(timeout_s=0)
        now[0] += 10**6
    out += eng._summary("bed-0", now_ns=now[0])
    from schemas import bundles

    joint = np.concatenate(
        [s.samples for k, p in out if "/data/joint/" in k for s in bundles.decode_streams(p)]
    )
    assert joint.tobytes() == clean[("bed-0", "right_elbow")].tobytes()
    (h,) = [from_bytes(KinematicsHealth, p) for k, p in eng.tick(now_ns=10**12) if "health" in k]
    assert h.rejected == {"error": len(good), "command": len(good)}
