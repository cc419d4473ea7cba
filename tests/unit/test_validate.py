"""Validation core: optical reference angles, time alignment, agreement metrics, pipeline."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.joints import motion_title
from schemas.quat import from_rotation
from services.simulator.core import SimSession, simulate_session
from services.validate.align import align, coarse_lag, resample
from services.validate.core import infer_side, resolve_rigid_bodies, validate_arrays
from services.validate.errors import ValidateError
from services.validate.metrics import agreement, format_table, rmse
from services.validate.motive import MotiveTake, RigidBody
from services.validate.reference import reference_angles

MOTIVE_HZ = 120.0
# Body frame (X facing, Y up, Z right) in the Motive world (Y up), written out by hand so the
# test does not reuse the code under test: facing +Z puts the right side at -X.
R_WB = {
    "+z": np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]),
    "-x": np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]),
}


def _r_eb(heading_deg: float) -> Rotation:
    h = np.radians(heading_deg)
    x, up = np.array([np.cos(h), np.sin(h), 0.0]), np.array([0.0, 0.0, 1.0])
    return Rotation.from_matrix(np.column_stack([x, up, np.cross(x, up)]))


def motive_take(
    s: SimSession,
    *,
    t0_s: float,
    facing: str = "+z",
    noise_deg: float = 0.05,
    seed: int = 0,
    extra_s: float = 1.0,
) -> MotiveTake:
    """The optical view of a simulated session: Motive time = t_s + t0_s, 120 Hz, rigid bodies
    `u:upper_arm` / `u:forearm` with arbitrary (random) local frames and ~0.1° noise."""
    rng = np.random.default_rng(seed)
    tau = np.arange(0.0, s.t_s[-1] + t0_s + extra_s, 1.0 / MOTIVE_HZ)
    r_upper, r_fore = s.model.segment_rotations(tau - t0_s)
    r_we = Rotation.from_matrix(R_WB[facing]) * _r_eb(s.heading_deg).inv()
    bodies = {}
    for k, (seg, r_ea) in enumerate((("upper_arm", r_upper), ("forearm", r_fore))):
        local = Rotation.random(random_state=seed + 10 + k)  # rigid body frame in the segment
        noise = Rotation.from_rotvec(np.radians(noise_deg) * rng.standard_normal((len(tau), 3)))
        q = from_rotation(noise * r_we * r_ea * local)
        name = f"u:{seg}"
        bodies[name] = RigidBody(name, str(k), "", q, np.zeros((len(tau), 3)))
    return MotiveTake(
        path="sim.csv",
        format_version="1.21",
        metadata={},
        frame_rate_hz=MOTIVE_HZ,
        rotation_type="Quaternion",
        coordinate_space="Global",
        frame=np.arange(len(tau)),
        t_s=tau,
        rigid_bodies=bodies,
    )


@pytest.fixture(scope="module")
def right() -> SimSession:
    return simulate_session(arm="right", seed=11)


@pytest.fixture(scope="module")
def left() -> SimSession:
    return simulate_session(arm="left", seed=12)


def _ref(s: SimSession, take: MotiveTake, facing: str = "+z"):
    return reference_angles(
        t_s=take.t_s,
        proximal_quat=take.rigid_body("u:upper_arm").quat,
        distal_quat=take.rigid_body("u:forearm").quat,
        side=s.arm,
        facing=facing,
    )


@pytest.mark.parametrize(("arm", "facing"), [("right", "+z"), ("left", "-x")])
def test_reference_angles_equal_the_truth(right, left, arm, facing):
    s = right if arm == "right" else left
    t0 = 1.3
    take = motive_take(s, t0_s=t0, facing=facing)
    ref = _ref(s, take, facing)
    # The calibration pose is the initial static window (Motive time t0 .. t0 + 5 s).
    assert ref.calib_window_s[0] < t0 + 5.0
    assert ref.calib_window_s[1] - ref.calib_window_s[0] >= 1.0
    for col, truth in s.angles.items():
        got = np.interp(s.t_s + t0, ref.t_s, ref.angles[col])
        err = got - truth
        assert np.sqrt(np.mean(err**2)) < 0.15, col
        assert np.abs(err).max() < 0.8, col
    # The angles really move: flexion to ~140°, pronation both ways.
    assert np.nanmax(ref.angles[f"{arm}_elbow_flexion_deg"]) > 130
    assert np.nanmin(ref.angles[f"{arm}_forearm_pronation_deg"]) < -60


def test_wrong_facing_gives_wrong_angles(right):
    take = motive_take(right, t0_s=0.5, facing="+z")
    ref = _ref(right, take, facing="-x")
    got = np.interp(right.t_s + 0.5, ref.t_s, ref.angles["right_elbow_flexion_deg"])
    assert rmse(got, right.angles["right_elbow_flexion_deg"]) > 10.0


def test_no_still_window_raises():
    t = np.arange(600) / MOTIVE_HZ
    q = from_rotation(Rotation.random(600, random_state=1))
    with pytest.raises(ValidateError, match="no still window"):
        reference_angles(t_s=t, proximal_quat=q, distal_quat=q, side="right")


def _imu_clock(s: SimSession, *, drift_ppm: float) -> np.ndarray:
    """IMU seconds of each truth sample on a clock running `drift_ppm` fast."""
    return s.t_s * (1.0 + drift_ppm * 1e-6)


@pytest.mark.parametrize(("t0", "drift_ppm"), [(1.234, 95.0), (0.31, -80.0)])
def test_alignment_recovers_lag_and_drift(right, t0, drift_ppm):
    take = motive_take(right, t0_s=t0)
    ref = _ref(right, take)
    cols = list(right.angles)
    rng = np.random.default_rng(5)
    imu = np.column_stack([right.angles[c] for c in cols]) + rng.normal(0, 0.5, (right.n, 2))
    t_imu = _imu_clock(right, drift_ppm=drift_ppm)
    al = align(t_imu, imu, ref.t_s, np.column_stack([ref.angles[c] for c in cols]))
    # Truth: motive = t_s + t0 = t_imu / (1 + drift) + t0.
    expect_ppm = (1.0 / (1.0 + drift_ppm * 1e-6) - 1.0) * 1e6
    assert al.coarse_lag_s == pytest.approx(t0, abs=0.03)
    assert al.offset_s == pytest.approx(t0, abs=0.002)
    assert al.drift_ppm == pytest.approx(expect_ppm, abs=10.0)
    assert al.window_used.sum() >= 5
    assert al.refined


def test_coarse_lag_when_the_imu_started_first():
    t = np.arange(0, 40, 1 / 60)
    x = 60 * np.exp(-((t - 12) ** 2) / 2) + 40 * np.exp(-((t - 25) ** 2) / 0.5)
    tr = np.arange(0, 30, 1 / 120)
    xr = np.interp(tr + 4.0, t, x)  # the optical take began 4 s after the IMU
    lag, corr = coarse_lag(t, x, tr, xr)
    assert lag == pytest.approx(-4.0, abs=0.02)
    assert corr > 0.9


def test_resample_is_nan_outside_and_across_gaps(right):
    al = align(
        right.t_s, right.angles["right_elbow_flexion_deg"], right.t_s + 2.0,
        right.angles["right_elbow_flexion_deg"], refine=False,
    )  # fmt: skip
    tr = np.arange(0.0, 30.0, 1 / MOTIVE_HZ)
    xr = np.sin(tr)
    xr[1200:1260] = np.nan  # a 0.5 s occlusion at 10-10.5 s
    ti = np.array([-3.0, 5.0 - al.offset_s, 10.2 - al.offset_s, 29.9 - al.offset_s, 40.0])
    got = resample(al, ti, tr, xr)
    assert np.isnan(got[0]) and np.isnan(got[2]) and np.isnan(got[4])
    np.testing.assert_allclose(got[[1, 3]], np.sin([5.0, 29.9]), atol=1e-3)


def test_rmse_of_a_signal_against_itself_plus_known_noise(right):
    x = np.tile(right.angles["right_elbow_flexion_deg"], 5)
    rng = np.random.default_rng(9)
    sigma = 1.5
    y = x + rng.normal(0.0, sigma, len(x))
    a = agreement(y, x, column="right_elbow_flexion_deg")
    assert a.n == len(x)
    assert a.rmse_deg == pytest.approx(sigma, rel=0.03)
    assert abs(a.bias_deg) < 0.05
    assert a.loa_high_deg == pytest.approx(1.96 * sigma, rel=0.05)
    assert a.loa_low_deg == pytest.approx(-1.96 * sigma, rel=0.05)
    assert a.r > 0.99
    assert a.motion == "Elbow flexion-extension"
    assert rmse(x + 3.0, x) == pytest.approx(3.0)
    z = x.copy()
    z[:100] = np.nan
    assert agreement(z, x, column="c").n == len(x) - 100
    assert np.isnan(rmse(np.full(3, np.nan), np.ones(3)))


def _perturbed(s: SimSession, *, seed: int = 2, static_s: float = 5.0) -> dict[str, np.ndarray]:
    """IMU-like angles: gain error, a slow drift, white noise; NaN before calibration."""
    rng = np.random.default_rng(seed)
    out = {}
    for k, (c, v) in enumerate(s.angles.items()):
        slow = 1.5 * np.sin(2 * np.pi * s.t_s / (19.0 + 7 * k)) + 0.8
        x = v * (1.0 + 0.02 * (k + 1)) + slow + rng.normal(0.0, 1.0, s.n)
        out[c] = np.where(s.t_s >= static_s, x, np.nan)
    return out


@pytest.mark.parametrize("arm", ["right", "left"])
def test_validate_arrays_rmse_matches_the_truth(right, left, arm):
    s = right if arm == "right" else left
    take = motive_take(s, t0_s=0.77, seed=3)
    imu = _perturbed(s)
    t_ns = 1_765_520_000_000_000_000 + np.round(_imu_clock(s, drift_ppm=60.0) * 1e9).astype(
        np.int64
    )
    arm_rb, fore_rb = resolve_rigid_bodies(take, units={f"{arm}_upper_arm": "u"}, side=arm)
    assert (arm_rb, fore_rb) == ("u:upper_arm", "u:forearm")
    res = validate_arrays(t_ns=t_ns, angles=imu, take=take, arm=arm_rb, forearm=fore_rb)
    assert res.side == arm
    for a in res.agreements:
        truth = rmse(imu[a.column], s.angles[a.column])
        assert a.rmse_deg == pytest.approx(truth, abs=0.1), a.column
        assert a.n > 0.9 * np.isfinite(imu[a.column]).sum()
    summary = json.loads(res.to_json())
    assert summary["agreement"][0]["column"] == f"{arm}_elbow_flexion_deg"
    assert summary["alignment"]["offset_s"] == pytest.approx(0.77, abs=0.01)


def test_format_table_and_titles():
    a = agreement(
        np.array([1.0, 2.0, 4.0]), np.array([0.0, 2.0, 3.0]), column="left_elbow_flexion_deg"
    )
    text = format_table([a])
    assert "Elbow flexion-extension" in text
    assert f"{a.rmse_deg:.2f}" in text and "0.82" in text  # sqrt(2/3)
    assert motion_title("right_forearm_pronation_deg", side=False) == "Forearm pronation-supination"
    assert (
        motion_title("right_shoulder_abduction_deg", side=False) == "Shoulder abduction-adduction"
    )


def test_side_and_rigid_body_resolution(right):
    take = motive_take(right, t0_s=0.0, extra_s=0.0)
    assert infer_side({"left_elbow_flexion_deg": 1, "left_forearm_pronation_deg": 1}) == "left"
    with pytest.raises(ValidateError, match="--side"):
        infer_side({})
    # Suffix match without units; explicit names win; unknown names list what exists.
    assert resolve_rigid_bodies(take) == ("u:upper_arm", "u:forearm")
    assert resolve_rigid_bodies(take, arm="u:forearm", forearm="u:upper_arm") == (
        "u:forearm",
        "u:upper_arm",
    )
    with pytest.raises(ValidateError, match="'u:upper_arm'"):
        resolve_rigid_bodies(take, arm="Rigid Body 9")
    bodies = dict(take.rigid_bodies)
    renamed = {
        "Rigid Body 1": bodies["u:upper_arm"],
        "Rigid Body 2": bodies["u:forearm"],
        "Rigid Body 3": bodies["u:forearm"],
    }
    take2 = MotiveTake(**{**take.__dict__, "rigid_bodies": renamed})
    assert resolve_rigid_bodies(take2) == ("Rigid Body 1", "Rigid Body 2")
    take3 = MotiveTake(**{**take.__dict__, "rigid_bodies": {"A": bodies["u:forearm"]}})
    with pytest.raises(ValidateError, match="--arm NAME --forearm NAME"):
        resolve_rigid_bodies(take3)
