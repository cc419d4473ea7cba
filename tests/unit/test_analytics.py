"""Exercise analytics: repetitions (5 + 5 + 5 on the simulator's protocol), ROM, peak velocity."""

from __future__ import annotations

import numpy as np
import pytest

from services.kinematics.analytics import DEFAULT_DETECTOR, Detector, JointAnalytics, MotionTracker
from services.simulator.core import simulate_session


def feed(ja: JointAnalytics, t_ns: np.ndarray, deg: np.ndarray, chunk: int) -> None:
    rad = np.deg2rad(deg)
    for i in range(0, len(t_ns), chunk):
        ja.push(t_ns[i : i + chunk], rad[i : i + chunk])


@pytest.mark.parametrize(
    ("arm", "rate", "seed", "chunk"),
    [
        ("right", 30.0, 0, 1),
        ("left", 60.0, 1, 7),
        ("right", 120.0, 2, 50),
        ("left", 60.0, 5, 1000),
    ],
)
def test_protocol_counts_exactly_5_5_5(arm: str, rate: float, seed: int, chunk: int) -> None:
    s = simulate_session(arm=arm, rate_hz=rate, seed=seed)
    t = (s.t_s * 1e9).astype(np.int64)
    flex, pron = s.angles[f"{arm}_elbow_flexion_deg"], s.angles[f"{arm}_forearm_pronation_deg"]
    # Some measurement noise on top of the truth (as the fused angles have).
    rng = np.random.default_rng(seed)
    deg = np.column_stack([flex, pron, np.full(len(t), np.nan)])
    deg[:, :2] += rng.normal(scale=0.5, size=(len(t), 2))
    ja = JointAnalytics(side=arm, joint="elbow")
    feed(ja, t, deg, chunk)
    snap = ja.snapshot(site="clinic", bed="bed-1")
    fl, pr = snap.motions
    assert fl.column == f"{arm}_elbow_flexion_deg" and pr.column == f"{arm}_forearm_pronation_deg"
    assert fl.counts == {"flexion_90": 5, "flexion_max": 5}
    assert pr.counts == {"pronation": 5}
    # Each detected repetition overlaps the simulator's own repetition of the same exercise.
    truth = {
        ex: [(a, b) for e, a, b in s.reps if e == ex]
        for ex in ("flexion_90", "flexion_max", "pronation")
    }
    for reps in (fl.repetitions, pr.repetitions):
        for r in reps:
            t0, t1 = r.t_start_ns * 1e-9, r.t_end_ns * 1e-9
            assert any(a - 0.3 < t0 < b and a < t1 < b + 0.3 for a, b in truth[r.exercise]), r
    # ROM per repetition against the truth peaks (noise 0.5°).
    for r, (_, a, b) in zip(
        fl.repetitions, [x for x in s.reps if x[0] != "pronation"], strict=True
    ):
        m = (s.t_s >= a) & (s.t_s <= b)
        assert r.max_deg == pytest.approx(flex[m].max(), abs=2.0)
        assert r.min_deg == pytest.approx(0.0, abs=2.5)
    for r, (_, a, b) in zip(
        pr.repetitions, [x for x in s.reps if x[0] == "pronation"], strict=True
    ):
        m = (s.t_s >= a) & (s.t_s <= b)
        assert r.max_deg == pytest.approx(pron[m].max(), abs=2.0)
        assert r.min_deg == pytest.approx(pron[m].min(), abs=2.0)
    # Peak velocity against the truth's (finite differences of the noiseless angles).
    w_true = np.abs(np.gradient(flex, s.t_s)).max()
    assert fl.peak_velocity_deg_s == pytest.approx(w_true, rel=0.15)


def test_peak_velocity_and_range_of_a_sinusoid() -> None:
    rate, amp, f = 100.0, 40.0, 0.5
    t_s = np.arange(0, 10, 1 / rate)
    a = 50.0 + amp * np.sin(2 * np.pi * f * t_s)
    tr = MotionTracker(column="c", name="flexion", detector=DEFAULT_DETECTOR, velocity_span_s=0.02)
    tr.push((t_s * 1e9).astype(np.int64), a)
    snap = tr.snapshot()
    assert snap.min_deg == pytest.approx(10.0, abs=0.01)
    assert snap.max_deg == pytest.approx(90.0, abs=0.01)
    assert snap.peak_velocity_deg_s == pytest.approx(amp * 2 * np.pi * f, rel=0.01)


def test_hysteresis_ignores_noise_around_one_threshold() -> None:
    # Hovering around the upper threshold (45°) never returns to rest: one repetition, not ten.
    t_s = np.arange(0, 8, 0.01)
    a = np.where(t_s < 1, 0.0, 45.0 + 3.0 * np.sin(2 * np.pi * 3 * t_s))
    a = np.where(t_s > 7, 0.0, a)
    tr = MotionTracker(
        column="c", name="flexion", detector=Detector("excursion", low_deg=20, high_deg=45)
    )
    tr.push((t_s * 1e9).astype(np.int64), a)
    assert len(tr.repetitions) == 1


