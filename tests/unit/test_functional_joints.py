"""Functional calibration of the knee, wrist and shoulder (functional.JOINT_SPECS).

Exact recovery from hand-made rotations, the simulator's sessions through fusion and the live
pipeline (the figures of benchmarks/functional_joints.py, same code), refusals without the
movement and the withdrawal of an estimate more movement does not support.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from benchmarks.functional_joints import JointResult, session, through_fusion
from schemas.joints import JOINTS
from schemas.quat import from_rotation, qangle, qconj, qmul, to_rotation
from services.kinematics.angles import euler, joint_frame_quat, motions_from_euler
from services.kinematics.functional import JOINT_SPECS, estimate_joint
from services.kinematics.pipeline import FUNCTIONAL_JOINTS
from tests.segments_support import live_functional_messages

RATE = 60.0


def hinge_protocol(joint: str, n: int = 6, amp: float = 50.0) -> tuple[np.ndarray, Rotation]:
    """Times (N,) ns and the truth R_rel (N,) of `n` hinge cycles (reading 0 -> 2·amp -> 0)
    after 2 s at rest, placed into the joint's sequence with its catalogue sign."""
    j = JOINTS[joint]
    tc = np.arange(0, n * 3.0, 1 / RATE)
    hinge = np.concatenate([np.zeros(120), amp * (1 - np.cos(2 * np.pi * tc / 3.0))])
    e = np.zeros((len(hinge), 3))
    e[:, 0] = j.motions[0].sign * np.deg2rad(hinge)
    t = (np.arange(len(hinge)) / RATE * 1e9).astype(np.int64)
    return t, Rotation.from_euler(j.sequence, e)


def read(joint: str, q: np.ndarray, correction=None) -> np.ndarray:
    j = JOINTS[joint]
    return np.rad2deg(
        motions_from_euler(j, euler(j, joint_frame_quat("right", q, correction=correction)))
    )


def test_every_joint_with_a_functional_movement_has_a_calibrator() -> None:
    assert set(FUNCTIONAL_JOINTS) == {"elbow", "knee", "wrist", "shoulder"}
    # The hinge is the first angle of the joint's sequence, about the axis the table names.
    for name, spec in JOINT_SPECS.items():
        assert spec.sequence == JOINTS[name].sequence
        assert "XYZ"[int(np.argmax(spec.hinge))] == spec.sequence[0]
        assert spec.hinge_sign == JOINTS[name].motions[0].sign


@pytest.mark.parametrize("joint", ["knee", "wrist", "shoulder"])
@pytest.mark.parametrize("deg", [3.0, 8.0])
def test_hinge_recovers_both_long_axis_rotations_exactly(joint: str, deg: float) -> None:
    t, r = hinge_protocol(joint)
    # Both segments turned about their long axes (Y) by different amounts.
    cp = Rotation.from_euler("y", deg, degrees=True)
    cd = Rotation.from_euler("y", -0.7 * deg, degrees=True)
    q = from_rotation(cp.inv() * r * cd)
    s0 = from_rotation(cp.inv() * cd)
    truth = read(joint, from_rotation(r))
    static = read(joint, q)
    assert np.sqrt(np.mean((static[:, 1] - truth[:, 1]) ** 2)) > 0.2 * deg  # cross-talk
    res = estimate_joint(joint, t, q, s0=s0)
    assert res.ok and res.stage == "flexion", res.reason
    hinge = JOINT_SPECS[joint].hinge
    np.testing.assert_allclose(res.upper.axis, cp.inv().apply(hinge), atol=1e-9)
    np.testing.assert_allclose(res.flexion.axis, cd.inv().apply(hinge), atol=1e-9)
    got = read(joint, q, res.correction)
    np.testing.assert_allclose(got[:, :2], truth[:, :2], atol=1e-6)
    assert res.correction_deg == pytest.approx((deg, 0.7 * deg), abs=1e-6)


@pytest.mark.parametrize("joint", ["knee", "wrist", "shoulder"])
def test_a_well_mounted_joint_keeps_its_static_frames(joint: str) -> None:
    t, r = hinge_protocol(joint)
    rng = np.random.default_rng(1)
    noisy = r * Rotation.from_rotvec(np.deg2rad(0.3) * rng.standard_normal((len(r), 3)))
    res = estimate_joint(joint, t, from_rotation(noisy))
    assert not res.ok and res.not_significant
    assert "not significant" in res.reason and "static frames are kept" in res.reason


