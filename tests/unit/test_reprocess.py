"""`kinestream reprocess`: the offline path equals plain offlineVQF, fills and splits holes as
documented, never touches the original, and writes a recording the readers take as any other;
the calibration quality figure tells a held pose from a swaying one."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import vqf

from recording.format import META_ASSIGNMENT, META_REPROCESSED, META_SESSION, reprocessed_path
from recording.reader import open_recording
from schemas import keys
from schemas.batches import FLAG_RESYNC, IMU, JOINT, ORIENTATION, SEGMENT, encode
from schemas.config import Bed, SensorAssignment
from services.fusion.offline import OfflineParams, offline_orientations
from services.kinematics.quality import joint_quality, sensor_evidence
from services.recorder.writer import SessionWriter
from services.supervisor.reprocess import reprocess_file

BROAD = Path(__file__).resolve().parents[3] / "shared" / "data" / "broad"
TRIAL = BROAD / "18_undisturbed_fast_translation_with_breaks_B.mat"
SITE, BED, UNIT = "clinic-r", "bed-1", "unit-a"
T_HOST0 = 1_765_520_000_000_000_000


def broad_trial() -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    if not TRIAL.exists():
        pytest.skip(f"BROAD trial missing: {TRIAL}")
    d = scipy.io.loadmat(TRIAL)
    gyr, acc, mag = (
        np.ascontiguousarray(d[k], dtype=np.float64) for k in ("imu_gyr", "imu_acc", "imu_mag")
    )
    return gyr, acc, mag, float(np.squeeze(d["sampling_rate"]))


def records(gyr, acc, mag, fs: float, *, unit_t0_us: int = 7_000_000) -> np.ndarray:
    n = len(gyr)
    x = IMU.empty(n)
    x["t_us"] = unit_t0_us + np.rint(np.arange(n) * 1e6 / fs).astype(np.int64)
    x["t_host_ns"] = T_HOST0 + (x["t_us"] - unit_t0_us) * 1000 + 2_000_000
    x["seq"] = np.arange(n)
    x["acc"], x["gyr"], x["mag"] = acc, gyr, mag
    return x


def bed_of(segments, mounts=None) -> Bed:
    """The bed: UNIT's sensor i on segments[i], mounted at mounts[i] (mount_deg; default 0)."""
    mounts = mounts if mounts is not None else [(0.0, 0.0, 0.0)] * len(segments)
    return Bed(
        id=BED,
        patient="p-1",
        sensors=[
            SensorAssignment(unit=UNIT, sensor=i, segment=s, mount_deg=tuple(m))
            for i, (s, m) in enumerate(zip(segments, mounts, strict=True))
        ],
    )