def test_a_held_posture_is_not_a_repetition() -> None:
    t_s = np.arange(0, 30, 0.02)
    a = np.interp(t_s, [0, 2, 3, 25, 26, 30], [0, 0, 90, 90, 0, 0])
    tr = MotionTracker(column="c", name="flexion", detector=Detector(max_rep_s=10.0))
    tr.push((t_s * 1e9).astype(np.int64), a)
    assert tr.counts == {} and tr.max_deg == pytest.approx(90.0)


@pytest.mark.parametrize("first", [+1, -1])
def test_cycle_counts_either_order(first: int) -> None:
    t_s = np.arange(0, 16, 0.01)
    # Three cycles neutral -> ±70 -> ∓70 -> neutral (passing neutral in between), then rest.
    a = np.where(t_s < 12, first * 70.0 * np.sin(2 * np.pi * t_s / 4.0), 0.0)
    tr = MotionTracker(column="c", name="pronation", detector=Detector("cycle", 10.0, 30.0))
    tr.push((t_s * 1e9).astype(np.int64), a)
    assert tr.counts == {"pronation": 3}
    assert all(r.min_deg == pytest.approx(-70, abs=0.1) for r in tr.repetitions)
    assert all(r.max_deg == pytest.approx(70, abs=0.1) for r in tr.repetitions)


def test_half_cycles_are_not_counted() -> None:
    t_s = np.arange(0, 10, 0.01)
    a = 60.0 * np.clip(np.sin(2 * np.pi * t_s / 2.0), 0, None)  # pronation only, never supination
    tr = MotionTracker(column="c", name="pronation", detector=Detector("cycle", 10.0, 30.0))
    tr.push((t_s * 1e9).astype(np.int64), a)
    assert tr.counts == {}


def test_nan_samples_are_ignored() -> None:
    ja = JointAnalytics(side="right", joint="knee")
    t = np.arange(10, dtype=np.int64) * 10**7
    a = np.full((10, 3), np.nan)
    ja.push(t, a)
    snap = ja.snapshot(site="s", bed="b")
    assert snap.joint == "right_knee" and [m.counts for m in snap.motions] == [{}, {}]
    assert snap.motions[0].min_deg == 0.0 and snap.motions[0].peak_velocity_deg_s == 0.0


def test_engine_publishes_the_summary_on_stop_and_when_idle() -> None:
    from schemas import keys
    from schemas.batches import SEGMENT
    from schemas.messages import Analytics, SessionCommand, from_bytes
    from services.kinematics.engine import Engine
    from services.kinematics.settings import KinematicsSettings
    from tests.bundles_support import bundle

    s = simulate_session(arm="right", seed=1, noise=0.0)
    t_ns = (s.t_s * 1e9).astype(np.int64)
    eng = Engine(KinematicsSettings(site="s", analytics_period_s=600, idle_summary_s=5))

    def send(now: int) -> None:
        t = t_ns + now  # the session timeline moves on with the wall clock here
        for k in range(0, s.n, 60):
            streams = []
            for seg in s.segments:
                x = SEGMENT.empty(len(t[k : k + 60]))
                x["t_ns"], x["quat"] = t[k : k + 60], s.segment_quat[seg][k : k + 60]
                streams.append((SEGMENT, "b", seg, x))
            eng.on_segments(bundle(streams), now_ns=now)  # one fusion pass: every segment

    def analytics(out) -> list[Analytics]:
        return [from_bytes(Analytics, p) for k, p in out if k == keys.bed_analytics("s", "b")]

    send(now=0)
    # The first live analytics (period 600 s: the only one for a while), then none.
    assert len(analytics(eng.tick(now_ns=1) + eng.derive_all())) == 1
    assert analytics(eng.tick(now_ns=2) + eng.derive_all()) == []
    stop = SessionCommand(action="stop").to_bytes()
    out = eng.on_command(keys.session_command("s", "b"), stop, now_ns=3)
    (a,) = analytics(out)
    assert a.joint == "right_elbow"
    assert [m.counts for m in a.motions] == [{"flexion_90": 5, "flexion_max": 5}, {"pronation": 5}]
    # A second session, not stopped: the summary comes once the bed has been idle 5 s.
    send(now=10**11)
    assert analytics(eng.tick(now_ns=10**11 + 10**9) + eng.derive_all()) == []
    (b,) = analytics(eng.tick(now_ns=10**11 + 6 * 10**9) + eng.derive_all())
    assert [m.counts for m in b.motions] == [m.counts for m in a.motions]  # started afresh
    assert analytics(eng.tick(now_ns=10**11 + 9 * 10**9) + eng.derive_all()) == []  # once


