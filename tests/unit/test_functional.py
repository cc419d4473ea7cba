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
from tests.segments_support import hinge_segment_feed, live_functional_messages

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


def turned(psi_p: float, psi_d: float, tilt=(0.0, 0.0)) -> tuple[Rotation, Rotation]:
    """Static-frame errors C_p, C_d (deg): each segment turned about its long axis by ψ, the
    forearm tilted about its X and Z by `tilt` as well."""
    cp = Rotation.from_euler("y", psi_p, degrees=True)
    cd = Rotation.from_euler("y", psi_d, degrees=True) * Rotation.from_euler(
        "xz", tilt, degrees=True
    )
    return cp, cd


@pytest.mark.parametrize("deg", [3.0, 6.0])
def test_flexion_alone_recovers_both_long_axis_rotations_exactly(deg: float) -> None:
    t, r, flex, pron = protocol(n_pron=0)
    # Upper arm and forearm turned about their long axes by different amounts (mount error and
    # the filter's relative heading); the calibration pose reads s0 = C_p⁻¹ C_d.
    cp, cd = turned(deg, 0.6 * deg)
    q = measured(r, cp, cd)
    static = read(q)
    assert rms(static[:, 1] - pron) > 0.3 * deg  # the error the static frames leave
    res = estimate_elbow(t, q, s0=from_rotation(cp.inv() * cd))
    assert res.ok and res.stage == "flexion", res.reason
    assert res.pronation is None and res.refine_reason is None
    # The flexion axis as each segment sees it: C⁻¹ z.
    np.testing.assert_allclose(res.upper.axis, cp.inv().apply([0, 0, 1]), atol=1e-9)
    np.testing.assert_allclose(res.flexion.axis, cd.inv().apply([0, 0, 1]), atol=1e-9)
    got = read(q, res.correction)
    np.testing.assert_allclose(got[:, 0], flex, atol=1e-6)
    np.testing.assert_allclose(got[:, 1], pron, atol=1e-6)
    assert res.correction_deg == pytest.approx((deg, 0.6 * deg), abs=1e-6)


@pytest.mark.parametrize("tilt", [(2.0, 0.0), (0.0, 2.0), (1.5, -1.5)])
def test_pronation_refines_the_forearm_tilt_exactly(tilt) -> None:
    t, r, flex, pron = protocol()
    cp, cd = turned(5.0, 5.0, tilt)
    q = measured(r, cp, cd)
    s0 = from_rotation(cp.inv() * cd)
    early = estimate_elbow(t[: int(t.searchsorted(t[0] + 20 * 10**9))], q, s0=s0)
    assert early.ok and early.stage == "flexion"  # 6 flexions, no pronation yet
    res = estimate_elbow(t, q, s0=s0)
    assert res.ok and res.stage == "pronation", res.refine_reason
    np.testing.assert_allclose(res.pronation.axis, cd.inv().apply([0, 1, 0]), atol=1e-9)
    got = read(q, res.correction)
    np.testing.assert_allclose(got[:, :2], np.column_stack([flex, pron]), atol=1e-6)
    # The early frames, without the tilt, leave an error the refinement removes.
    e = read(q, early.correction)[:, :2] - np.column_stack([flex, pron])
    assert rms(e) > 0.05


def test_refinement_needs_a_significant_tilt() -> None:
    # Pure heading error plus the filter's noise: the pronation axis tilt is noise, and the
    # refinement is not applied (stage 1 stays).
    t, r, *_ = protocol(noise_deg=0.3, seed=7)
    cp, cd = turned(4.0, 4.0)
    res = estimate_elbow(t, measured(r, cp, cd))
    assert res.ok and res.stage == "flexion"
    assert res.tilt is not None and res.tilt.z < 3 and "not significant" in res.refine_reason


def test_refinement_only_if_it_makes_the_movement_more_consistent() -> None:
    # The pronation movement turns about an axis leaning 3° (about X) in the forearm frame, the
    # flexions about the frame's Z: a significant tilt, but turning the frame onto it would
    # make the flexions cross-talk as much as it removes from the pronation, so it is refused.
    t, r, _, pron = protocol()
    lean = Rotation.from_euler("x", 3.0, degrees=True)
    block = (pron != 0)[:, None]
    r = Rotation.from_quat(np.where(block, (r * lean).as_quat(), r.as_quat()))
    res = estimate_elbow(t, from_rotation(r))
    assert res.pronation.from_prior_deg == pytest.approx(3.0, abs=1e-6)
    assert res.tilt.z >= 3 and res.stage != "pronation"
    assert "consistent" in res.refine_reason


