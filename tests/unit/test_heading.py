"""The joint-constraint heading (services/kinematics/heading.py) on synthetic segments: an elbow
(flexion about the upper arm's Z, pronation about the forearm's Y) and a knee, the distal
segment's heading off by a known δ(t) that drifts in time; the estimate recovers it."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.quat import from_rotation, qconj, qmul, to_rotation
from services.kinematics.heading import (
    HeadingError,
    constraint_terms,
    correct_heading,
    estimate_heading,
)

RATE_HZ = 60.0
MOVE_S = 10.0  # the first 10 s are the calibration pose (arm hanging): δ not observable
LIVE_RMS_DEG, LIVE_MAX_DEG = 0.25, 0.8  # the live filter (measured 0.15°, 0.54°)


def _z(angle: np.ndarray) -> Rotation:
    return Rotation.from_euler("z", np.asarray(angle)[:, None])


def hinge_session(
    *, seed: int = 0, pronation: bool = True, abduction_deg: float = 10.0, noise_deg: float = 0.2
):
    """(t_ns, q_prox, q_dist with the heading error, true δ (rad), true q_dist) over 120 s."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 120.0, 1.0 / RATE_HZ)
    moving = t > MOVE_S
    flex = np.deg2rad(60.0) * (1 - np.cos(2 * np.pi * t / 5.0)) * moving
    pron = np.deg2rad(40.0) * np.sin(2 * np.pi * t / 7.0) * moving * pronation
    # The proximal segment: the body frame (X anterior = north, Y up, Z right = east) turned
    # to a facing direction with a slow sway, some abduction (about X) and shoulder flexion.
    body = Rotation.from_matrix(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    abd = np.deg2rad(abduction_deg) * np.sin(2 * np.pi * t / 11) * moving
    prox = (
        _z(np.deg2rad(30.0) + 0.1 * np.sin(t / 3.0))
        * body
        * Rotation.from_euler("x", abd[:, None])
        * _z(np.deg2rad(abduction_deg) * np.sin(t / 4.0) * moving)
    )
    dist = prox * Rotation.from_euler("ZXY", np.column_stack([flex, 0 * t, pron]))
    # δ: 0 at the start (the calibration aligned the frames), a drift plus a slow swing.
    delta = np.deg2rad(0.08) * t + np.deg2rad(3.0) * np.sin(2 * np.pi * t / 80.0)
    noise = Rotation.from_rotvec(np.deg2rad(noise_deg) * rng.standard_normal((len(t), 3)))
    measured = _z(-delta) * dist * noise  # Rz(δ) ⊗ measured = the truth
    t_ns = (t * 1e9).astype(np.int64)
    return t_ns, from_rotation(prox), from_rotation(measured), delta, from_rotation(dist)


def _err_deg(est: np.ndarray, truth: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    """Estimate minus truth (deg) from 2 s after the movement starts (before it, nothing
    tells δ: the estimate holds the anchor's 0 while the truth drifts)."""
    m = t_ns * 1e-9 > MOVE_S + 2.0
    return np.rad2deg(est - truth)[m]


@pytest.mark.parametrize("joint", ["elbow", "knee"])
def test_a_drifting_heading_offset_is_recovered(joint: str) -> None:
    t, qp, qd, delta, _ = hinge_session()
    res = estimate_heading(t, qp, qd, joint=joint)
    e = _err_deg(res.delta_rad, delta, t)
    assert np.rad2deg(delta[-1]) == pytest.approx(9.6, abs=0.05)  # the offset to recover
    assert np.sqrt(np.mean(e**2)) < 0.1  # measured 0.056°
    assert np.abs(e).max() < 0.3  # measured 0.18°
    # Hanging arm (first 10 s): no information; both axes horizontal: near 1.
    assert res.information[: int(MOVE_S * RATE_HZ) - 1].max() < 0.05
    assert res.information.max() > 0.9


def test_the_corrected_forearm_reads_the_true_pronation() -> None:
    t, qp, qd, _, q_true = hinge_session()
    res = estimate_heading(t, qp, qd, joint="elbow")
    pron = []
    for q in (qd, correct_heading(qd, res.delta_rad), q_true):
        rel = to_rotation(qmul(qconj(qp), q)).as_euler("ZXY", degrees=True)
        pron.append(rel[:, 2])
    m = t * 1e-9 > MOVE_S + 2.0
    before = np.sqrt(np.mean((pron[0] - pron[2])[m] ** 2))
    after = np.sqrt(np.mean((pron[1] - pron[2])[m] ** 2))
    assert before > 4.0  # the uncorrected heading error shows up in pronation
    assert after < 0.5


def test_the_pi_branch_is_not_taken_with_the_upper_arm_vertical() -> None:
    """A pure flexion with the upper arm hanging also satisfies the constraint at δ + π; the
    fit starts at 0 and stays on the right branch."""
    t, qp, qd, delta, _ = hinge_session(pronation=False, abduction_deg=0.0, seed=1)
    a, _, c = constraint_terms(qp, correct_heading(qd, delta + np.pi), joint="elbow")
    assert np.abs(a + c).max() < 0.02  # the wrong branch fits (nearly) as well
    res = estimate_heading(t, qp, qd, joint="elbow")
    assert np.abs(_err_deg(res.delta_rad, delta, t)).max() < 0.3  # measured 0.17°


def test_an_unknown_joint_or_too_little_data_is_refused() -> None:
    t, qp, qd, _, _ = hinge_session()
    with pytest.raises(HeadingError, match="shoulder"):
        estimate_heading(t, qp, qd, joint="shoulder")
    with pytest.raises(HeadingError, match="at least 2"):
        estimate_heading(t[:1], qp[:1], qd[:1], joint="elbow")


def test_the_live_filter_follows_the_drift_causally() -> None:
    """LiveHeading, batches of 6 samples as kinematics gets them: after the movement starts it
    tracks δ (a causal filter: it lags the truth a little) and leaves the hanging arm at 0."""
    from services.kinematics.heading import LiveHeading

    t, qp, qd, delta, _ = hinge_session()
    h = LiveHeading("elbow")
    h.t_ns = int(t[0])  # δ = 0 at the calibration
    out = np.empty(len(t))
    for k in range(0, len(t), 6):
        h.update(t[k : k + 6], qp[k : k + 6], qd[k : k + 6])
        out[k : k + 6] = h.delta_rad
    e = _err_deg(out, delta, t)
    assert np.sqrt(np.mean(e**2)) < LIVE_RMS_DEG
    assert np.abs(e).max() < LIVE_MAX_DEG
    assert np.abs(np.rad2deg(out[: int(MOVE_S * RATE_HZ)])).max() < 0.05


def _ramp_lag_deg(params) -> float:
    """The live filter's largest error (deg) while δ ramps at 1°/s for 6 s (a disturbance
    coming in turns a 9D heading so) on the hinge session's movement, 6-sample batches."""
    from services.kinematics.heading import LiveHeading

    t, qp, _, _, q_true = hinge_session(noise_deg=0.1)
    ts = t * 1e-9
    delta = np.deg2rad(np.clip(ts - 40.0, 0.0, 6.0))
    qd = from_rotation(_z(-delta) * to_rotation(q_true))
    h = LiveHeading("elbow", params=params)
    h.t_ns = int(t[0])
    out = np.empty(len(t))
    for k in range(0, len(t), 6):
        h.update(t[k : k + 6], qp[k : k + 6], qd[k : k + 6])
        out[k : k + 6] = h.delta_rad
    m = (ts > 40.0) & (ts < 50.0)
    return float(np.abs(np.rad2deg(out - delta)[m]).max())


def test_the_live_filter_follows_a_heading_that_turns_steadily() -> None:
    """δ's rate is part of the live state: a steady turn is followed without the lag of a
    random walk (the filter before: δ alone, 0.4°/√s)."""
    from services.kinematics.heading import LiveHeadingParams

    new = _ramp_lag_deg(LiveHeadingParams())
    old = _ramp_lag_deg(
        LiveHeadingParams(walk_deg_sqrt_s=0.4, rate_walk_deg_s=0.0, start_rate_deg_s=0.0)
    )
    assert old > 1.5  # measured 1.95°
    assert new < 1.0  # measured 0.72°
