"""Static-pose calibration (paper eq. 1-13): hand-computed cases, stillness, refusals."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.batches import IMU
from schemas.quat import from_rotation, to_rotation
from services.fusion.assignment import mount_quat
from services.fusion.calibration import (
    SensorWindow,
    Thresholds,
    body_frame,
    calibrate_bed,
    calibration_matrix,
    nominal_means,
    triad_basis,
    triad_mount,
)
from services.fusion.filters import FilterBank

G_E = np.array([0.0, 0.0, 9.81])  # specific force at rest, ENU
B_E = np.array([0.0, 25.0, -40.0])  # Earth field, ENU, µT
# Body frame facing north: X = north, Y = up, Z = X x Y = east (columns in ENU).
R_EB = Rotation.from_matrix([[0, 0, 1], [1, 0, 0], [0, 1, 0]])
UPPER, FORE = mount_quat([0, 0, 90]), mount_quat([180, 0, 90])  # nominal R_i (Table 2 role)


def still_window(r_es: Rotation, mount: np.ndarray, segment: str, sensor: int, n: int = 100):
    """A perfectly still sensor with orientation r_es: exact acc/mag, constant quaternion."""
    return SensorWindow(
        unit="u",
        sensor=sensor,
        segment=segment,
        mount=mount,
        t_ns=np.arange(n, dtype=np.int64) * 20_000_000,
        quat=np.tile(from_rotation(r_es), (n, 1)),
        acc=np.tile(r_es.inv().apply(G_E), (n, 1)),
        gyr=np.zeros((n, 3)),
        mag=np.tile(r_es.inv().apply(B_E), (n, 1)),
        bias=np.zeros((n, 3)),
        period_s=0.02,
    )


def deg(a, b) -> float:
    """Angle between two rotations given as w x y z quaternions (sign-free), degrees."""
    return float(
        np.degrees((to_rotation(np.asarray(a)).inv() * to_rotation(np.asarray(b))).magnitude())
    )


def calibrate(windows, **kw):
    end = int(windows[0].t_ns[-1]) if windows[0] is not None else 2_000_000_000
    return calibrate_bed(
        windows,
        [w.name if w is not None else "right_upper_arm (u/0)" for w in windows],
        reference="right_forearm",
        start_ns=0,
        end_ns=end,
        **kw,
    )


# --- hand-computed cases -----------------------------------------------------------------------
def test_triad_basis_is_up_west_south() -> None:
    # Eq. 6-9 in a frame with z up: v1 = up, v2 = up x b = west, v3 = v1 x v2 = south.
    b = triad_basis(np.array([0.0, 0.0, 9.81]), np.array([0.0, 25.0, -40.0]))
    assert np.allclose(b, [[0, 0, 1], [-1, 0, 0], [0, -1, 0]])


def test_m_matrix_of_a_sensor_turned_about_the_vertical() -> None:
    # Upper-arm sensor's nominal segment frame turned 30° about the vertical (body Y) relative
    # to the forearm's: B_1 = B_2 Ry(30°), so M_1 = B_1⁻¹ B_2 = Ry(30°)ᵀ; M_2 = I.
    turn = Rotation.from_euler("y", 30, degrees=True)
    res = calibrate(
        [
            still_window(R_EB * turn * to_rotation(UPPER), UPPER, "right_upper_arm", 0),
            still_window(R_EB * to_rotation(FORE), FORE, "right_forearm", 1),
        ]
    )
    assert res.ok, res.reason
    upper, fore = res.sensors
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    assert np.allclose(upper.m_matrix, [[c, 0, -s], [0, 1, 0], [s, 0, c]], atol=1e-12)
    assert np.allclose(fore.m_matrix, np.eye(3), atol=1e-12)
    # In the nominal segment frames: a (eq. 4) along +Y (up), b (eq. 5) north and down.
    assert np.allclose(fore.acc_mean, [0, 9.81, 0], atol=1e-9)
    assert np.allclose(fore.mag_mean, [25, -40, 0], atol=1e-9)
    # Applied sensor-to-segment rotations: the true mounts relative to B.
    assert deg(upper.sensor_to_segment, from_rotation(turn * to_rotation(UPPER))) < 1e-6
    assert deg(fore.sensor_to_segment, FORE) < 1e-6
    assert upper.correction_deg == pytest.approx(30.0)
    assert fore.correction_deg == pytest.approx(0.0, abs=1e-6)
    assert res.reference == "right_forearm"


def test_reference_tilt_is_removed_and_the_heading_kept() -> None:
    # The forearm leans 12° forward (about body Z); the body still faces north.
    lean = Rotation.from_euler("z", 12, degrees=True)
    r_ea = R_EB * lean
    q_eb, tilt = body_frame(from_rotation(r_ea))
    assert tilt == pytest.approx(12.0)
    assert np.allclose(to_rotation(q_eb).as_matrix(), R_EB.as_matrix(), atol=1e-12)
    res = calibrate(
        [
            still_window(R_EB * to_rotation(UPPER), UPPER, "right_upper_arm", 0),
            still_window(r_ea * to_rotation(FORE), FORE, "right_forearm", 1),
        ]
    )
    assert res.ok
    fore = res.sensors[1]
    assert fore.correction_deg == pytest.approx(12.0)
    # Every segment frame equals B at the calibration instant.
    for w, sc in zip(
        [R_EB * to_rotation(UPPER), r_ea * to_rotation(FORE)], res.sensors, strict=True
    ):
        seg = w * to_rotation(np.array(sc.sensor_to_segment)).inv()
        assert np.degrees((seg.inv() * R_EB).magnitude()) < 1e-9


def test_paper_triad_rotation_equals_the_applied_one_for_exact_data() -> None:
    rng = np.random.default_rng(2)
    heading = Rotation.from_euler("z", 73, degrees=True)  # facing 73° off north
    mis = [Rotation.from_rotvec(rng.normal(size=3) * 0.08) for _ in range(2)]
    w = [
        still_window(heading * R_EB * mis[0] * to_rotation(UPPER), UPPER, "right_upper_arm", 0),
        still_window(heading * R_EB * mis[1] * to_rotation(FORE), FORE, "right_forearm", 1),
    ]
    res = calibrate(w)
    b_ref = triad_basis(*nominal_means(w[1].acc, w[1].mag, FORE))
    for win, sc in zip(w, res.sensors, strict=True):
        b = triad_basis(*nominal_means(win.acc, win.mag, win.mount))
        assert np.allclose(calibration_matrix(b, b_ref), sc.m_matrix)
        paper = triad_mount(b, b_ref, win.mount)
        diff = (to_rotation(paper).inv() * to_rotation(np.array(sc.sensor_to_segment))).magnitude()
        assert np.degrees(diff) < 1e-6


# --- on the simulator: fused vs TRIAD, stillness ---------------------------------------------
@pytest.fixture(scope="module")
def fused():
    """The simulator's session through the filter bank: per-sensor arrays over true time."""
    from services.simulator.core import simulate_session

    sim = simulate_session(seed=5, duration_s=14.0, static_s=6.0)
    bank = FilterBank()
    out = {}
    for s in (0, 1):
        x = IMU.empty(sim.n)
        x["t_us"], x["seq"] = sim.t_us, np.arange(sim.n)
        x["t_host_ns"] = (sim.t_s * 1e9).astype(np.int64)
        x["acc"], x["gyr"], x["mag"] = sim.acc[s], sim.gyr[s], sim.mag[s]
        o = bank.push("u", s, IMU, x) + bank.flush("u", s)
        cat = {k: np.concatenate([getattr(p, k) for p in o]) for k in ("t_us", "quat", "bias")}
        cat.update({k: np.asarray(x[k]) for k in ("acc", "gyr", "mag")})
        cat["t_ns"] = (sim.t_s[np.searchsorted(sim.t_us, cat["t_us"])] * 1e9).astype(np.int64)
        out[s] = cat
    return sim, out