def write_source(
    path: Path, streams: dict[int, np.ndarray], segments: list[str], mounts=None
) -> Path:
    """A recording as the recorder lays it out: raw IMU batches, session and assignment
    metadata (through the recorder's writer); `mounts` the sensors' mount_deg."""
    bed = bed_of(segments, mounts)
    w = SessionWriter(path, chunk_size=64 * 1024)
    w.metadata(
        META_SESSION,
        {"site": SITE, "bed": BED, "patient": "p-1", "session_id": path.stem, "start_ns": "0"},
    )
    w.metadata(
        META_ASSIGNMENT,
        {
            "bed": bed.model_dump_json(),
            "sensors": json.dumps([s.model_dump() for s in bed.sensors]),
        },
    )
    for i, x in streams.items():
        topic = keys.unit_imu(SITE, UNIT, i)
        cid = w.batch_channel(topic, IMU)
        for k in range(0, len(x), 57):
            part = x[k : k + 57]
            t = int(part["t_host_ns"][0])
            w.write(topic, cid, log_time=t, publish_time=t, data=encode(IMU, part))
    w.close()
    return path


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_reprocess_equals_offline_vqf_on_a_broad_trial_bit_for_bit(tmp_path):
    """The whole path (MCAP in, reader, epochs, clock, offline filter, writer, MCAP out) gives
    exactly `offlineVQF(gyr, acc, mag, 1/fs)`: the same float64 arrays reach the same C++ code
    with the same Ts (the period snaps to the unit's nominal rate, here BROAD's)."""
    gyr, acc, mag, fs = broad_trial()
    src = write_source(tmp_path / "s1.mcap", {0: records(gyr, acc, mag, fs)}, ["right_forearm"])
    before = sha(src)
    dst, _ = reprocess_file(src, params=OfflineParams(nominal_rates_hz=(fs,)))
    assert dst == reprocessed_path(src) == tmp_path / "s1.reprocessed.mcap"
    assert sha(src) == before  # the original is never written
    ref = vqf.offlineVQF(gyr, acc, mag, 1.0 / fs)
    rec = open_recording(dst)
    assert not rec.torn
    (o,) = rec.batch_arrays(ORIENTATION).values()
    assert len(o) == len(gyr)
    assert np.array_equal(o["quat"], ref["quat9D"])
    assert np.array_equal(o["bias"], ref["bias"])
    assert int(o["flags"][0]) & FLAG_RESYNC and not (o["flags"][1:] & FLAG_RESYNC).any()
    # The raw data is copied unchanged, so the new file can itself be reprocessed.
    (raw,) = rec.batch_arrays(IMU).values()
    assert raw.tobytes() == records(gyr, acc, mag, fs).tobytes()
    meta = rec.metadata[META_REPROCESSED]
    assert meta["source_sha256"] == before and meta["source"] == "s1.mcap"
    assert json.loads(meta["method"])["orientation"] == "vqf.offlineVQF 9D"
    assert len(rec.batch_arrays(SEGMENT)[keys.bed_segment(SITE, BED, "right_forearm")]) == len(o)
    with pytest.raises(Exception, match="exists"):
        reprocess_file(src, params=OfflineParams(nominal_rates_hz=(fs,)))


def test_lost_samples_are_interpolated_and_a_long_hole_starts_a_new_run():
    """Live fusion's hole rules, offline: 4 lost samples are filled linearly (the filter steps
    by its period, the filled steps are not output); a 1 s hole splits the stream into two
    offlineVQF runs, the second flagged FLAG_RESYNC."""
    gyr, acc, mag, fs = broad_trial()
    n = 6000
    x = records(gyr[:n], acc[:n], mag[:n], fs)
    lost = np.arange(2000, 2004)
    hole = np.arange(4000, 4000 + int(fs))  # 1 s
    keep = np.setdiff1d(np.arange(n), np.concatenate([lost, hole]))
    period = 1.0 / fs
    o = offline_orientations(x[keep], period=period)
    assert len(o) == len(keep)
    # Run 1: rows 0..3999 with the lost ones interpolated from their neighbours.
    filled = [np.ascontiguousarray(a[:4000].copy()) for a in (gyr, acc, mag)]
    for a in filled:
        for k in range(3):
            a[lost, k] = np.interp(lost, [1999, 2004], a[[1999, 2004], k])
    r1 = vqf.offlineVQF(*filled, period)
    first = np.flatnonzero(keep < 4000)
    assert np.allclose(o.quat[first], r1["quat9D"][keep[first]], rtol=0, atol=1e-12)
    # Run 2: plain offlineVQF on the samples after the hole.
    after = np.flatnonzero(keep >= 4000)
    r2 = vqf.offlineVQF(*(np.ascontiguousarray(a[keep[after]]) for a in (gyr, acc, mag)), period)
    assert np.array_equal(o.quat[after], r2["quat9D"])
    assert o.flags[after[0]] & FLAG_RESYNC and o.flags[0] & FLAG_RESYNC
    assert not (np.delete(o.flags, [0, after[0]]) & FLAG_RESYNC).any()