def _session_deg(seed: int, *, nan_at: tuple[int, int] | None = None):
    """A simulated elbow session (flexion, pronation, an unused third column) in degrees with
    measurement noise; `nan_at` (first, last) sample rows where the pronation is missing."""
    s = simulate_session(arm="right", rate_hz=120.0, seed=seed)
    t = (s.t_s * 1e9).astype(np.int64)
    rng = np.random.default_rng(seed)
    deg = np.column_stack([s.angles["right_elbow_flexion_deg"],
                           s.angles["right_forearm_pronation_deg"], np.zeros(len(t))])  # fmt: skip
    deg[:, :2] += rng.normal(scale=0.5, size=(len(t), 2))
    if nan_at is not None:
        deg[nan_at[0] : nan_at[1], 1] = np.nan
    return t, deg


@pytest.mark.parametrize("nan_at", [None, (1310, 1325), (3119, 3120), (3000, 3001), (0, 600)])
def test_joint_analytics_equal_each_motion_tracked_alone(nan_at) -> None:
    # The joint's trackers share the velocity's time base while every angle is finite, and go
    # back to their own after a column drops samples (then share again): the analytics are
    # those of one MotionTracker per column fed on its own, value for value.
    t, deg = _session_deg(3, nan_at=nan_at)
    ja = JointAnalytics(side="right", joint="elbow")
    alone = [
        MotionTracker(column=tr.column, name=tr.exercise, detector=tr.detector)
        for tr in ja.trackers
    ]
    rad = np.deg2rad(deg)
    shared_seen = []
    for i in range(0, len(t), 120):  # a digest per second, as the live analytics take them
        ja.push(t[i : i + 120], rad[i : i + 120])
        ja.digest()
        shared_seen.append(ja._shared)
        for k, tr in enumerate(alone):
            tr.push(t[i : i + 120], np.rad2deg(rad[i : i + 120, k]))
    got = ja.snapshot(site="s", bed="b").motions
    assert got == [tr.snapshot() for tr in alone]
    assert got[0].counts == {"flexion_90": 5, "flexion_max": 5}
    assert got[1].counts == {"pronation": 5}
    # Shared again at the end; a digest ending with the pronation's last samples missing
    # left the trackers on their own histories (NaN inside a digest: shared again at once).
    assert shared_seen[-1]
    assert all(shared_seen) == (nan_at is None or nan_at == (3000, 3001))


@pytest.mark.parametrize("chunk", [3, 120, 1000])
def test_payload_is_the_snapshots_bytes_throughout_a_session(chunk: int) -> None:
    # The cumulative Analytics payload, built from each repetition's kept JSON, is the
    # message's own serialisation byte for byte at every period (with a quality figure too).
    from schemas.messages import Analytics, CalibrationQuality, from_bytes

    q = CalibrationQuality(joint="right_elbow", grade="fair", uncertainty_deg=1.25,
                           stillness_deg=0.1, stillness_margin=3.0, gravity_deg=0.5,
                           notes=['a "quoted" note: "repetitions":[]'])  # fmt: skip
    t, deg = _session_deg(4, nan_at=(2000, 2100))
    ja = JointAnalytics(side="right", joint="elbow")
    rad = np.deg2rad(deg)
    n_reps = []
    for i in range(0, len(t), chunk):
        ja.push(t[i : i + chunk], rad[i : i + chunk])
        if i % 360 < chunk:
            quality = q if i % 720 < chunk else None
            p = ja.payload(site="s", bed="b-1", calibration_quality=quality)
            snap = ja.snapshot(site="s", bed="b-1", calibration_quality=quality)
            assert p == snap.to_bytes()
            assert from_bytes(Analytics, p) == snap
            n_reps.append(sum(len(m.repetitions) for m in snap.motions))
    assert n_reps[-1] == 15 and len(set(n_reps)) > 5  # repetitions came in between them
    for t_ns in (5, 6):  # nothing new: the motions' kept JSON, another message time
        assert ja.payload(site="s", bed="b-1", t_ns=t_ns, calibration_quality=q) == (
            ja.snapshot(site="s", bed="b-1", t_ns=t_ns, calibration_quality=q).to_bytes()
        )


def test_zone_table_equals_the_threshold_masks() -> None:
    # The zones from one searchsorted are those of the masks, at the thresholds exactly too.
    from services.kinematics.analytics import DETECTORS

    rng = np.random.default_rng(0)
    for det in [*DETECTORS.values(), DEFAULT_DETECTOR, Detector("cycle", 0.0, 5.0)]:
        tr = MotionTracker(column="c", name="m", detector=det)
        edges = [det.low_deg, det.high_deg]
        exact = np.array([s * np.nextafter(e, d) for e in edges for s in (1, -1)
                          for d in (-np.inf, 0, np.inf)] + [0.0, -0.0])  # fmt: skip
        a = np.concatenate([exact, rng.uniform(-200, 200, 1000)])
        assert np.array_equal(tr._zones(a), tr._zones_masks(a)), det
        assert tr._zones(a).dtype == np.int8