def test_calibration_pose_still_reads_zero() -> None:
    t, r, *_ = protocol(noise_deg=0.3)
    c = Rotation.from_euler("y", 4, degrees=True)
    res = estimate_elbow(t, measured(r, c, c))
    assert res.ok
    zero = read(from_rotation(Rotation.identity())[None], res.correction)
    # Flexion exactly (by construction); pronation within the two axes' disagreement (noise).
    assert zero[0, 0] == pytest.approx(0.0, abs=1e-9)
    assert zero[0, 1] == pytest.approx(0.0, abs=0.1)
    exact = estimate_elbow(*protocol()[:1], measured(protocol()[1], c, c))
    zero = read(from_rotation(Rotation.identity())[None], exact.correction)
    np.testing.assert_allclose(zero[0, :2], 0.0, atol=1e-9)


def test_a_well_mounted_session_keeps_its_static_frames() -> None:
    t, r, flex, pron = protocol(noise_deg=0.3, seed=2)
    q = from_rotation(r)
    res = estimate_elbow(t, q)
    # The axes are found (movement is plenty), the estimate is tiny: not significant.
    assert res.flexion.reps == 6 and res.pronation.reps == 8
    assert res.heading_fore.z < 3 and res.heading_upper.z < 3
    assert not res.ok and res.correction is None and "static frames are kept" in res.reason
    assert res.not_significant
    # Forced on (no significance needed), the tiny correction changes the angles < 0.1° rms.
    forced = estimate_elbow(t, q, params=FunctionalParams(significance=0.0))
    assert forced.ok and max(forced.correction_deg) < 0.3
    static, func = read(q), read(q, forced.correction)
    for k, truth in ((0, flex), (1, pron)):
        assert abs(rms(func[:, k] - truth) - rms(static[:, k] - truth)) < 0.1


@pytest.mark.parametrize("deg", [0.7, 1.5])
def test_small_misalignment_is_corrected_when_significant(deg: float) -> None:
    # Below the old fixed 1° floor too: the test is against the estimate's own uncertainty.
    t, r, _, pron = protocol(noise_deg=0.3, seed=5)
    c = Rotation.from_euler("y", deg, degrees=True)
    q = measured(r, c, c)
    res = estimate_elbow(t, q)
    assert res.ok, res.reason
    h = res.heading_fore
    assert h.z >= 3 and abs(h.value_deg + deg) < 2 * h.sigma_deg  # within its uncertainty
    static, func = read(q), read(q, res.correction)
    assert rms(func[:, 1] - pron) < 0.6 * rms(static[:, 1] - pron)


def test_corrections_from_perfect_axes_are_identity() -> None:
    z, y = np.array([0.0, 0, 1]), np.array([0.0, 1, 0])
    for kp, kd in (corrections(z, z), corrections(z, z, y)):
        np.testing.assert_allclose(kp, [1, 0, 0, 0], atol=1e-12)
        np.testing.assert_allclose(kd, [1, 0, 0, 0], atol=1e-12)


def _after_each_repetition(q: np.ndarray, t: np.ndarray, n: int = 6) -> list:
    """A calibrator fed up to just after the end of each flexion repetition (rest below 20°):
    (completed repetitions, the estimate) after each."""
    ends = [int(t.searchsorted(t[0] + int((2.0 + 3.0 * k + 2.9) * 1e9))) for k in range(n)]
    cal = FunctionalCalibrator()
    seen = []
    i = 0
    for e in ends:
        cal.push(t[i:e], q[i:e])
        i = e
        seen.append((cal.flexion.completed, cal.estimate()))
    return seen


def test_accepts_after_one_flexion_repetition() -> None:
    """The first repetition's significance takes the scatter between its rising and falling
    halves (two measurements of the axis): 3° is accepted at once, within its uncertainty."""
    t, r, *_ = protocol(n_pron=0, noise_deg=0.3, seed=2)
    c = Rotation.from_euler("y", 3, degrees=True)
    seen = _after_each_repetition(measured(r, c, c), t)
    assert seen[0][0] == 1 and all(res.ok for _, res in seen)
    first = seen[0][1].heading_fore
    assert np.isfinite(first.sigma_deg) and first.sigma_deg < 1.0
    assert first.z >= 3 and abs(first.value_deg + 3.0) < 2 * first.sigma_deg
    assert "0 repetition(s)" in estimate_elbow(t[:100], measured(r, c, c)[:100]).reason


