"""The fusion engine on simulated sessions: auto-calibration, segments, commands, assignment,
load sharing, session time across units, device data and settings."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.settings import load_settings, worker_of
from schemas.batches import DEVICE_QUAT, FLAG_CALIBRATED, FLAG_DEVICE, IMU
from schemas.config import parse_clinic_config
from schemas.errors import ConfigError
from schemas.messages import CalibrateRequest
from schemas.quat import to_rotation
from services.fusion.assignment import Assignment
from services.fusion.engine import (
    CalibrationOut,
    EventOut,
    FusionEngine,
    OrientationOut,
    SegmentOut,
    expand,
)
from services.fusion.settings import FusionSettings
from services.simulator.core import SimSession, simulate_session
from tests.bundles_support import bundle, one
from tests.fusion_support import HOST0, bed


def engine(*beds: dict, auto: bool = True, **settings) -> FusionEngine:
    cfg = parse_clinic_config({"site": "t", "auto_calibrate": auto, "beds": list(beds)})
    return FusionEngine(cfg, FusionSettings(site="t", **settings))


class Feeder:
    """Plays a SimSession into an engine in batches, like ingest would, and keeps the output."""

    def __init__(self, eng: FusionEngine, sim: SimSession, unit: str, *, delay_ns: int = 2_000_000):
        self.eng, self.sim, self.unit = eng, sim, unit
        self.host = HOST0 + (sim.t_s * 1e9).astype(np.int64) + delay_ns
        self.k = 0
        self.out: list = []

    def until(self, t_s: float, *, batch: int = 3, kind: str = "R", sensors=(0, 1)) -> None:
        sim = self.sim
        while self.k < sim.n and sim.t_s[self.k] < t_s:
            sl = slice(self.k, min(self.k + batch, sim.n))
            for s in sensors:
                if kind == "R":
                    x = IMU.empty(sl.stop - sl.start)
                    x["acc"], x["gyr"], x["mag"] = sim.acc[s, sl], sim.gyr[s, sl], sim.mag[s, sl]
                else:
                    x = DEVICE_QUAT.empty(sl.stop - sl.start)
                    x["quat"] = sim.sensor_quat[s, sl]
                x["t_us"], x["t_host_ns"] = sim.t_us[sl], self.host[sl]
                x["seq"] = np.arange(sl.start, sl.stop)
                self.eng.handle_bundle(one(IMU if kind == "R" else DEVICE_QUAT, self.unit, s, x),
                                       now_ns=int(self.host[sl.stop - 1]))  # fmt: skip
            self.k = sl.stop
            self.eng.tick(int(self.host[sl.stop - 1]) + 1_000_000)
            self.out += expand(self.eng.drain_batches())

    def now(self) -> int:
        return int(self.host[min(self.k, self.sim.n - 1)])

    def of(self, cls):
        return [o for o in self.out if isinstance(o, cls)]

    def segments(self, name: str) -> np.ndarray:
        return np.concatenate([o.data for o in self.of(SegmentOut) if o.segment == name])


@pytest.fixture(scope="module")
def sim() -> SimSession:
    return simulate_session(seed=21, duration_s=24.0)


def test_auto_calibration_in_the_static_pose_then_calibrated_segments(sim) -> None:
    eng = engine(bed(1, "u0"))
    f = Feeder(eng, sim, "u0")
    f.until(24.0)
    cals = f.of(CalibrationOut)
    assert len(cals) == 1 and cals[0].msg.ok and cals[0].msg.trigger == "auto"
    msg = cals[0].msg
    # Within the 5 s static pose: after the 1 s settling, the first 2 s of stillness.
    assert 3.0e9 <= msg.window_end_ns - HOST0 <= 4.0e9
    assert msg.window_end_ns - msg.window_start_ns == 2_000_000_000
    assert msg.reference == "right_forearm" and len(msg.sensors) == 2
    events = [o.msg for o in f.of(EventOut)]
    assert [e.kind for e in events] == ["calibrated"]
    # Segments: nominal mount (no flag) before, calibrated after; for every output sample.
    up, fo = f.segments("right_upper_arm"), f.segments("right_forearm")
    assert len(up) == len(fo) and len(up) > sim.n - 10
    cal = (up["flags"] & FLAG_CALIBRATED) > 0
    assert not cal[up["t_ns"] < msg.window_end_ns - 200_000_000].any() and cal[-100:].all()
    # The elbow (forearm relative to upper arm) against the truth after calibration, over the
    # exercises: what kinematics will read. Segment batches follow the orientation batches
    # sample for sample, so the unit times index the truth exactly.
    o0 = np.concatenate([x.data for x in f.of(OrientationOut) if x.sensor == 0])
    assert np.array_equal(o0["t_ns"], up["t_ns"])
    idx = np.searchsorted(sim.t_us, o0["t_us"])
    rel = to_rotation(up["quat"]).inv() * to_rotation(fo["quat"])
    truth = to_rotation(sim.segment_quat["right_upper_arm"][idx]).inv() * to_rotation(
        sim.segment_quat["right_forearm"][idx]
    )
    err = np.degrees((rel.inv() * truth).magnitude())
    moving = cal & (sim.phase[idx] != "static")
    assert moving.sum() > 500
    # Static calibration cannot see the reference's misalignment about its long axis (heading
    # in the pose); during 90° flexions it tilts the flexion axis: ~1.4 x that error (<= 3°).
    assert np.mean(err[moving]) < 2.5 and np.percentile(err[moving], 95) < 4.0
    # With the nominal mounts (3° misalignment each) it would be worse.
    assert np.mean(err[~cal]) > np.mean(err[cal])


def test_calibrate_command_recent_still_window_moving_and_missing(sim) -> None:
    eng = engine(bed(1, "u0"), auto=False)
    f = Feeder(eng, sim, "u0")
    f.until(4.5)
    assert not f.of(CalibrationOut)  # auto is off
    eng.request_calibration("bed-1", CalibrateRequest(duration_s=2), now_ns=f.now(), token="A")
    ok = [o for o in expand(eng.drain_batches()) if isinstance(o, CalibrationOut)]
    assert ok and ok[0].token == "A" and ok[0].msg.ok and ok[0].msg.trigger == "command"
    # During the flexions: captures the next second, then refuses with the reason.
    f.until(8.0)
    eng.request_calibration("bed-1", CalibrateRequest(duration_s=1), now_ns=f.now(), token="B")
    f.until(9.5)
    refused = [o for o in f.of(CalibrationOut) if o.token == "B"]
    assert len(refused) == 1 and not refused[0].msg.ok
    assert refused[0].msg.reason.startswith("moved:")
    assert "calibration_refused" in [o.msg.kind for o in f.of(EventOut)]
    # The upper arm stops sending: the capture ends at its deadline, naming the sensor.
    f.until(10.0, sensors=(1,))
    eng.request_calibration("bed-1", CalibrateRequest(duration_s=1), now_ns=f.now(), token="C")
    f.until(12.5, sensors=(1,))
    missing = [o for o in f.of(CalibrationOut) if o.token == "C"]
    assert missing and "sensor missing" in missing[0].msg.reason
    assert "right_upper_arm" in missing[0].msg.reason
    # An unknown bed is answered at once.
    eng.request_calibration("bed-9", CalibrateRequest(), now_ns=f.now(), token="D")
    assert "unknown bed" in expand(eng.drain_batches())[-1].msg.reason


def test_unassigned_units_are_counted_and_dropped(sim) -> None:
    eng = engine(bed(1, "u0"))
    f = Feeder(eng, sim, "stranger")
    f.until(2.0)
    assert not f.of(OrientationOut) and not f.of(SegmentOut)
    h = eng.health(f.now())
    assert h.unassigned == 2 * f.k and h.samples_in == 0 and h.sensors == 0
    assert h.unassigned_units == ["stranger"]


def test_every_worker_hears_every_unit_and_only_worker_0_counts_unclaimed_ones(sim) -> None:
    """Two workers of two fed the same ingest bundles (every unit's streams in each): each keeps
    its own beds' sensors and skips the other's without counting them; worker 0 alone counts
    what no bed claims (a stray unit, and a claimed unit's unclaimed sensor 2), worker 1 none."""
    beds = [bed(i, f"u{i}") for i in range(1, 5)]
    mine = {w: {f"bed-{i}" for i in range(1, 5) if worker_of(f"bed-{i}", 2) == w} for w in (0, 1)}
    assert mine[0] and mine[1]  # both workers have beds
    engines = [engine(*beds, workers=2, worker=w) for w in (0, 1)]
    host = HOST0 + (sim.t_s * 1e9).astype(np.int64) + 2_000_000
    sent: dict = {}
    outs: list[list] = [[], []]
    for k in range(0, 600, 4):
        sl = slice(k, k + 4)
        x = IMU.empty(4)
        x["t_us"], x["t_host_ns"], x["seq"] = sim.t_us[sl], host[sl], np.arange(k, k + 4)
        streams = []
        for unit, sensor in [(f"u{i}", s) for i in range(1, 5) for s in (0, 1)] + [
            ("u1", 2),
            ("stray", 0),
        ]:
            y = x.copy()
            s = sensor % 2
            y["acc"], y["gyr"], y["mag"] = sim.acc[s, sl], sim.gyr[s, sl], sim.mag[s, sl]
            streams.append((IMU, unit, sensor, y))
            sent[(unit, sensor)] = sent.get((unit, sensor), 0) + 4
        payload = bundle(streams)
        for w, eng in enumerate(engines):
            eng.handle_bundle(payload, now_ns=int(host[k + 3]))
            eng.tick(int(host[k + 3]) + 1_000_000)
            outs[w] += expand(eng.drain_batches())
    for w, eng in enumerate(engines):  # later: what the reorder buffers still hold goes out
        eng.tick(int(host[600]) + 3_000_000_000)
        outs[w] += expand(eng.drain_batches())
    per_bed = {f"bed-{i}": sent[(f"u{i}", 0)] + sent[(f"u{i}", 1)] for i in range(1, 5)}
    h0, h1 = (eng.health(int(host[600])) for eng in engines)
    assert h0.unassigned == sent[("stray", 0)] + sent[("u1", 2)] == 2 * 600
    assert h0.unassigned_units == ["stray", "u1"]
    assert h1.unassigned == 0 and h1.unassigned_units == []
    for w, h in enumerate((h0, h1)):
        assert h.samples_in == sum(per_bed[b] for b in mine[w]), w
        assert h.sensors == 2 * len(mine[w]) and h.decode_errors == 0
        segs = [o for o in outs[w] if isinstance(o, SegmentOut)]
        assert {o.bed for o in segs} == mine[w]
        assert {o.unit for o in outs[w] if isinstance(o, OrientationOut)} == {
            f"u{b[-1]}" for b in mine[w]
        }
        # Everything that came in for its beds came out, sample for sample.
        for b in mine[w]:
            assert sum(len(o.data) for o in segs if o.bed == b) == per_bed[b], (w, b)


def test_assignment_change_at_run_time(sim) -> None:
    eng = engine(bed(1, "u0"))
    f = Feeder(eng, sim, "u0")
    f.until(6.0)
    assert f.of(CalibrationOut)
    new = parse_clinic_config({"site": "t", "beds": [bed(1, "u7"), bed(2, "u0", "left")]})
    changed = eng.set_config(new, now_ns=f.now())
    assert changed == {"bed-1", "bed-2"}
    kinds = [
        (e.msg.bed, e.msg.kind)
        for e in [o for o in expand(eng.drain_batches()) if isinstance(o, EventOut)]
    ]
    assert kinds == [("bed-1", "assignment"), ("bed-2", "assignment")]
    f.out.clear()
    f.until(6.5)
    segs = f.of(SegmentOut)
    assert {o.bed for o in segs} == {"bed-2"} and {o.segment for o in segs} == {
        "left_upper_arm",
        "left_forearm",
    }
    # A new bed setup starts uncalibrated (nominal mounts) until it is calibrated again.
    assert not any((o.data["flags"] & FLAG_CALIBRATED).any() for o in segs)
    with pytest.raises(ValueError, match="site"):
        eng.set_config(parse_clinic_config({"site": "other"}), now_ns=f.now())


def test_workers_share_beds_by_a_stable_hash() -> None:
    cfg = parse_clinic_config({"site": "t", "beds": [bed(i, f"u{i}") for i in range(12)]})
    shares = [Assignment(cfg, workers=3, worker=w) for w in range(3)]
    owners = [[w for w, a in enumerate(shares) if f"bed-{i}" in a.beds] for i in range(12)]
    assert all(len(o) == 1 for o in owners)
    assert [o[0] for o in owners] == [worker_of(f"bed-{i}", 3) for i in range(12)]
    assert len({o[0] for o in owners}) == 3  # every worker got some
    for w, a in enumerate(shares):
        assert a.units() == {f"u{i}" for i in range(12) if owners[i][0] == w}
    # CRC-32 (not Python's salted hash): the same share in every process and every run.
    assert worker_of("bed-1", 3) == 386067752 % 3 == 2


def test_two_units_share_one_session_timeline() -> None:
    a = simulate_session(seed=31, duration_s=8.0, clock_offset_us=10**9, clock_drift_ppm=90.0)
    b = simulate_session(
        seed=32, duration_s=8.0, clock_offset_us=3 * 10**9, clock_drift_ppm=-95.0, arm="left"
    )
    eng = engine(bed(1, "ua"), bed(2, "ub", "left"))
    fa, fb = Feeder(eng, a, "ua", delay_ns=3_000_000), Feeder(eng, b, "ub", delay_ns=1_000_000)
    for t in np.arange(0.5, 8.0, 0.5):
        fa.until(t)
        fb.out = fa.out  # one outbox, split below
        fb.until(t)
    for sim, unit, delay_ms in ((a, "ua", 3.0), (b, "ub", 1.0)):
        o = np.concatenate(
            [x.data for x in fa.of(OrientationOut) if x.unit == unit and x.sensor == 0]
        )
        true_ns = HOST0 + sim.unit_time_to_true(o["t_us"]) * 1e9
        err_ms = (o["t_ns"] - true_ns) / 1e6
        # Session time = sample time + that link's minimum delay, despite ±90 ppm drifts and
        # clocks an hour apart: samples of the two units line up to the delay difference.
        assert np.all(np.abs(err_ms - delay_ms) < 0.3), (unit, np.abs(err_ms - delay_ms).max())
        assert np.all(np.diff(o["t_ns"]) > 0)


def test_device_quaternions_pass_through(sim) -> None:
    eng = engine(bed(1, "u0"))
    f = Feeder(eng, sim, "u0")
    f.until(6.0, kind="Q")
    o = np.concatenate([x.data for x in f.of(OrientationOut) if x.sensor == 1])
    assert np.all(o["flags"] & FLAG_DEVICE)
    idx = np.searchsorted(sim.t_us, o["t_us"])
    err = np.degrees(
        (to_rotation(o["quat"]).inv() * to_rotation(sim.sensor_quat[1, idx])).magnitude()
    )
    assert err.max() < 1e-6
    assert f.of(CalibrationOut) and f.of(CalibrationOut)[0].msg.ok  # calibrates from them too


def test_settings_env_prefix_and_worker_range(monkeypatch) -> None:
    monkeypatch.setenv("KINESTREAM_FUSION_RESYNC_GAP_S", "0.8")
    monkeypatch.setenv("KINESTREAM_FUSION_WORKERS", "2")
    s = load_settings(FusionSettings, mode="6d")
    assert s.resync_gap_s == 0.8 and s.workers == 2 and s.mode == "6d"
    with pytest.raises(ConfigError, match="worker"):
        load_settings(FusionSettings, worker=2)


def test_unit_reboot_mid_session_keeps_session_times_right(sim) -> None:
    from schemas.batches import FLAG_RESYNC

    eng = engine(bed(1, "u0"))
    f = Feeder(eng, sim, "u0")
    f.until(6.0)
    # The unit reboots: from 6 s on its clock restarts near zero (and seq too).
    k0 = f.k
    rebooted = simulate_session(seed=21, duration_s=24.0)
    rebooted.t_us[:] = rebooted.t_us - rebooted.t_us[k0] + 250_000
    assert rebooted.t_us[k0] < sim.t_us[0]
    f.sim = rebooted
    f.until(10.0)
    assert [e.msg.kind for e in f.of(EventOut)].count("reset") == 2  # both sensors
    for s in (0, 1):
        o = np.concatenate([x.data for x in f.of(OrientationOut) if x.sensor == s])
        old = np.isin(o["t_us"], sim.t_us[:k0])
        new = np.isin(o["t_us"], rebooted.t_us[k0 : f.k])
        assert np.all(old | new) and old.sum() > 300 and new.sum() > 200
        i_old = np.searchsorted(sim.t_us, o["t_us"][old])
        i_new = k0 + np.searchsorted(rebooted.t_us[k0 : f.k], o["t_us"][new])
        t_true = np.empty(len(o))
        t_true[old], t_true[new] = sim.t_s[i_old], sim.t_s[i_new]
        # Every sample, before and after the reboot, sits at its true time (+ the 2 ms delay).
        err_ms = (o["t_ns"] - HOST0 - t_true * 1e9) / 1e6
        assert np.all(np.abs(err_ms - 2.0) < 1.0), (s, np.abs(err_ms - 2.0).max())
        assert o["flags"][np.argmax(new)] & FLAG_RESYNC


def test_a_flood_of_calibrate_requests_is_refused_past_a_few(sim) -> None:
    from services.fusion.engine import MAX_PENDING_CALIBRATIONS

    eng = engine(bed(1, "u0"), auto=False)
    f = Feeder(eng, sim, "u0")
    f.until(6.0)  # moving: each request captures the next second
    for k in range(50):
        eng.request_calibration("bed-1", CalibrateRequest(duration_s=1), now_ns=f.now(), token=k)
    at_once = [o for o in expand(eng.drain_batches()) if isinstance(o, CalibrationOut)]
    assert len(at_once) == 50 - MAX_PENDING_CALIBRATIONS
    assert all(not o.msg.ok and "running already" in o.msg.reason for o in at_once)
    assert len(eng.beds["bed-1"].pending) == MAX_PENDING_CALIBRATIONS
    f.until(9.0)  # the captured ones are answered with their own result
    later = {o.token for o in f.of(CalibrationOut)}
    assert later == set(range(MAX_PENDING_CALIBRATIONS)) and not eng.beds["bed-1"].pending


def test_a_moving_patients_auto_windows_are_refused_without_being_built(sim, monkeypatch) -> None:
    """Auto-calibration looks at a candidate window every 250 ms while a bed is uncalibrated: a
    sensor that turned within it is refused ("moved", kept to itself) from the passes' cached
    gyro maxima, before the window is built; the outputs are the same bit for bit."""
    from services.fusion import beds as beds_mod

    def run(precheck: bool) -> tuple[list, int, list]:
        if not precheck:
            monkeypatch.setattr(beds_mod.Ring, "moved", lambda self, *a: False)
        evaluated = []
        real = beds_mod.Beds._evaluate

        def counting(self, *a, **k):
            evaluated.append(a[1:3])
            return real(self, *a, **k)

        monkeypatch.setattr(beds_mod.Beds, "_evaluate", counting)
        eng = engine(bed(1, "u0"))
        f = Feeder(eng, sim, "u0")
        f.k = int(np.searchsorted(sim.t_s, 6.0))  # the exercises, after the still pose
        f.until(24.0)
        monkeypatch.undo()
        return f.out, len(evaluated), [o.msg for o in f.of(CalibrationOut)]

    out, n_eval, cals = run(precheck=True)
    out_ref, n_ref, cals_ref = run(precheck=False)
    assert cals == cals_ref == []  # never still: no calibration either way, nothing said
    seg = [o.data.tobytes() for o in out if isinstance(o, SegmentOut)]
    assert seg == [o.data.tobytes() for o in out_ref if isinstance(o, SegmentOut)] and seg
    assert n_ref > 50 and n_eval < n_ref / 4
