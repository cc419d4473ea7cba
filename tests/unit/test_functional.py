"""Functional calibration: axes recovered from movement, corrections exact, guard refuses."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.joints import JOINTS
from schemas.quat import from_rotation, to_rotation
from services.kinematics.angles import euler, joint_frame_quat, motions_from_euler
from services.kinematics.functional import (
    FunctionalCalibrator,
    FunctionalParams,
    corrections,
    estimate_elbow,
)

ELBOW = JOINTS["elbow"]
RATE = 60.0


def protocol(n_flex: int = 6, n_pron: int = 4, noise_deg: float = 0.0, seed: int = 0):
    """Truth R_rel (N,) and angles (deg) of a small protocol: flexions 0-120-0 at pronation 0,
    then pronation cycles +70/-70 at flexion 90; plus white rotation noise if asked."""
    t_flex = np.arange(0, n_flex * 3.0, 1 / RATE)
    f1 = 60.0 * (1 - np.cos(2 * np.pi * t_flex / 3.0))
    t_pron = np.arange(0, n_pron * 3.0, 1 / RATE)
    p2 = 70.0 * np.sin(2 * np.pi * t_pron / 3.0)
    ramp = np.linspace(0, 90, 60)
    flex = np.concatenate([np.zeros(120), f1, ramp, np.full(len(t_pron), 90.0)])
    pron = np.concatenate([np.zeros(120), np.zeros(len(t_flex)), np.zeros(60), p2])
    r = Rotation.from_euler("ZXY", np.deg2rad(np.column_stack([flex, 0 * flex, pron])))
    if noise_deg:
        rng = np.random.default_rng(seed)
        r = r * Rotation.from_rotvec(np.deg2rad(noise_deg) * rng.standard_normal((len(r), 3)))
    t_ns = (np.arange(len(flex)) / RATE * 1e9).astype(np.int64)
    return t_ns, r, flex, pron


def measured(r_rel: Rotation, c_prox: Rotation, c_dist: Rotation) -> np.ndarray:
    """Static-calibrated frames off by C: R̂ = C_p⁻¹ R_rel C_d (as quaternions)."""
    return from_rotation(c_prox.inv() * r_rel * c_dist)


def read(q: np.ndarray, correction=None) -> np.ndarray:
    return np.rad2deg(
        motions_from_euler(ELBOW, euler(ELBOW, joint_frame_quat("right", q, correction=correction)))
    )


def rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


@pytest.mark.parametrize("deg", [3.0, 6.0])
def test_recovers_the_joint_frame_exactly_without_noise(deg: float) -> None:
    t, r, flex, pron = protocol()
    # Fusion's static calibration leaves both frames turned about the vertical (long) axis by
    # the reference's heading error; a tilt too, for generality.
    c = Rotation.from_rotvec(
        np.deg2rad(deg) * np.array([0.2, 0.9, 0.35]) / np.linalg.norm([0.2, 0.9, 0.35])
    )
    q = measured(r, c, c)
    static = read(q)
    assert rms(static[:, 1] - pron) > 0.3 * deg  # the error the static frames leave
    res = estimate_elbow(t, q)
    assert res.ok, res.reason
    # The axes are the true ones seen through the error: C⁻¹ z and C⁻¹ y.
    np.testing.assert_allclose(res.flexion.axis, c.inv().apply([0, 0, 1]), atol=1e-9)
    np.testing.assert_allclose(res.pronation.axis, c.inv().apply([0, 1, 0]), atol=1e-9)
    got = read(q, res.correction)
    np.testing.assert_allclose(got[:, 0], flex, atol=1e-6)
    np.testing.assert_allclose(got[:, 1], pron, atol=1e-6)
    assert res.correction_deg == pytest.approx((deg, deg), abs=1e-6)


def test_different_errors_on_the_two_segments() -> None:
    t, r, flex, pron = protocol()
    cp = Rotation.from_euler("y", 5, degrees=True)
    cd = Rotation.from_euler("y", 5, degrees=True) * Rotation.from_euler("x", 2, degrees=True)
    res = estimate_elbow(t, measured(r, cp, cd), s0=from_rotation(cp.inv() * cd))
    assert res.ok
    got = read(measured(r, cp, cd), res.correction)
    np.testing.assert_allclose(got[:, :2], np.column_stack([flex, pron]), atol=1e-6)


def test_calibration_pose_still_reads_zero() -> None:
    t, r, *_ = protocol(noise_deg=0.3)
    c = Rotation.from_euler("y", 4, degrees=True)
    res = estimate_elbow(t, measured(r, c, c))
    assert res.ok
    zero = read(from_rotation(Rotation.identity())[None], res.correction)
    np.testing.assert_allclose(zero[0, :2], 0.0, atol=1e-9)


def test_a_well_mounted_session_keeps_its_static_frames() -> None:
    t, r, flex, pron = protocol(noise_deg=0.3, seed=2)
    q = from_rotation(r)
    res = estimate_elbow(t, q)
    # The axes are found (movement is plenty), the estimate is tiny: below the 1° floor.
    assert res.flexion.excitation_deg > 1000 and res.pronation.excitation_deg > 1000
    assert max(res.correction_deg) < 0.3
    assert not res.ok and res.correction is None and "static frames are kept" in res.reason
    # Forced on (no floor), the tiny correction changes the angles by less than 0.1° rms.
    forced = estimate_elbow(t, q, params=FunctionalParams(min_correction_deg=0.0))
    assert forced.ok
    static, func = read(q), read(q, forced.correction)
    for k, truth in ((0, flex), (1, pron)):
        assert abs(rms(func[:, k] - truth) - rms(static[:, k] - truth)) < 0.1


def test_small_misalignment_above_the_floor_is_corrected() -> None:
    t, r, _, pron = protocol(noise_deg=0.3, seed=5)
    c = Rotation.from_euler("y", 1.5, degrees=True)
    q = measured(r, c, c)
    res = estimate_elbow(t, q)
    assert res.ok, res.reason
    static, func = read(q), read(q, res.correction)
    assert rms(func[:, 1] - pron) < 0.6 * rms(static[:, 1] - pron)


def test_corrections_from_perfect_axes_are_identity() -> None:
    kp, kd = corrections(np.array([0.0, 0, 1]), np.array([0.0, 1, 0]))
    np.testing.assert_allclose(kp, [1, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(kd, [1, 0, 0, 0], atol=1e-12)


def test_refuses_without_pronation_movement() -> None:
    t, r, *_ = protocol(n_pron=0)
    res = estimate_elbow(t, from_rotation(r))
    assert not res.ok and res.correction is None
    assert "pronation" in res.reason and "flexion" not in res.reason


def test_refuses_too_little_movement() -> None:
    t, r, *_ = protocol(n_flex=1, n_pron=1)
    res = estimate_elbow(t, from_rotation(r))
    assert not res.ok
    assert "flexion" in res.reason and "movement" in res.reason


def test_refuses_a_frame_far_off_the_static_one() -> None:
    # 25° off: not a mounting error (a wrong segment or mount in the configuration).
    t, r, *_ = protocol()
    c = Rotation.from_euler("x", 25, degrees=True)
    res = estimate_elbow(t, measured(r, c, c), params=FunctionalParams(cone_deg=40.0))
    assert not res.ok and "static frame" in res.reason


def test_refuses_a_movement_without_a_dominant_axis() -> None:
    rng = np.random.default_rng(1)
    rv = np.cumsum(np.deg2rad(3.0) * rng.standard_normal((3000, 3)), axis=0)
    t = (np.arange(3000) / RATE * 1e9).astype(np.int64)
    res = estimate_elbow(t, from_rotation(Rotation.from_rotvec(rv)))
    assert not res.ok


def test_streaming_equals_one_shot() -> None:
    t, r, *_ = protocol(noise_deg=0.2)
    c = Rotation.from_euler("y", 3, degrees=True)
    q = measured(r, c, c)
    ref = estimate_elbow(t, q)
    cal = FunctionalCalibrator()
    rng = np.random.default_rng(0)
    i = 0
    while i < len(t):
        n = int(rng.integers(1, 40))
        cal.push(t[i : i + n], q[i : i + n])
        i += n
    got = cal.estimate()
    assert got.ok and ref.ok
    np.testing.assert_allclose(got.k_prox, ref.k_prox, atol=1e-9)
    np.testing.assert_allclose(got.k_dist, ref.k_dist, atol=1e-9)


@pytest.mark.parametrize("arm", ["right", "left"])
def test_simulated_session_ideal_orientations(arm: str) -> None:
    from services.simulator.core import simulate_session

    s = simulate_session(arm=arm, misalign_deg=5.0, seed=3, noise=0.0)
    # Ideal sensor orientations; static calibration: every frame = the forearm's nominal frame
    # in the calibration pose (its misalignment left in, as the static method does).
    sens = [to_rotation(s.sensor_quat[i]) for i in range(2)]
    nominal = Rotation.from_euler("XYZ", s.mount_nominal_deg, degrees=True)
    k0 = int(np.searchsorted(s.t_s, 3.0))
    body = sens[1][k0] * nominal[1].inv()
    seg = [from_rotation(sens[i] * sens[i][k0].inv() * body) for i in range(2)]
    q = joint_frame_quat(arm, from_rotation(to_rotation(seg[0]).inv() * to_rotation(seg[1])))
    t = (s.t_s * 1e9).astype(np.int64)
    res = estimate_elbow(t, q)
    assert res.ok, res.reason
    truth = np.column_stack(
        [s.angles[f"{arm}_elbow_flexion_deg"], s.angles[f"{arm}_forearm_pronation_deg"]]
    )
    static = read(q)[:, :2]
    func = read(q, res.correction)[:, :2]
    assert rms(static[:, 1] - truth[:, 1]) > 0.3  # the static method leaves an error ...
    np.testing.assert_allclose(func, truth, atol=1e-6)  # ... which the functional one removes


def test_pipeline_learns_only_from_calibrated_frames_and_applies_the_estimate() -> None:
    from schemas.batches import FLAG_CALIBRATED, SEGMENT
    from services.kinematics.pipeline import BedKinematics

    t, r, flex, pron = protocol()
    c = Rotation.from_euler("y", 4, degrees=True)
    up = Rotation.from_euler("z", 30, degrees=True) * c  # any heading; both frames off by C
    fore = Rotation.from_euler("z", 30, degrees=True) * r * c
    segs = {
        "right_upper_arm": np.tile(from_rotation(up), (len(t), 1)),
        "right_forearm": from_rotation(fore),
    }

    def feed(bed: BedKinematics, flags: int, t0: int) -> np.ndarray:
        out = []
        for k in range(0, len(t), 30):
            for name, q in segs.items():
                x = SEGMENT.empty(len(t[k : k + 30]))
                x["t_ns"], x["quat"], x["flags"] = t[k : k + 30] + t0, q[k : k + 30], flags
                bed.push(name, x, now_ns=0)
            out += [a for _, a in bed.process(now_ns=0)]
        return np.concatenate(out)

    bed = BedKinematics(site="s", bed="b")
    feed(bed, 0, 0)  # nominal mounts (not calibrated): nothing to learn from
    assert bed.try_functional() == [] and "no flexion" in bed.joints["right_elbow"].last_reason
    t0 = int(t[-1]) + 10**9
    feed(bed, FLAG_CALIBRATED, t0)
    (cal,) = bed.try_functional()
    assert cal.method == "functional" and cal.ok and cal.t_ns == t0 + int(t[-1])
    assert bed.try_functional() == []  # unchanged: not published again
    out = feed(bed, FLAG_CALIBRATED, 2 * t0)  # the correction now applies
    np.testing.assert_allclose(np.rad2deg(out["angles"][:, 0]), flex, atol=1e-6)
    np.testing.assert_allclose(np.rad2deg(out["angles"][:, 1]), pron, atol=1e-6)
    feed(bed, 0, 3 * t0)  # the calibration was dropped upstream: the estimate goes
    assert bed.joints["right_elbow"].result is None
