"""A real `kinestream kinematics` process: segment batches in over Zenoh, joint angles out."""

from __future__ import annotations

import threading
import time
from collections import defaultdict

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas import keys
from schemas.batches import FLAG_CALIBRATED, JOINT, SEGMENT, concat
from schemas.errors import MessageDecodeError
from schemas.messages import (
    Analytics,
    Calibration,
    KinematicsHealth,
    SessionCommand,
    from_bytes,
)
from schemas.quat import to_rotation
from services.kinematics.angles import joint_angles
from services.simulator.core import simulate_session
from tests.bundles_support import bundle, per_stream
from tests.calibration_support import identity_static, long_axis_residual
from tests.conftest import kinestream, routed, service_env, stop, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

SITE = "ktest"
BED = "bed-1"
T0_NS = 1_700_000_000_000_000_000
BATCH = 6


class Collector:
    """Everything the kinematics process publishes for the site."""

    def __init__(self, session) -> None:
        self.lock = threading.Lock()
        self.joints: dict[str, list[np.ndarray]] = defaultdict(list)  # per-stream topic
        self.joint_keys: set[str] = set()  # the data keys the joint bundles came on
        self.analytics: list[Analytics] = []
        self.calibrations: list[Calibration] = []
        self.health: list[KinematicsHealth] = []
        self.joint_messages = 0
        self.subs = [
            session.declare_subscriber(keys.data_any(SITE, "joint"), self._joint),
            session.declare_subscriber(keys.bed_leaf_any(SITE, "analytics"), self._analytics),
            session.declare_subscriber(keys.bed_leaf_any(SITE, "calibration"), self._calibration),
            session.declare_subscriber(keys.health(SITE, "kinematics", "0"), self._health),
        ]

    def _joint(self, s) -> None:
        """One joint bundle per pass: each stream under its per-stream topic."""
        streams = per_stream(str(s.key_expr), s.payload.to_bytes())
        with self.lock:
            self.joint_keys.add(str(s.key_expr))
            self.joint_messages += 1
            for topic, x in streams:
                self.joints[topic].append(x.copy())

    def _analytics(self, s) -> None:
        with self.lock:
            self.analytics.append(from_bytes(Analytics, s.payload.to_bytes()))

    def _calibration(self, s) -> None:
        try:  # the hostile-input test puts garbage on these keys too
            cal = from_bytes(Calibration, s.payload.to_bytes())
        except MessageDecodeError:
            return
        with self.lock:
            self.calibrations.append(cal)

    def _health(self, s) -> None:
        with self.lock:
            self.health.append(from_bytes(KinematicsHealth, s.payload.to_bytes()))

    def joint(self, jid: str) -> np.ndarray:
        with self.lock:
            parts = list(self.joints.get(keys.bed_joint(SITE, BED, jid), []))
        return concat(JOINT, parts)


@pytest.fixture
def service(anchor, zsession):
    def start(*flags: str):
        col = Collector(zsession)
        proc = kinestream(["kinematics", "--site", SITE, *flags], env=service_env(anchor))
        procs.append(proc)
        assert wait_for(lambda: bool(col.health), timeout=30), stop(proc)
        # The routes towards the service's subscriptions, so that what the test puts reaches it.
        assert routed(
            zsession,
            keys.data(SITE, "segment", "0"),
            keys.bed_calibration(SITE, BED),
            keys.session_command(SITE, BED),
        ), stop(proc)
        return proc, col

    procs: list = []
    yield start
    for p in procs:
        out = stop(p)
        assert "Traceback" not in out, out


def segment_batches(t_ns: np.ndarray, q: np.ndarray, flags: int = 0) -> list[np.ndarray]:
    x = SEGMENT.empty(len(t_ns))
    x["t_ns"], x["quat"], x["flags"] = t_ns, q, flags
    return [x[k : k + BATCH] for k in range(0, len(x), BATCH)]


def publish(
    zsession, s, quats: dict[str, np.ndarray], *, flags: int = 0, skip=None, t0_ns: int = T0_NS
) -> None:
    """Both segments' batches of a pass in one bundle, as fusion sends them;
    `skip(segment, batch)` leaves a stream out."""
    t_ns = t0_ns + (s.t_s * 1e9).astype(np.int64)
    pub = zsession.declare_publisher(keys.data(SITE, "segment", "0"))
    feeds = {seg: segment_batches(t_ns, q, flags) for seg, q in quats.items()}
    for k in range(len(feeds[s.segments[0]])):
        streams = [
            (SEGMENT, BED, seg, feeds[seg][k])
            for seg in s.segments
            if skip is None or not skip(seg, feeds[seg][k])
        ]
        if streams:
            pub.put(bundle(streams))
        if k % 50 == 0:
            time.sleep(0.005)  # a gentle pace: 50 batches per 5 ms


