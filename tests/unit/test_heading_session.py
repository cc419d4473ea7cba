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
    assert out["joint"][1] == pytest.approx(0.51, abs=0.1)
    assert out["joint"][0] == pytest.approx(out["magnetometer"][0], abs=0.03)  # flexion 0.35°


def test_live_auto_takes_the_constraint_where_fusion_flags_the_field() -> None:
    """`heading = "auto"` live: fusion's VQF flags every upper-arm sample FLAG_MAG_DIST on the
    simulator (it never turns enough to accept a reference), so kinematics' auto switches the
    elbow to the constraint for the whole session: the angles equal `joint`'s bit for bit, far
    from `magnetometer`'s under the disturbance."""
    from benchmarks.reprocess import live

    s, _, _ = _session(0)
    got = {}
    for h in ("magnetometer", "joint", "auto"):
        rng = np.random.default_rng(0)
        feeds = [imu_batches(s, i, batch=6, rng=rng) for i in range(2)]
        got[h] = live(s, feeds, heading=h)
    (t_a, a_auto, _), (t_j, a_joint, _) = got["auto"], got["joint"]
    assert np.array_equal(t_a, t_j) and np.array_equal(a_auto, a_joint)
    t, a, cal_ns = got["magnetometer"]
    assert np.array_equal(t, t_a)  # the same samples; only the heading differs
    m = t > cal_ns
    e = np.rad2deg(a[m]) - truth_at(s, (t[m] - T0_NS - LATENCY_NS) * 1e-9)
    e_auto = np.rad2deg(a_auto[m]) - truth_at(s, (t[m] - T0_NS - LATENCY_NS) * 1e-9)
    p_mag, p_auto = (float(np.sqrt(np.mean(x[:, 1] ** 2))) for x in (e, e_auto))
    assert p_mag == pytest.approx(2.17, abs=0.1)
    assert p_auto == pytest.approx(0.51, abs=0.1)