def test_one_repetition_of_a_well_mounted_session_corrects_nothing() -> None:
    """0° mounting error: the first repetition's halves find nothing significant, nor do the
    later repetitions (the static frames stay)."""
    t, r, *_ = protocol(n_pron=0, noise_deg=0.3, seed=2)
    ident = Rotation.identity()
    for n, res in _after_each_repetition(measured(r, ident, ident), t):
        assert not res.ok and res.not_significant, (n, res.reason)


def test_refuses_a_forearm_turned_during_the_flexions() -> None:
    # Flexions done with the forearm pronated 5°: its flexion axis is turned, the upper arm's
    # is not; taking it would move the pronation zero by 5°.
    t, r, *_ = protocol(n_pron=0)
    r = r * Rotation.from_euler("y", 5, degrees=True)
    res = estimate_elbow(t, from_rotation(r))
    assert not res.ok and "apart" in res.reason and not res.not_significant


def test_refuses_too_little_movement() -> None:
    t, r, *_ = protocol(n_flex=0, n_pron=1)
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
    assert not res.ok and res.correction is None
    assert res.reason.startswith("flexion (forearm): no dominant axis")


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
    assert (cal.flexion.completed, cal.pronation.completed) == (6, 8)
    np.testing.assert_allclose(got.k_prox, ref.k_prox, atol=1e-9)
    np.testing.assert_allclose(got.k_dist, ref.k_dist, atol=1e-9)


@pytest.mark.parametrize("arm", ["right", "left"])
def test_simulated_session_ideal_orientations(arm: str) -> None:
    from services.simulator.core import simulate_session

    s = simulate_session(arm=arm, misalign_deg=5.0, seed=3, noise=0.0)
    # Ideal sensor orientations; static calibration as fusion's (eq. 10): every frame = the
    # forearm's nominal frame in the calibration pose with its tilt removed (gravity), so the
    # forearm mount's error about the vertical is left in both frames.
    sens = [to_rotation(s.sensor_quat[i]) for i in range(2)]
    nominal = Rotation.from_euler("XYZ", s.mount_nominal_deg, degrees=True)
    k0 = int(np.searchsorted(s.t_s, 3.0))
    ref = sens[1][k0] * nominal[1].inv()
    y = ref.apply([0.0, 1.0, 0.0])
    axis = np.cross(y, [0.0, 0.0, 1.0])
    body = Rotation.from_rotvec(
        axis / np.linalg.norm(axis) * np.arctan2(np.linalg.norm(axis), y[2])
    )
    body = body * ref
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
    assert res.stage == "flexion" and "not significant" in res.refine_reason  # no tilt left


def test_pipeline_learns_only_from_calibrated_frames_and_applies_the_estimate() -> None:
    from schemas.batches import FLAG_CALIBRATED, SEGMENT
    from services.kinematics.pipeline import APPLY_DELAY_NS, BedKinematics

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
    assert bed.try_functional() == []
    assert "flexion movement" in bed.joints["right_elbow"].last_reason
    t0 = int(t[-1]) + 10**9
    feed(bed, FLAG_CALIBRATED, t0)
    (cal,) = bed.try_functional()
    js = bed.joints["right_elbow"]
    f = js.functional
    last_rep_end = max(r.t_end_ns for reps in (f.flexion.done, f.pronation.done) for r in reps)
    # It applies from half a second after the last repetition it learnt from (data time).
    assert cal.method == "functional" and cal.ok
    assert cal.t_ns == last_rep_end + APPLY_DELAY_NS
    assert bed.try_functional() == []  # unchanged: not published again
    out = feed(bed, FLAG_CALIBRATED, 2 * t0)  # the correction now applies
    np.testing.assert_allclose(np.rad2deg(out["angles"][:, 0]), flex, atol=1e-6)
    np.testing.assert_allclose(np.rad2deg(out["angles"][:, 1]), pron, atol=1e-6)
    feed(bed, 0, 3 * t0)  # the calibration was dropped upstream: the estimate goes
    assert bed.joints["right_elbow"].result is None