def test_the_knee_flexes_negative_about_z_and_the_wrist_about_x() -> None:
    """Knee flexion read with its sign (-1): a knee flexing the other way (hyperextension
    strokes) makes no repetition; the wrist's hinge reading is the first angle of X-Z'-Y''."""
    t, r = hinge_protocol("knee")
    assert estimate_joint("knee", t, from_rotation(r)).flexion is not None
    wrong = Rotation.from_rotvec(-r.as_rotvec())  # the same strokes, the other way
    res = estimate_joint("knee", t, from_rotation(wrong))
    assert not res.ok and res.reason.startswith("flexion: 0 repetition(s)")
    t, r = hinge_protocol("wrist")
    assert estimate_joint("elbow", t, from_rotation(r)).reason.startswith("flexion: 0 rep")
    assert estimate_joint("wrist", t, from_rotation(r)).flexion.reps == 6


# --- the simulator's sessions through fusion ---------------------------------------------------
@cache
def fused(joint: str, misalign: float, movements: str = "all", seed: int = 1) -> JointResult:
    s = session(joint, misalign=misalign, seed=seed, movements=movements)
    return through_fusion(s, joint)


def mount_errors_deg(joint: str, mounts) -> list[float]:
    """Angle (deg) between each sensor entry's sensor_to_segment and the simulator's true
    mount (`seed` 1, as `fused`)."""
    s = session(joint, misalign=6.0, seed=1, duration_s=1.0)
    out = []
    for m in mounts:
        true = s.mount_true[s.segments.index(m.segment)]
        out.append(float(np.rad2deg(qangle(qmul(np.asarray(m.sensor_to_segment), qconj(true))))))
    return out


# Whole-session functional RMSE limits (deg) of the hinge and the second angle at 6° mounting
# error (measured 0.26/0.44, 0.29/0.20, 0.17/0.24: docs/benchmarks.md).
LIMITS = {"knee": (0.6, 0.6), "wrist": (0.4, 0.4), "shoulder": (0.4, 0.4)}


@pytest.mark.parametrize("joint", ["knee", "wrist", "shoulder"])
def test_simulated_mounting_error_is_recovered(joint: str) -> None:
    r = fused(joint, 6.0)
    assert r.estimate.ok, r.estimate.reason
    assert r.functional[0] <= LIMITS[joint][0] and r.functional[1] <= LIMITS[joint][1]
    # The static frames alone leave the long-axis error in (the pendulum's small swings make
    # less cross-talk of it).
    assert r.static[1] > (0.5 if joint == "shoulder" else 1.5)
    assert r.functional[1] < 0.5 * r.static[1]
    # Live: the estimate is accepted and published, and better than static-only overall.
    assert r.live_accepted
    assert r.live[1] < 0.8 * r.static[1]
    # The recovered mounts: the published functional calibration's sensor_to_segment against
    # the simulator's true R_AS; the static calibration's are off by the mounting error.
    func = [m for m in r.messages if m.method == "functional" and m.ok][-1]
    assert {m.segment for m in func.sensors} == set(
        session(joint, misalign=0, seed=1, duration_s=1.0).segments
    )
    static_err = mount_errors_deg(joint, r.static_cal.sensors)
    func_err = mount_errors_deg(joint, func.sensors)
    assert min(static_err) > 4.0
    assert max(func_err) < 1.0, func_err


@pytest.mark.parametrize("joint", ["knee", "wrist", "shoulder"])
def test_without_the_movement_nothing_is_corrected(joint: str) -> None:
    r = fused(joint, 6.0, "none")
    assert not r.estimate.ok
    assert "0 repetition(s)" in r.estimate.reason
    assert r.messages == []  # nothing accepted, nothing withdrawn: the static frames stay
    assert r.live == pytest.approx(r.static, abs=0.02)


def test_knee_rotation_refines_only_when_significant_and_the_knee_meets_the_elbow() -> None:
    """The knee at 6°: both angles within 0.6° of truth with the whole-session estimate (the
    elbow's figure); without the tibial rotation cycles the hinge stage alone still is."""
    r = fused("knee", 6.0)
    assert max(r.functional) <= 0.6
    assert r.estimate.pronation is not None  # the rotation strokes were seen
    hinge_only = fused("knee", 6.0, "hinge")
    assert hinge_only.estimate.ok and hinge_only.estimate.pronation is None
    assert max(hinge_only.functional) <= 0.6