def window_of(fused, s: int, t0: float, t1: float, *, drop=None) -> SensorWindow:
    sim, out = fused
    d = out[s]
    m = (d["t_ns"] >= t0 * 1e9) & (d["t_ns"] <= t1 * 1e9)
    if drop is not None:
        m &= ~((d["t_ns"] >= drop[0] * 1e9) & (d["t_ns"] <= drop[1] * 1e9))
    seg = sim.segments[s]
    mount = mount_quat(sim.mount_nominal_deg[s])
    return SensorWindow(
        "u", s, seg, mount, d["t_ns"][m], d["quat"][m], d["acc"][m], d["gyr"][m],
        d["mag"][m], d["bias"][m], 1 / sim.rate_hz,
    )  # fmt: skip


def calibrate_sim(fused, t0, t1, **kw):
    sim, _ = fused
    ws = [window_of(fused, s, t0, t1, **kw) for s in (0, 1)]
    return calibrate_bed(
        ws, [w.name for w in ws], reference=sim.segments[1],
        start_ns=int(t0 * 1e9), end_ns=int(t1 * 1e9),
    )  # fmt: skip


def test_still_pose_is_accepted_and_fused_agrees_with_triad(fused) -> None:
    sim, _ = fused
    res = calibrate_sim(fused, 2.0, 4.0)
    assert res.ok, res.reason
    ws = [window_of(fused, s, 2.0, 4.0) for s in (0, 1)]
    b_ref = triad_basis(*nominal_means(ws[1].acc, ws[1].mag, ws[1].mount))
    residual = []
    for w, sc, true in zip(ws, res.sensors, sim.mount_true, strict=True):
        paper = triad_mount(triad_basis(*nominal_means(w.acc, w.mag, w.mount)), b_ref, w.mount)
        assert deg(paper, sc.sensor_to_segment) < 1.5
        assert 0.2 < sc.correction_deg < 4.5  # at most the 3° misalignment, plus noise
        assert sc.gyr_norm_max < 0.1 and sc.acc_std_max < 0.1
        residual.append(to_rotation(np.array(sc.sensor_to_segment)) * to_rotation(true).inv())
    # Against the true mounts, what remains is one common turn about the vertical: the static
    # pose cannot tell the reference's heading misalignment from the patient's facing.
    d0, d1 = residual
    assert np.degrees((d0.inv() * d1).magnitude()) < 1.0
    y = d0.apply([0.0, 1.0, 0.0])
    assert np.degrees(np.arccos(np.clip(y[1], -1, 1))) < 1.0