def test_engine_publishes_the_early_estimate_at_once_and_refusals_only_at_debug(caplog) -> None:
    import logging

    from schemas import keys
    from schemas.batches import FLAG_CALIBRATED, SEGMENT
    from schemas.messages import Calibration, from_bytes
    from services.kinematics.engine import Engine
    from services.kinematics.pipeline import APPLY_DELAY_NS
    from services.kinematics.settings import KinematicsSettings
    from tests.bundles_support import bundle

    t, r, *_ = protocol(n_pron=0)
    c = Rotation.from_euler("y", 4, degrees=True)
    q = measured(r, c, c)
    # The periodic attempt is far away: only a completed repetition triggers one.
    eng = Engine(KinematicsSettings(site="s"))
    cals: list[tuple[int, Calibration]] = []
    caplog.set_level(logging.DEBUG, logger="kinestream.kinematics")
    for batches in hinge_segment_feed(
        t, q, proximal="right_upper_arm", distal="right_forearm", flags=FLAG_CALIBRATED
    ):
        now = int(batches[0][1]["t_ns"][-1])
        eng.on_segments(bundle((SEGMENT, "b", name, x) for name, x in batches), now_ns=now)
        for key, payload in eng.tick(now_ns=now) + eng.derive_all():
            if key == keys.bed_calibration("s", "b"):
                cals.append((now, from_bytes(Calibration, payload)))
    # Published once, while the first flexion still rises (2 s rest, then 3 s per flexion,
    # so its top at 3.5 s): its 20° checkpoint, digested (0.5 s at most); applied from half a
    # second after that checkpoint (data time).
    ((when, cal),) = cals
    assert cal.ok and cal.method == "functional"
    assert 2.0e9 < when - t[0] <= 3.5e9
    assert when <= cal.t_ns <= when + APPLY_DELAY_NS
    refused = [x for x in caplog.records if "refused" in x.getMessage()]
    assert all(x.levelno == logging.DEBUG for x in refused)  # (none before the first flexion)
    infos = [x for x in caplog.records if x.levelno >= logging.INFO]
    assert [x.getMessage() for x in infos] == ["bed b: functional calibration accepted"]


def test_pipeline_withdraws_an_estimate_more_movement_does_not_support() -> None:
    # The first three flexions see a 0.8° heading error, the next twelve none: early on the
    # correction is significant, pooled over all fifteen it is not.
    t, r, *_ = protocol(n_flex=15, n_pron=0)
    c = Rotation.from_euler("y", 0.8, degrees=True)
    early = t - t[0] < 11e9
    q = np.where(early[:, None], measured(r, c, c), from_rotation(r))
    bed, cals = live_functional_messages(t, q, proximal="right_upper_arm", distal="right_forearm")
    assert [c.ok for c in cals] == [True, False]
    assert "not significant" in cals[1].reason
    assert bed.joints["right_elbow"].result is None  # the static frames again


