"""Known rotations in -> known joint angles out, for every joint of schemas.joints, both sides."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.batches import JOINT, decode, encode
from schemas.joints import JOINTS, SIDES, Joint
from schemas.quat import from_rotation, qmirror, to_rotation, wxyz
from services.kinematics.angles import joint_angles, joint_batch, relative_quat

X, Y, Z = np.eye(3)


def relative_from_motions(joint: Joint | str, side: str, angles: dict[str, float]) -> np.ndarray:
    """The inverse of `joint_angles`: R_rel (4,) wxyz giving the named motions (rad), others 0.

    `angles` maps motion name (e.g. "flexion", "pronation") to radians.
    """
    j = JOINTS[joint] if isinstance(joint, str) else joint
    e = np.zeros(3)
    for m in j.motions:
        e[m.index] = m.sign * angles.get(m.name, 0.0)
    q = wxyz(Rotation.from_euler(j.sequence, e).as_quat())
    return qmirror(q) if side == "left" else q


# Physical description of each motion, segment frames X anterior, Y up (proximal), Z right:
# (joint, motion) -> (axis of the distal segment's rotation in the proximal frame, sign for the
# right side). Derived by hand, e.g. elbow flexion swings the forearm's -Y onto +X: +90° about
# Z; right pronation turns the thumb (+X) medially (-Z): +θ about Y; right shoulder abduction
# lifts the arm's -Y laterally (+Z): -θ about X; knee flexion swings the shank's -Y backwards
# (-X): -θ about Z. On the left side lateral is -Z, so rotations about X and Y change sign.
PHYSICAL: dict[tuple[str, str], tuple[np.ndarray, int]] = {
    ("shoulder", "flexion"): (Z, +1),
    ("shoulder", "abduction"): (X, -1),
    ("shoulder", "rotation"): (Y, +1),
    ("elbow", "flexion"): (Z, +1),
    ("elbow", "pronation"): (Y, +1),
    ("wrist", "flexion"): (X, +1),
    ("wrist", "deviation"): (Z, +1),
    ("hip", "flexion"): (Z, +1),
    ("hip", "abduction"): (X, -1),
    ("hip", "rotation"): (Y, +1),
    ("knee", "flexion"): (Z, -1),
    ("knee", "rotation"): (Y, +1),
    ("ankle", "dorsiflexion"): (Z, +1),
    ("ankle", "inversion"): (X, +1),
    ("ankle", "rotation"): (Y, +1),
}
CASES = [(side, j.name, m.name) for side in SIDES for j in JOINTS.values() for m in j.motions]


def physical_rotation(joint: str, motion: str, side: str, deg: float) -> Rotation:
    axis, sign = PHYSICAL[(joint, motion)]
    if side == "left" and axis[2] == 0:  # about X or Y: mirrored
        sign = -sign
    return Rotation.from_rotvec(np.deg2rad(deg) * sign * axis)


def segments_for(r_rel: Rotation, n: int = 1, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Proximal orientations anywhere in ENU (random), distal = proximal * R_rel."""
    prox = Rotation.random(n, random_state=seed)
    return from_rotation(prox), from_rotation(prox * r_rel)


def test_physical_table_matches_the_anatomy() -> None:
    # Spot checks of the hand derivation on the distal segment's long axis (-Y) or thumb (+X).
    def fl(j, m, side, v):
        return physical_rotation(j, m, side, 90.0).apply(v)

    np.testing.assert_allclose(fl("elbow", "flexion", "right", -Y), X, atol=1e-12)  # forward
    np.testing.assert_allclose(fl("elbow", "pronation", "right", X), -Z, atol=1e-12)  # medial
    np.testing.assert_allclose(fl("elbow", "pronation", "left", X), Z, atol=1e-12)  # medial
    np.testing.assert_allclose(fl("shoulder", "abduction", "right", -Y), Z, atol=1e-12)
    np.testing.assert_allclose(fl("shoulder", "abduction", "left", -Y), -Z, atol=1e-12)
    np.testing.assert_allclose(fl("knee", "flexion", "right", -Y), -X, atol=1e-12)  # backwards
    np.testing.assert_allclose(fl("ankle", "dorsiflexion", "left", X), Y, atol=1e-12)  # toes up
    np.testing.assert_allclose(fl("wrist", "flexion", "right", -Y), -Z, atol=1e-12)  # to palm