def test_moving_is_refused_with_the_reason(fused) -> None:
    sim, _ = fused
    moving = sim.t_s[np.flatnonzero(sim.phase != "static")[0]] + 1.0
    res = calibrate_sim(fused, moving, moving + 2.0)
    assert not res.ok and res.reason.startswith("moved:")
    assert sim.segments[1] in res.reason and "°/s" in res.reason
    assert res.sensors == [] and res.applied == {}


def test_missing_sensor_and_gaps_are_refused(fused) -> None:
    sim, _ = fused
    w = [window_of(fused, 0, 2.0, 4.0), None]
    res = calibrate_bed(
        w, ["a", f"{sim.segments[1]} (u/1)"], reference=sim.segments[1],
        start_ns=int(2e9), end_ns=int(4e9),
    )  # fmt: skip
    assert not res.ok and res.reason.startswith("sensor missing:") and sim.segments[1] in res.reason
    res = calibrate_sim(fused, 2.0, 4.0, drop=(2.8, 3.3))
    assert not res.ok and res.reason.startswith("gaps:") and "0.5" in res.reason
    # A single lost sample is no gap.
    assert calibrate_sim(fused, 2.0, 4.0, drop=(3.0, 3.01)).ok


def test_wrong_mount_for_the_reference_is_refused() -> None:
    upside = Rotation.from_euler("x", 90, degrees=True)  # mount_deg off by 90°
    res = calibrate(
        [
            still_window(R_EB * to_rotation(UPPER), UPPER, "right_upper_arm", 0),
            still_window(R_EB * upside * to_rotation(FORE), FORE, "right_forearm", 1),
        ],
        th=Thresholds(max_tilt_deg=45.0),
    )
    assert not res.ok and res.reason.startswith("pose:") and "90°" in res.reason