def test_joint_angles_stale_segment_and_summary(service, zsession) -> None:
    _, col = service("--no-functional", "--max-wait-ms", "5000", "--analytics-period-s", "600")
    s = simulate_session(arm="right", seed=2, misalign_deg=0.0)
    up = s.segments[0]
    gap = (T0_NS + 20_000_000_000, T0_NS + 20_500_000_000)  # the upper arm falls silent

    def skip(seg: str, b: np.ndarray) -> bool:
        return seg == up and bool(np.any((b["t_ns"] > gap[0]) & (b["t_ns"] < gap[1])))

    publish(zsession, s, s.segment_quat, skip=skip)
    t_ns = T0_NS + (s.t_s * 1e9).astype(np.int64)
    # Which forearm samples can be emitted: the upper arm's published samples bracket them
    # at most 100 ms apart (or one is within 10 ms).
    up_t = np.concatenate([b["t_ns"] for b in segment_batches(t_ns, s.segment_quat[up])
                           if not skip(up, b)])  # fmt: skip
    i = np.searchsorted(up_t, t_ns)
    lo, hi = up_t[np.clip(i - 1, 0, len(up_t) - 1)], up_t[np.clip(i, 0, len(up_t) - 1)]
    ok = ((i > 0) & (i < len(up_t)) & (hi - lo <= 100_000_000)) | (t_ns == hi) | (t_ns == lo)
    n_stale = int((~ok).sum())
    assert 25 < n_stale < 45  # ~0.5 s at 60 Hz (whole batches skipped), minus the ends
    # The last distal sample waits for a proximal one after it: stop flushes it.
    assert wait_for(lambda: len(col.joint("right_elbow")) >= ok.sum() - 1, timeout=20)
    zsession.put(keys.session_command(SITE, BED), SessionCommand(action="stop").to_bytes())
    assert wait_for(lambda: len(col.joint("right_elbow")) == ok.sum(), timeout=10)
    j = col.joint("right_elbow")
    np.testing.assert_array_equal(j["t_ns"], t_ns[ok])  # nothing for the stale stretch
    assert col.joint_keys == {keys.data(SITE, "joint", "0")} and j.dtype == JOINT.dtype
    deg = np.rad2deg(j["angles"])
    np.testing.assert_allclose(
        deg[:, 0], s.angles[f"{up.split('_')[0]}_elbow_flexion_deg"][ok], atol=1e-6
    )
    np.testing.assert_allclose(deg[:, 1], s.angles["right_forearm_pronation_deg"][ok], atol=1e-6)
    assert np.all(np.isnan(deg[:, 2]))
    # The summary after stop: the protocol's repetitions, exactly.
    assert wait_for(lambda: any(a.joint == "right_elbow" for a in col.analytics), timeout=10)
    a = next(a for a in col.analytics if a.joint == "right_elbow")
    counts = {k: v for m in a.motions for k, v in m.counts.items()}
    assert counts == {"flexion_90": 5, "flexion_max": 5, "pronation": 5}
    assert a.motions[0].max_deg == pytest.approx(
        s.angles["right_elbow_flexion_deg"].max(), abs=1e-6
    )
    # Health counts what came in, went out and was skipped.
    assert wait_for(lambda: col.health[-1].angles_out == ok.sum(), timeout=5)
    h = col.health[-1]
    assert h.stale_skipped == n_stale and h.decode_errors == 0
    n_up = sum(len(b) for b in segment_batches(t_ns, s.segment_quat[up]) if not skip(up, b))
    assert h.segments_in == s.n + n_up


