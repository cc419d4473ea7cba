"""The joint-constraint heading in reprocessing (`reprocess_bed(heading=...)`) on a simulated
Table 4 session with the simulator's magnetic disturbance and ±6° mounting error: elbow
pronation against the simulator's truth improves over the filter's own heading, with and
without the magnetometer (figures: benchmarks/reprocess.py --heading, docs/benchmarks.md)."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from benchmarks.accuracy import LATENCY_NS, T0_NS, imu_batches, truth_at
from schemas.config import Bed, SensorAssignment
from services.fusion.offline import OfflineParams
from services.simulator.core import simulate_session
from services.supervisor.reprocess import ReprocessError, reprocess_bed

UNIT = "imocap-sim00"


@cache
def _session(seed: int):
    s = simulate_session(arm="right", rate_hz=60.0, seed=seed, misalign_deg=6.0,
                         mag_disturbance=True)  # fmt: skip
    rng = np.random.default_rng(seed)
    raw = {(UNIT, i): np.concatenate(imu_batches(s, i, batch=6, rng=rng)) for i in range(2)}
    bed = Bed(id="bed-1", patient="p-001", sensors=[
        SensorAssignment(unit=UNIT, sensor=i, segment=s.segments[i],
                         mount_deg=tuple(s.mount_nominal_deg[i]))
        for i in range(2)
    ])  # fmt: skip
    return s, raw, bed


def _rmse(seed: int, heading: str, *, mode9d: bool = True):
    """(flexion, pronation) RMSE, deg, after the calibration pose; and the result."""
    s, raw, bed = _session(seed)
    rp = reprocess_bed(raw, bed, site="t", heading=heading, params=OfflineParams(mode9d=mode9d))
    j = rp.joints["right_elbow"]
    o = rp.orientations[(UNIT, 1)]
    us = np.interp(j.t_ns, o["t_ns"], o["t_us"].astype(np.float64))
    t_true = s.unit_time_to_true(np.rint(us).astype(np.int64))
    m = t_true > 7.5  # after the 5 s pose and the static calibration
    e = np.rad2deg(j.angles[m, :2]) - truth_at(s, t_true[m])
    return tuple(float(x) for x in np.sqrt(np.mean(e**2, axis=0))), rp


def test_joint_heading_improves_pronation_on_a_disturbed_session() -> None:
    (f_mag, p_mag), rp_mag = _rmse(0, "magnetometer")
    (f_joint, p_joint), rp_joint = _rmse(0, "joint")
    assert rp_mag.headings == {}
    assert set(rp_joint.headings) == {"right_elbow"}
    d = np.rad2deg(rp_joint.headings["right_elbow"].delta_rad)
    assert 0.3 < np.abs(d).max() < 3.0  # a real correction (0.9°), nowhere near a flip
    assert p_mag == pytest.approx(0.22, abs=0.03)
    assert p_joint == pytest.approx(0.08, abs=0.03)
    assert p_joint < 0.6 * p_mag
    assert f_joint == pytest.approx(f_mag, abs=0.01)  # flexion unchanged (0.10°)


def test_joint_heading_without_the_magnetometer() -> None:
    """6D offline VQF: each segment's heading drifts on its own; the constraint removes it."""
    (_, p_6d), _ = _rmse(1, "magnetometer", mode9d=False)
    (_, p_joint), _ = _rmse(1, "joint", mode9d=False)
    assert p_6d == pytest.approx(0.51, abs=0.05)
    assert p_joint == pytest.approx(0.13, abs=0.04)


def test_auto_follows_the_filters_disturbance_flag() -> None:
    """VQF flags the upper arm's field as disturbed (it never moves enough to accept a
    magnetic reference), so auto takes the constraint for the elbow: the joint figure."""
    (_, p_auto), rp = _rmse(0, "auto")
    (_, p_joint), _ = _rmse(0, "joint")
    assert set(rp.headings) == {"right_elbow"}
    assert p_auto == pytest.approx(p_joint, abs=1e-9)


def test_an_unknown_heading_mode_is_refused() -> None:
    _, raw, bed = _session(0)
    with pytest.raises(ReprocessError, match="heading must be one of"):
        reprocess_bed(raw, bed, site="t", heading="compass")


def test_reprocess_file_records_the_heading_mode(tmp_path) -> None:
    """`kinestream reprocess --heading joint` (reprocess_file): the new recording's method
    metadata names the mode and the joints it was applied to; the angles are the joint
    mode's."""
    import json

    from recording.format import META_REPROCESSED
    from recording.reader import open_recording
    from services.supervisor.reprocess import reprocess_file
    from tests.unit.test_reprocess import sim_raw, write_source

    s = simulate_session(arm="right", rate_hz=60.0, seed=1, misalign_deg=3.0)
    streams = {i: x for (_, i), x in sim_raw(s).items()}
    src = write_source(tmp_path / "sim.mcap", streams, list(s.segments), s.mount_nominal_deg)
    dst, rp = reprocess_file(src, heading="joint")
    method = json.loads(open_recording(dst).metadata[META_REPROCESSED]["method"])
    assert method["heading"] == "joint"
    assert method["heading_from_joint_constraint"] == ["right_elbow"]
    dst2, rp2 = reprocess_file(src, tmp_path / "mag.mcap")  # the recorded bed's: magnetometer
    method2 = json.loads(open_recording(dst2).metadata[META_REPROCESSED]["method"])
    assert method2["heading"] == "magnetometer" and method2["heading_from_joint_constraint"] == []
    a, b = rp.joints["right_elbow"].angles, rp2.joints["right_elbow"].angles
    assert np.rad2deg(np.abs(a[:, 1] - b[:, 1])).max() > 0.2  # pronation differs