def test_one_odd_repetition_is_left_out_many_refuse() -> None:
    t, r, _, pron = protocol(n_pron=0)
    c = Rotation.from_euler("y", 3, degrees=True)
    odd = Rotation.from_euler("x", 5, degrees=True)  # that flexion about an axis 5° off

    def with_odd(reps: list[int]) -> np.ndarray:
        rep = ((t - t[0]) * 1e-9 - 2.0) // 3.0  # repetition index of each sample (3 s each)
        m = np.isin(rep, reps)[:, None]
        return measured(
            Rotation.from_quat(np.where(m, (odd.inv() * r * odd).as_quat(), r.as_quat())), c, c
        )

    res = estimate_elbow(t, with_odd([1]))
    assert res.ok and res.flexion.outliers == 1 and res.flexion.reps == 5
    got = read(with_odd([1]), res.correction)
    ok = ~np.isin(((t - t[0]) * 1e-9 - 2.0) // 3.0, [1])
    np.testing.assert_allclose(got[ok, 1], pron[ok], atol=1e-6)  # the others, exactly
    res = estimate_elbow(t, with_odd([1, 3, 4]))
    assert not res.ok and "not repeatable" in res.reason


PROGRESSIVE = FunctionalParams(progressive_range_deg=20.0, progressive_step_deg=10.0)


def _progressive_run(t: np.ndarray, q: np.ndarray, *, chunk: int = 6) -> list:
    """A calibrator with the rising estimate fed `chunk` samples at a time, estimated whenever
    it has news (as the engine does): (evidence time s, completed repetitions, result)."""
    cal = FunctionalCalibrator(params=PROGRESSIVE)
    out = []
    for i in range(0, len(t), chunk):
        cal.push(t[i : i + chunk], q[i : i + chunk])
        if cal.has_news:
            res = cal.estimate()
            out.append(((cal.evidence_ns - t[0]) * 1e-9, cal.flexion.completed, res))
    return out


def test_the_first_flexion_is_estimated_while_it_rises() -> None:
    """4° about the long axes: accepted at a checkpoint of the first flexion's rise (2 s rest,
    then 0 -> 120° over 1.5 s), before the repetition is complete, within 0.5° (0.05° noise
    per sample, about what fusion's relative orientation has); the completed repetition
    confirms it."""
    t, r, flex, pron = protocol(n_pron=0, noise_deg=0.05, seed=2)
    c = Rotation.from_euler("y", 4, degrees=True)
    q = measured(r, c, c)
    seen = _progressive_run(t, q)
    when, done, first = next(x for x in seen if x[2].ok)
    assert done == 0 and 2.4 <= when < 3.5  # rising: 20° above the rest at 2.4 s, peak at 3.5
    at = int(np.searchsorted(t, t[0] + int(when * 1e9)))
    assert 19.9 <= flex[at] < 120.0
    h, hu = first.heading_fore, first.heading_upper
    assert h.z >= 3 and hu.z >= 3 and h.sigma_deg < 1.0
    assert abs(h.value_deg + 4.0) < 0.5 and abs(hu.value_deg + 4.0) < 0.5
    static, func = read(q), read(q, first.correction)
    assert rms(func[:, 1] - pron) < 0.3 * rms(static[:, 1] - pron)
    after = [res for _, n, res in seen if n >= 1]
    assert after and all(res.ok for res in after)
    # The same estimates at the same data times whatever the batches (every checkpoint is
    # estimated in order until one is accepted).
    for chunk in (1, 17):
        other = _progressive_run(t, q, chunk=chunk)
        assert [(w, n, x.ok) for w, n, x in other] == [(w, n, x.ok) for w, n, x in seen]
        for (*_, x), (*_, y) in zip(other, seen, strict=True):
            np.testing.assert_allclose(x.k_dist, y.k_dist, atol=1e-12)


def test_a_rise_that_is_no_repetition_is_withdrawn() -> None:
    """A flexion to 50° and back (less than the 60° a repetition needs): what its rise gave
    is withdrawn when it ends (not_significant: the pipeline goes back to the static frames)."""
    t = (np.arange(0, 6.0, 1 / RATE) * 1e9).astype(np.int64)
    ts = t * 1e-9
    flex = np.where((ts > 2) & (ts < 5), 25.0 * (1 - np.cos(2 * np.pi * (ts - 2) / 3.0)), 0.0)
    r = Rotation.from_euler("ZXY", np.deg2rad(np.column_stack([flex, 0 * flex, 0 * flex])))
    c = Rotation.from_euler("y", 4, degrees=True)
    seen = _progressive_run(t, measured(r, c, c))
    oks = [res.ok for _, _, res in seen]
    assert True in oks  # accepted while rising (20°, 30°, 40° above the rest) ...
    when, done, last = seen[-1]
    assert done == 0 and not last.ok and last.not_significant  # ... withdrawn at the end
    assert 4.2 < when < 4.5  # its data time: the excursion fell below 20° at 4.35 s
    assert "0 repetition(s)" in last.reason


@pytest.mark.parametrize(("noise_deg", "seed"), [(0.05, 2), (0.3, 2), (0.05, 7), (0.3, 7)])
def test_the_rising_estimate_of_a_well_mounted_session_corrects_nothing(
    noise_deg: float, seed: int
) -> None:
    t, r, *_ = protocol(n_pron=0, noise_deg=noise_deg, seed=seed)
    ident = Rotation.identity()
    seen = _progressive_run(t, measured(r, ident, ident))
    assert seen and not any(res.ok for _, _, res in seen)
    assert any(n == 0 for _, n, _ in seen)  # the first rise's checkpoints were estimated


def test_the_rising_estimate_refuses_a_movement_without_a_dominant_axis() -> None:
    # Random rotations whose reading crosses the checkpoints: never accepted.
    rng = np.random.default_rng(1)
    rv = np.cumsum(np.deg2rad(3.0) * rng.standard_normal((3000, 3)), axis=0)
    t = (np.arange(3000) / RATE * 1e9).astype(np.int64)
    seen = _progressive_run(t, from_rotation(Rotation.from_rotvec(rv)))
    assert not any(res.ok for _, _, res in seen)


def test_the_one_shot_estimate_uses_completed_repetitions_only() -> None:
    # A recording that ends while the first flexion still rises: nothing to estimate from.
    t, r, *_ = protocol(n_pron=0, noise_deg=0.3, seed=2)
    c = Rotation.from_euler("y", 4, degrees=True)
    end = int(np.searchsorted(t, t[0] + int(3.2e9)))
    res = estimate_elbow(t[:end], measured(r, c, c)[:end], params=PROGRESSIVE)
    assert not res.ok and "0 repetition(s)" in res.reason


def test_no_checkpoints_in_an_excursion_too_long_for_a_repetition() -> None:
    """A rise over 20 s (20° -> 100°, a held posture, no repetition): checkpoints only in
    its first 10 s (`max_rep_s`), and nothing kept of it after (bounded)."""
    t = (np.arange(0, 25.0, 1 / RATE) * 1e9).astype(np.int64)
    ts = t * 1e-9
    flex = np.clip(4.0 * (ts - 1.0), 0.0, 100.0) + 2.0 * np.sin(2 * np.pi * 1.5 * ts) * (ts > 1)
    r = Rotation.from_euler("ZXY", np.deg2rad(np.column_stack([flex, 0 * flex, 0 * flex])))
    c = Rotation.from_euler("y", 4, degrees=True)
    seen = _progressive_run(t, measured(r, c, c))
    opened = ts[np.argmax(flex > 20.0)]
    assert seen and max(w for w, _, _ in seen) <= opened + 10.0
    cal = FunctionalCalibrator(params=PROGRESSIVE)
    cal.push(t, measured(r, c, c))
    assert cal.flexion.open and not cal.flexion.rising(int(t[-1]))
    kept = sum(len(u) for inc in cal.flexion._incs for u in inc)
    assert kept < 10.0 / PROGRESSIVE.lag_s * 2  # the first 10 s of increments at most


def test_pipeline_applies_a_rising_estimate_and_withdraws_it() -> None:
    """Through the live pipeline (the rising estimate on): a knee curl to 50° and back (no
    repetition) with 4° about the long axes is corrected while it rises, then withdrawn (the
    static frames again); a full curl afterwards is accepted again."""
    from schemas.batches import FLAG_CALIBRATED
    from services.kinematics.pipeline import BedKinematics, Params

    t = (np.arange(0, 12.0, 1 / RATE) * 1e9).astype(np.int64)
    ts = t * 1e-9
    bump = 25.0 * (1 - np.cos(2 * np.pi * (ts - 2) / 3.0)) * ((ts > 2) & (ts < 5))
    curl = 45.0 * (1 - np.cos(2 * np.pi * (ts - 7) / 3.0)) * ((ts > 7) & (ts < 10))
    flex = -(bump + curl)  # the knee's flexion turns the shank negative about Z
    r = Rotation.from_euler("ZXY", np.deg2rad(np.column_stack([flex, 0 * flex, 0 * flex])))
    c = Rotation.from_euler("y", 4, degrees=True)
    bed = BedKinematics(site="s", bed="b", params=Params(functional_params=PROGRESSIVE))
    cals, corrected_at = [], []
    for batches in hinge_segment_feed(
        t, measured(r, c, c), proximal="right_thigh", distal="right_shank", flags=FLAG_CALIBRATED
    ):
        for name, x in batches:
            bed.push(name, x, now_ns=0)
        bed.process(now_ns=0)
        cals += bed.try_functional(news_only=True)
        corrected_at.append(bed.joints["right_knee"].result is not None)
    assert [x.ok for x in cals] == [True, False, True]
    assert "0 repetition(s)" in cals[1].reason
    js = bed.joints["right_knee"]
    assert js.result is not None and abs(js.result.heading_fore.value_deg + 4.0) < 0.5
    assert True in corrected_at[: int(4.0 * RATE / 6)]  # applied during the first bump