def test_functional_calibration_is_published(service, zsession) -> None:
    _, col = service("--max-wait-ms", "5000", "--analytics-period-s", "600")
    s = simulate_session(arm="left", seed=4, misalign_deg=0.0)
    # Both segment frames off by 4° about the vertical: what fusion's static calibration
    # leaves from a forearm mount error about the long axis.
    quats = long_axis_residual(s.segment_quat, deg=4.0)
    static = identity_static(site=SITE, bed=BED, t_ns=T0_NS, segments=s.segments)
    zsession.put(keys.bed_calibration(SITE, BED), static.to_bytes())
    # Applied before the data comes: the calibration alone makes the bed (health's `beds`).
    assert wait_for(lambda: bool(col.health) and col.health[-1].beds == 1, timeout=10)
    publish(zsession, s, quats, flags=FLAG_CALIBRATED)
    got = lambda: [c for c in col.calibrations if c.method == "functional"]  # noqa: E731
    assert wait_for(lambda: bool(got()), timeout=20)
    cal = got()[0]
    assert cal.ok and cal.bed == BED and cal.trigger == "auto"
    assert {x.segment for x in cal.sensors} == set(s.segments)
    for x in cal.sensors:
        assert x.correction_deg == pytest.approx(4.0, abs=0.3)
        # sensor_to_segment = K⁻¹ R_AS with R_AS = identity here and K = err⁻¹ (the joint frame
        # in the erroneous one): the new mount takes the error up, R_EA = R_ES R_AS⁻¹ is right.
        q_as = to_rotation(np.array(x.sensor_to_segment))
        err = Rotation.from_euler("y", 4.0, degrees=True)
        assert np.rad2deg((q_as.inv() * err).magnitude()) < 0.3
    # Once applied, the left pronation reads the truth again (within the estimate's accuracy):
    # the same session once more, later on the timeline.
    j0 = len(col.joint("left_elbow"))
    t1 = T0_NS + int(s.t_s[-1] * 1e9) + 1_000_000_000
    assert cal.t_ns < t1
    publish(zsession, s, quats, flags=FLAG_CALIBRATED, t0_ns=t1)
    zsession.put(keys.session_command(SITE, BED), SessionCommand(action="stop").to_bytes())
    assert wait_for(lambda: len(col.joint("left_elbow")) >= j0 + s.n, timeout=20)
    j = col.joint("left_elbow")
    j = j[j["t_ns"] >= t1]
    truth = np.interp((j["t_ns"] - t1) * 1e-9, s.t_s, s.angles["left_forearm_pronation_deg"])
    rms = np.sqrt(np.mean((np.rad2deg(j["angles"][:, 1]) - truth) ** 2))
    # Without the correction (the static frames as published) the same data reads:
    static = np.rad2deg(joint_angles("elbow", "left", *(quats[seg] for seg in s.segments)))
    static_rms = np.sqrt(np.mean((static[:, 1] - s.angles["left_forearm_pronation_deg"]) ** 2))
    assert rms < 0.2 and static_rms > 1.0