def test_live_joint_heading_improves_pronation_on_a_disturbed_session() -> None:
    """The live pipeline (fusion's engine, kinematics' pipeline, as benchmarks/reprocess.py
    runs them) with the bed's `heading = "joint"`: the static calibration carries the setting
    to kinematics, whose filter corrects the forearm's heading once the functional calibration
    is accepted."""
    from benchmarks.reprocess import live

    s, _, _ = _session(0)
    out = {}
    for h in ("magnetometer", "joint"):
        rng = np.random.default_rng(0)
        feeds = [imu_batches(s, i, batch=6, rng=rng) for i in range(2)]
        t, a, cal_ns = live(s, feeds, heading=h)
        m = t > cal_ns
        t_true = (t[m] - T0_NS - LATENCY_NS) * 1e-9
        e = np.rad2deg(a[m]) - truth_at(s, t_true)
        out[h] = np.sqrt(np.mean(e**2, axis=0))
    assert out["magnetometer"][1] == pytest.approx(2.17, abs=0.1)
    # 0.36 with the functional calibration from the first repetition's end, 0.51 with δ a plain
    # random walk
    assert out["joint"][1] == pytest.approx(0.30, abs=0.05)
    assert out["joint"][0] == pytest.approx(out["magnetometer"][0], abs=0.03)  # flexion 0.35°


def _live_runs(s, headings: tuple[str, ...]) -> dict:
    from benchmarks.reprocess import live

    got = {}
    for h in headings:
        rng = np.random.default_rng(0)
        feeds = [imu_batches(s, i, batch=6, rng=rng) for i in range(2)]
        got[h] = live(s, feeds, heading=h)
    return got


def test_live_auto_equals_magnetometer_on_a_clean_session() -> None:
    """`heading = "auto"` live without a disturbance: fusion's VQF flags every upper-arm sample
    FLAG_MAG_DIST on the simulator (it never turns enough to accept a reference field) and the
    forearm's for its first ~11 s (until it has one); neither is a disturbance, so auto keeps
    the magnetometer's angles bit for bit (before, it took the constraint for the whole
    session and read +0.02° pronation on the clean 0° and 3° rows)."""
    s = simulate_session(arm="right", rate_hz=60.0, seed=0, misalign_deg=6.0)
    got = _live_runs(s, ("magnetometer", "auto", "joint"))
    (t_m, a_m, _), (t_a, a_a, _), (t_j, a_j, _) = got["magnetometer"], got["auto"], got["joint"]
    assert np.array_equal(t_a, t_m) and np.array_equal(a_a, a_m)
    assert np.array_equal(t_j, t_m) and not np.array_equal(a_j, a_m)  # the constraint differs


def test_live_auto_takes_the_constraint_where_fusion_flags_the_field() -> None:
    """`heading = "auto"` live on the disturbed session: the magnetometer's angles exactly
    until the forearm's filter flags the field (it had a reference by then), the constraint
    from then on; the upper arm's filter never had a reference, its heading followed the field
    in, so the constraint stays until the two headings agree again. Pronation as `joint`'s,
    far from `magnetometer`'s."""
    s, _, _ = _session(0)
    got = _live_runs(s, ("magnetometer", "joint", "auto"))
    (t, a_mag, cal_ns), (_, a_joint, _), (t_a, a_auto, _) = (got[h] for h in got)
    assert np.array_equal(t, t_a)  # the same samples; only the heading differs
    t_true = (t - T0_NS - LATENCY_NS) * 1e-9
    onset = s.t_s[s.mag_disturbed][0]  # the field comes in (flagged ~1 s later, at full size)
    before = t_true < onset
    assert before.sum() > 60 * 15
    assert np.array_equal(a_auto[before], a_mag[before])
    assert not np.array_equal(a_auto[~before], a_mag[~before])
    m = t > cal_ns
    p_mag, p_joint, p_auto = (
        float(np.sqrt(np.mean((np.rad2deg(x[m]) - truth_at(s, t_true[m]))[:, 1] ** 2)))
        for x in (a_mag, a_joint, a_auto)
    )
    assert p_mag == pytest.approx(2.17, abs=0.1)
    assert p_auto == pytest.approx(p_joint, abs=0.05)  # measured 0.46° / 0.46°
    assert p_auto < 0.3 * p_mag