def _pose(n: int, rng, *, sway_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """A sensor held (near) still: orientations wobbling by `sway_deg` and its accelerometer."""
    from scipy.spatial.transform import Rotation

    base = Rotation.from_euler("XYZ", [80.0, 5.0, 10.0], degrees=True)
    wob = Rotation.from_rotvec(np.deg2rad(sway_deg) * rng.standard_normal((n, 3)) / np.sqrt(3))
    r = wob * base
    acc = r.inv().apply([0.0, 0.0, 9.81]) + 0.02 * rng.standard_normal((n, 3))
    return r.as_quat()[:, [3, 0, 1, 2]], acc


def test_quality_figure_tells_a_held_pose_from_a_swaying_one():
    rng = np.random.default_rng(3)
    zeros = np.zeros((120, 3))

    def evidence(segment: str, sway_deg: float):
        quat, acc = _pose(120, rng, sway_deg=sway_deg)
        return sensor_evidence(segment, quat=quat, acc=acc, gyr=zeros, bias=zeros)

    held = [evidence(s, 0.05) for s in ("right_upper_arm", "right_forearm")]
    sway = [evidence(s, 2.0) for s in ("right_upper_arm", "right_forearm")]
    lim = {"gyr_limit_rad_s": 0.1, "acc_std_limit": 0.15, "spread_limit_deg": 3.0}
    good = joint_quality("right_elbow", *held, functional=None, **lim)
    bad = joint_quality("right_elbow", *sway, functional=None, **lim)
    # The gravity residual: the orientations agree with the accelerometer (it was made from
    # them), so only noise remains; the stillness is the wobble's rms in quadrature.
    assert held[0].gravity_residual_deg < 0.05 and sway[0].gravity_residual_deg < 0.3
    assert good.stillness_deg < 0.15
    assert 2.5 < bad.stillness_deg < 4.0 and bad.grade == "poor"
    # Static only: the long axes are not checked, so never better than "fair".
    assert good.grade == "fair" and good.functional == "none" and good.functional_deg is None
    assert "not checked" in good.sentence()


def test_reprocessed_recording_reads_like_any_other(tmp_path):
    """A simulated right arm (raw IMU of both sensors) through reprocess: joint angles, the
    calibrations, analytics and a summary come back through `recording.reader`, and the
    report carries the calibration quality."""
    from services.report.app import load_report_data
    from services.simulator.core import simulate_session

    s = simulate_session(arm="right", rate_hz=60.0, seed=1, misalign_deg=3.0)
    streams = {i: x for (_, i), x in sim_raw(s).items()}
    src = write_source(tmp_path / "sim.mcap", streams, list(s.segments), s.mount_nominal_deg)
    dst, _ = reprocess_file(src)
    rec = open_recording(dst)
    t_ns, cols = rec.joint_angles()
    assert set(cols) >= {"right_elbow_flexion_deg", "right_forearm_pronation_deg"}
    assert len(t_ns) == len(rec.batch_arrays(JOINT)[keys.bed_joint(SITE, BED, "right_elbow")])
    cals = rec.calibrations()
    assert [c.method for c in cals] == ["static", "functional"] and all(c.ok for c in cals)
    assert all(c.trigger == "replay" and c.t_ns == int(t_ns[0]) for c in cals)
    # The static calibration used the whole initial pose (5 s, from 1 s after the start).
    assert 3.5 < (cals[0].window_end_ns - cals[0].window_start_ns) * 1e-9 <= 4.0
    summary = rec.summary()
    assert summary is not None and summary.calibration == cals[-1]
    counts = {}
    for m in summary.analytics[0].motions:
        counts.update(m.counts)
    assert counts == {"flexion_90": 5, "flexion_max": 5, "pronation": 5}
    q = json.loads(rec.metadata[META_REPROCESSED]["calibration_quality"])["right_elbow"]
    assert q["functional"] == "applied" and q["grade"] == "good" and q["uncertainty_deg"] < 1.0
    # The viewer channels are drawn again from the new segments and angles, at 30 Hz.
    n_view = sum(1 for r in rec.records(topic=lambda t: t == "/viewer/joint/right_elbow"))
    span_s = (t_ns[-1] - t_ns[0]) * 1e-9
    assert 29.0 * span_s < n_view <= 30.0 * span_s + 2  # one per 1/30 s bucket
    data = load_report_data(dst)
    assert data.calibration is not None and data.calibration.method == "functional"
    assert any(n.startswith("Calibration quality, right_elbow: good") for n in data.notes)
    assert any(n.startswith("Reprocessed offline from sim.mcap") for n in data.notes)


def sim_records(s, kind) -> np.ndarray:
    """Empty `kind` records stamped at the simulated session's samples (arrival 2 ms later)."""
    x = kind.empty(s.n)
    x["t_us"] = s.t_us
    x["t_host_ns"] = T_HOST0 + (s.t_s * 1e9).astype(np.int64) + 2_000_000
    x["seq"] = np.arange(s.n)
    return x


def sim_raw(s) -> dict[tuple[str, int], np.ndarray]:
    """The simulator's raw samples of both sensors as recorded IMU records (2 ms delay)."""
    out = {}
    for i in range(2):
        x = sim_records(s, IMU)
        x["acc"], x["gyr"], x["mag"] = s.acc[i], s.gyr[i], s.mag[i]
        out[(UNIT, i)] = x
    return out


def test_functional_calibration_message_reproduces_the_reprocessed_angles_left_arm():
    """The recorded functional Calibration's mounts (R_AS' = K⁻¹ R_AS, K mirrored back for the
    left side) applied to the recorded orientations give the recorded angles, and they are close
    to the truth."""
    from schemas.quat import qconj, qmul
    from services.kinematics.angles import joint_angles
    from services.kinematics.offline import align_segments
    from services.simulator.core import simulate_session
    from services.supervisor.reprocess import reprocess_bed

    s = simulate_session(arm="left", rate_hz=60.0, seed=1, misalign_deg=6.0)
    rp = reprocess_bed(sim_raw(s), bed_of(s.segments, s.mount_nominal_deg), site=SITE)
    (f,) = rp.functional
    assert f.ok and f.method == "functional" and len(f.sensors) == 2
    q = {}
    for c in f.sensors:
        o = rp.orientations[(c.unit, c.sensor)]
        q[c.segment] = (o["t_ns"], qmul(o["quat"], qconj(np.asarray(c.sensor_to_segment))))
    t, qp, qd = align_segments(*q[s.segments[0]], *q[s.segments[1]])
    j = rp.joints["left_elbow"]
    assert np.array_equal(t, j.t_ns)
    a = joint_angles("elbow", "left", qp, qd)
    assert np.degrees(np.max(np.abs(a[:, :2] - j.angles[:, :2]))) < 1e-9
    # Against the truth (unit clock -> true time): well inside the live figures.
    us = np.interp(j.t_ns, rp.orientations[(UNIT, 1)]["t_ns"], s.t_us.astype(np.float64))
    tt = s.unit_time_to_true(np.rint(us).astype(np.int64))
    for k, col in enumerate(("left_elbow_flexion_deg", "left_forearm_pronation_deg")):
        err = np.degrees(j.angles[:, k]) - np.interp(tt, s.t_s, s.angles[col])
        assert np.sqrt(np.mean(err**2)) < 0.4, col


def test_the_original_is_never_the_output(tmp_path):
    from services.supervisor.reprocess import ReprocessError

    gyr, acc, mag, fs = broad_trial()
    x = records(gyr[:3000], acc[:3000], mag[:3000], fs)
    src = write_source(tmp_path / "s2.mcap", {0: x}, ["right_forearm"])
    before = sha(src)
    with pytest.raises(ReprocessError, match="replace the original"):
        reprocess_file(src, src)
    with pytest.raises(ReprocessError, match="cannot read recording"):
        reprocess_file(tmp_path / "missing.mcap")
    (tmp_path / "s2.reprocessed.mcap").write_bytes(b"x")
    with pytest.raises(ReprocessError, match="exists"):
        reprocess_file(src)
    dst, _ = reprocess_file(src, force=True, params=OfflineParams(nominal_rates_hz=(fs,)))
    assert open_recording(dst).metadata[META_REPROCESSED]["source_sha256"] == before == sha(src)
    assert not list(tmp_path.glob(".*.tmp"))  # the temporary file went


def test_a_torn_original_is_reprocessed_up_to_its_last_whole_chunk(tmp_path):
    gyr, acc, mag, fs = broad_trial()
    n = 20_000
    src = write_source(tmp_path / "w.mcap", {0: records(gyr[:n], acc[:n], mag[:n], fs)}, ["head"])
    data = src.read_bytes()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: len(data) // 2])  # a crash mid-session
    dst, rp = reprocess_file(torn, params=OfflineParams(nominal_rates_hz=(fs,)))
    assert any("torn" in note for note in rp.notes)
    rec = open_recording(dst)
    assert not rec.torn
    (o,) = rec.batch_arrays(ORIENTATION).values()
    (raw,) = rec.batch_arrays(IMU).values()
    assert 0.3 * n < len(o) == len(raw) < 0.6 * n  # what the torn file still holds
    ref = vqf.offlineVQF(gyr[: len(o)].copy(), acc[: len(o)].copy(), mag[: len(o)].copy(), 1 / fs)
    assert np.array_equal(o["quat"], ref["quat9D"])
    assert json.loads(rec.metadata[META_REPROCESSED]["notes"]) == rp.notes


def test_device_orientation_sessions_are_recalibrated_over_the_whole_session(tmp_path):
    """Kind Q (the unit's on-board orientation, here the simulator's true sensor orientation):
    nothing to filter again, but the calibration over the whole session still applies; the
    orientation batches are the device's own, flagged FLAG_DEVICE."""
    from schemas.batches import DEVICE_QUAT, FLAG_DEVICE
    from services.simulator.core import simulate_session

    s = simulate_session(arm="right", rate_hz=60.0, seed=4, misalign_deg=6.0)
    path = tmp_path / "q.mcap"
    bed = bed_of(s.segments, s.mount_nominal_deg)
    w = SessionWriter(path)
    w.metadata(META_SESSION, {"site": SITE, "bed": BED, "session_id": "q"})
    w.metadata(META_ASSIGNMENT, {"bed": bed.model_dump_json()})
    for i in range(2):
        x = sim_records(s, DEVICE_QUAT)
        x["quat"] = s.sensor_quat[i]
        topic = keys.unit_device_quat(SITE, UNIT, i)
        cid = w.batch_channel(topic, DEVICE_QUAT)
        for k in range(0, s.n, 60):
            t = int(x["t_host_ns"][k])
            w.write(topic, cid, log_time=t, publish_time=t, data=encode(DEVICE_QUAT, x[k : k + 60]))
    w.close()
    dst, rp = reprocess_file(path)
    rec = open_recording(dst)
    o = rec.batch_arrays(ORIENTATION)[keys.unit_orientation(SITE, UNIT, 1)]
    assert np.all(o["flags"] & FLAG_DEVICE) and np.allclose(o["quat"], s.sensor_quat[1])
    assert [c.method for c in rec.calibrations()] == ["static", "functional"]
    j = rp.joints["right_elbow"]
    tt = s.unit_time_to_true(np.rint(np.interp(j.t_ns, o["t_ns"], o["t_us"])).astype(np.int64))
    for k, col in enumerate(("right_elbow_flexion_deg", "right_forearm_pronation_deg")):
        err = np.degrees(j.angles[:, k]) - np.interp(tt, s.t_s, s.angles[col])
        assert np.sqrt(np.mean(err**2)) < 0.01, col  # exact orientations, 6° mounting error