def test_pipeline_withdraws_a_knee_estimate_more_movement_does_not_support() -> None:
    # The first three knee flexions see a 0.8° heading error, the next twelve none.
    t, r = hinge_protocol("knee", n=15)
    c = Rotation.from_euler("y", 0.8, degrees=True)
    early = t - t[0] < 11e9
    q = np.where(early[:, None], from_rotation(c.inv() * r * c), from_rotation(r))
    bed, cals = live_functional_messages(t, q, proximal="right_thigh", distal="right_shank")
    assert [c.ok for c in cals] == [True, False]
    assert "not significant" in cals[1].reason and "thigh" in cals[1].reason
    assert bed.joints["right_knee"].result is None


# --- the simulator's other joints ---------------------------------------------------------------
@pytest.mark.parametrize("arm", ["right", "left"])
@pytest.mark.parametrize("joint", ["knee", "wrist", "shoulder"])
def test_simulator_segments_read_the_truth_angles(joint: str, arm: str) -> None:
    """The simulator's segment orientations read its truth columns through the catalogue (both
    sides), its sensors sit where the true mounts say and the still pose reads 0."""
    from services.kinematics.angles import joint_angles

    s = session(joint, misalign=3.0, seed=2, arm=arm)
    assert s.segments == JOINTS[joint].segments(arm)
    got = np.rad2deg(joint_angles(joint, arm, *(s.segment_quat[g] for g in s.segments)))
    for k, col in enumerate(JOINTS[joint].columns(arm)):
        np.testing.assert_allclose(got[:, k], s.angles[col], atol=1e-6)
    hinge = s.angles[JOINTS[joint].columns(arm)[0]]
    assert hinge.max() > 30.0 and np.all(np.abs(hinge[s.t_s < 4.0]) < 1e-9)
    # R_ES = R_EA R_AS (the true mount), and the accelerometer reads +1 g up while still.
    for i, g in enumerate(s.segments):
        r_es = to_rotation(s.segment_quat[g]) * to_rotation(s.mount_true[i])
        d = (r_es.inv() * to_rotation(s.sensor_quat[i])).magnitude()
        assert np.rad2deg(d.max()) < 1e-6
        still = s.t_s < 4.0
        up = r_es[still].apply(s.acc[i][still]).mean(axis=0)
        np.testing.assert_allclose(up, [0.0, 0.0, 9.80665], atol=0.01)


def test_simulator_movements_leave_the_parts_out() -> None:
    full = session("knee", misalign=0.0, seed=0)
    hinge = session("knee", misalign=0.0, seed=0, movements="hinge")
    axial = session("knee", misalign=0.0, seed=0, movements="axial")
    none = session("knee", misalign=0.0, seed=0, movements="none")
    ex = lambda s: sorted({r[0] for r in s.reps})  # noqa: E731
    assert ex(full) == ["knee_flex", "knee_rot"] and len(full.reps) == 10
    assert ex(hinge) == ["knee_flex"] and ex(axial) == ["knee_rot"] and none.reps == []
    assert np.abs(none.angles["right_knee_flexion_deg"]).max() == 0.0
    assert np.abs(hinge.angles["right_knee_rotation_deg"]).max() == 0.0
    with pytest.raises(ValueError, match="movements"):
        session("knee", misalign=0.0, seed=0, movements="some")


@pytest.mark.parametrize("joint", ["knee", "wrist", "shoulder"])
def test_left_side_is_recovered_too(joint: str) -> None:
    """Left joints are read mirrored (docs/joints.md): the same estimator, the mounts published
    in real space (P K P)."""
    s = session(joint, misalign=6.0, seed=1, arm="left")
    r = through_fusion(s, joint)
    assert r.estimate.ok, r.estimate.reason
    assert max(r.functional) <= LIMITS[joint][0] and r.functional[1] < 0.5 * r.static[1]
    func = [m for m in r.messages if m.method == "functional" and m.ok][-1]
    for m in func.sensors:
        true = s.mount_true[s.segments.index(m.segment)]
        off = np.rad2deg(qangle(qmul(np.asarray(m.sensor_to_segment), qconj(true))))
        assert off < 1.0, (m.segment, off)