def test_any_payload_on_any_key_leaves_the_good_data_exact(service, zsession) -> None:
    """Random bytes, truncated bundles, other kinds, unknown segments on the segment data key;
    JSON garbage and bed ids outside the key grammar on the calibration and command keys, all
    interleaved with a session's good bundles: the process lives on, counts each refusal by
    reason, and the joint angles equal a clean run's (the same bundles through the engine in
    this process) bit for bit."""
    from schemas.batches import IMU
    from services.kinematics.engine import Engine
    from services.kinematics.settings import KinematicsSettings

    proc, col = service("--no-functional", "--max-wait-ms", "5000", "--analytics-period-s", "600")
    s = simulate_session(arm="right", seed=5, misalign_deg=0.0, duration_s=20.0)
    t_ns = T0_NS + (s.t_s * 1e9).astype(np.int64)
    feeds = {seg: segment_batches(t_ns, s.segment_quat[seg]) for seg in s.segments}
    good = [
        bundle([(SEGMENT, BED, seg, feeds[seg][k]) for seg in s.segments])
        for k in range(len(feeds[s.segments[0]]))
    ]
    rng = np.random.default_rng(11)
    x = feeds[s.segments[0]][0]
    seg_junk = [
        rng.bytes(64),
        b"",
        good[0][:-3],
        good[0] + b"!",
        bundle([(IMU, BED, "right_forearm", IMU.empty(2))]),
        bundle([(SEGMENT, BED, "tail", x)]),
        b"KS\x01\x10\xff\xff\xff\x7f",
    ]
    ctl_junk = [b"{", b"\xff\x00", b"[]", b'{"action":"start"', b'{"method":"static","ok":1}']
    forged = ["a.b", "x" * 70, "..x", "b%20"]  # Zenoh carries them, the key grammar does not
    seg_pub = zsession.declare_publisher(keys.data(SITE, "segment", "0"))
    for k, payload in enumerate(good):
        seg_pub.put(seg_junk[k % len(seg_junk)])
        j = ctl_junk[k % len(ctl_junk)]
        zsession.put(keys.bed_calibration(SITE, BED), j)
        zsession.put(keys.session_command(SITE, BED), j)
        bad = forged[k % len(forged)]
        zsession.put(
            f"kinestream/{SITE}/bed/{bad}/command", SessionCommand(action="start").to_bytes()
        )
        zsession.put(f"kinestream/{SITE}/bed/{bad}/calibration", b'{"method":"static"}')
        seg_pub.put(payload)
        if k % 20 == 0:
            time.sleep(0.005)
    assert wait_for(lambda: len(col.joint("right_elbow")) >= s.n, timeout=20)
    zsession.put(keys.session_command(SITE, BED), SessionCommand(action="stop").to_bytes())
    # The clean run: the same good bundles alone through the engine.
    eng = Engine(KinematicsSettings(site=SITE, functional=False, max_wait_ms=5000))
    parts = []
    for payload in good:
        eng.on_segments(payload, now_ns=0)
        parts += [st for _, p in eng.process(now_ns=0) for st in per_stream(
            keys.data(SITE, "joint", "0"), p)]  # fmt: skip
    clean = np.concatenate([x for _, x in parts])
    assert len(clean) == s.n
    assert col.joint("right_elbow").tobytes() == clean.tobytes()

    n = len(good)

    def counted() -> bool:
        h = col.health[-1] if col.health else None
        return h is not None and h.angles_out == s.n and sum(h.rejected.values()) >= 5 * n

    assert wait_for(counted, timeout=10), (n, col.health[-1])
    r = col.health[-1].rejected
    times = [len(range(i, n, len(seg_junk))) for i in range(len(seg_junk))]  # each junk's puts
    assert r["bundle"] == sum(times) - times[4] - times[5]
    assert r["kind"] == times[4] and r["segment"] == times[5]
    assert r["key"] == 2 * n  # every forged bed id, command and calibration
    assert r["calibration"] == n and r["command"] == n  # each junk message, counted once
    assert "error" not in r  # nothing reached a handler it could break
    assert proc.poll() is None


def test_a_big_clinic_in_rounds_of_several_passes_loses_and_changes_nothing(
    anchor, zsession
) -> None:
    """60 beds (120 streams a round, above `gather_above_streams`): the process computes
    rounds of several fusion passes (`round_period_ms` 200 here, passes 20 ms apart), and
    every joint angle comes out, bit for bit those of the same bundles through the engine one
    at a time."""
    from benchmarks.kinematics import mix_messages
    from services.kinematics.engine import Engine
    from services.kinematics.settings import KinematicsSettings

    msgs, raw = mix_messages(60, 20.0, 2.0)
    segs = [item[2] for _, item in msgs if item[0] == "segment"]
    expected = raw // 2  # one elbow sample per frame
    col = Collector(zsession)
    env = service_env(anchor, KINESTREAM_KINEMATICS_ROUND_PERIOD_MS="200")
    proc = kinestream(["kinematics", "--site", SITE, "--no-functional"], env=env)
    try:
        assert wait_for(lambda: bool(col.health), timeout=30)
        assert routed(zsession, keys.data(SITE, "segment", "0"))
        pub = zsession.declare_publisher(keys.data(SITE, "segment", "0"))
        for payload in segs:
            pub.put(payload)
            time.sleep(0.02)  # fusion's pace
        assert wait_for(lambda: col.health[-1].angles_out == expected, timeout=30)
        received = lambda: sum(len(x) for v in col.joints.values() for x in v)  # noqa: E731
        assert wait_for(lambda: received() == expected, timeout=10)
    finally:
        out = stop(proc)
    assert "Traceback" not in out, out
    # Rounds of several passes (a round per bundle would be one message per bundle).
    assert col.joint_messages <= len(segs) // 3
    eng = Engine(KinematicsSettings(site=SITE, functional=False))
    clean: dict[str, list[np.ndarray]] = defaultdict(list)
    for payload in segs:
        eng.on_segments(payload, now_ns=0)
        for key, p in eng.process(now_ns=0):
            for topic, x in per_stream(key, p):
                clean[topic].append(x)
    assert sorted(clean) == sorted(col.joints) and len(clean) == 60
    for topic, parts in clean.items():
        assert concat(JOINT, col.joints[topic]).tobytes() == concat(JOINT, parts).tobytes()