@pytest.mark.parametrize(("side", "joint", "motion"), CASES)
@pytest.mark.parametrize("deg", [-35.0, 30.0, 60.0])
def test_every_motion_reads_its_angle_with_its_sign(
    side: str, joint: str, motion: str, deg: float
) -> None:
    j = JOINTS[joint]
    qp, qd = segments_for(physical_rotation(joint, motion, side, deg), n=5)
    a = np.rad2deg(joint_angles(j, side, qp, qd))
    for k, m in enumerate(j.motions):
        expect = deg if m.name == motion else 0.0
        np.testing.assert_allclose(a[:, k], expect, atol=1e-9, err_msg=f"{side} {joint} {m.name}")
    assert np.all(np.isnan(a[:, len(j.motions) :]))


@pytest.mark.parametrize("side", SIDES)
def test_elbow_flexion_90_and_pronation_30_both_sides(side: str) -> None:
    flex = Rotation.from_euler("z", 90, degrees=True)
    pron = Rotation.from_euler("y", 30, degrees=True)
    r = flex * pron
    if side == "left":  # left pronation is P Ry(30) P = Ry(-30); flexion is unchanged
        r = flex * Rotation.from_euler("y", -30, degrees=True)
    qp, qd = segments_for(r, n=3, seed=4)
    a = np.rad2deg(joint_angles("elbow", side, qp, qd))
    np.testing.assert_allclose(a[:, 0], 90.0, atol=1e-9)
    np.testing.assert_allclose(a[:, 1], 30.0, atol=1e-9)


def test_left_reads_like_right_for_mirrored_movements() -> None:
    rng = np.random.default_rng(3)
    p = np.diag([1.0, 1.0, -1.0])
    for joint in JOINTS.values():
        r_right = Rotation.from_rotvec(rng.normal(scale=0.5, size=(20, 3)))
        r_left = Rotation.from_matrix(p @ r_right.as_matrix() @ p)
        qp, qd = segments_for(r_right, n=20, seed=1)
        qpl, qdl = segments_for(r_left, n=20, seed=2)
        np.testing.assert_allclose(
            joint_angles(joint, "right", qp, qd), joint_angles(joint, "left", qpl, qdl), atol=1e-9
        )


def test_calibration_pose_reads_zero_whatever_the_heading() -> None:
    heading = Rotation.from_euler("z", [[0.0], [73.0], [190.0]], degrees=True)
    q = from_rotation(heading)
    for side in SIDES:
        for joint in JOINTS.values():
            a = joint_angles(joint, side, q, q)[:, : len(joint.motions)]
            np.testing.assert_allclose(a, 0.0, atol=1e-12)


def test_relative_orientation_is_distal_in_proximal() -> None:
    prox = Rotation.from_euler("z", 40, degrees=True)
    dist = Rotation.from_euler("z", 100, degrees=True)
    q = relative_quat(from_rotation(prox)[None], from_rotation(dist)[None])
    assert np.rad2deg(to_rotation(q).magnitude()[0]) == pytest.approx(60.0)


@pytest.mark.parametrize("side", SIDES)
def test_inverse_helper_round_trips_every_joint(side: str) -> None:
    for joint in JOINTS.values():
        want = {m.name: np.deg2rad(10.0 * (k + 1)) for k, m in enumerate(joint.motions)}
        r = to_rotation(relative_from_motions(joint, side, want))
        qp, qd = segments_for(r, seed=9)
        got = joint_angles(joint, side, qp, qd)[0]
        np.testing.assert_allclose(got[: len(want)], list(want.values()), atol=1e-9)


def test_shoulder_near_gimbal_lock_stays_finite() -> None:
    # Z-X'-Y'' at 90° abduction: flexion and rotation are not separable (docs/joints.md), but
    # the angles stay finite and abduction itself still reads right.
    r = physical_rotation("shoulder", "abduction", "right", 90.0)
    qp, qd = segments_for(r * Rotation.from_euler("y", 20, degrees=True), n=4)
    a = np.rad2deg(joint_angles("shoulder", "right", qp, qd))
    assert np.all(np.isfinite(a))
    np.testing.assert_allclose(a[:, 1], 90.0, atol=1e-6)


def test_joint_batch_round_trip_with_nan_padding() -> None:
    t = np.array([1, 2, 3], dtype=np.int64) * 10**9
    a = np.deg2rad([[90.0, 30.0], [10.0, -5.0], [0.0, 0.0]])
    payload = encode(JOINT, joint_batch(t, a))
    _, back = decode(payload, expect=JOINT)
    np.testing.assert_array_equal(back["t_ns"], t)
    np.testing.assert_allclose(back["angles"][:, :2], a)
    assert np.all(np.isnan(back["angles"][:, 2]))
