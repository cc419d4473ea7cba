"""Static-pose calibration (paper section 2.2.3, eq. 1-13, Table 2; docs/calibration.md).

In the calibration pose (standing or seated, arms at the sides, palms facing the body, head
straight) every segment frame equals the body frame B: Y up, X the horizontal facing direction,
Z = X x Y to the right. The facing heading is taken from the reference sensor's nominal segment
frame (paper eq. 10: the forearm; else the bed's first sensor), its tilt removed (gravity
correction). Each sensor's sensor-to-segment rotation R_AS is then set so that its segment frame
equals B at the calibration instant:

    R_EB = G ⊗ R_ES,ref ⊗ R_ref⁻¹      (G: the smallest rotation bringing the reference
                                         segment's Y axis onto the vertical)
    R_AS,i = R_EB⁻¹ ⊗ R̄_ES,i            (R̄_ES,i: the fused orientation averaged over the window)

The paper's TRIAD quantities are computed as well and reported in the message: eq. 1-5 (means
of a and b in the nominal segment frame, R_i a_i), eq. 6-9 (basis B_i, rows v1, v2, v3), eq. 10
(M_i = B_i⁻¹ B_ref). The equivalent rotation from them is G' Mᵢᵀ R_i (see docs/calibration.md for
why the transpose); at rest it agrees with the applied one within the filter's accuracy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.messages import SensorCalibration
from schemas.quat import from_rotation, to_rotation


@dataclass(frozen=True)
class Thresholds:
    """Stillness and data-quality limits (documented in docs/calibration.md).

    gyr_rad_s: max |ω - bias| over the window, rad/s (0.1 rad/s = 5.7 °/s: a held pose
      trembles at < 2 °/s, a slow deliberate movement exceeds 10 °/s);
    acc_std: max per-axis standard deviation of the accelerometer, m/s² (sensor noise is
      ~0.02, a segment turning by 5° moves gravity by ~0.85 m/s² on an axis);
    spread_deg: max angle between any fused orientation in the window and the window mean;
    max_gap_s: longest hole allowed in a sensor's data within the window (incl. the ends);
    max_tilt_deg: the reference segment's Y axis must be this close to vertical;
    min_coverage: fraction of the expected samples present.
    """

    gyr_rad_s: float = 0.1
    acc_std: float = 0.15
    spread_deg: float = 3.0
    max_gap_s: float = 0.25
    max_tilt_deg: float = 45.0
    min_coverage: float = 0.8


@dataclass
class SensorWindow:
    """One sensor's data inside the calibration window.

    unit, sensor, segment: identity; mount: (4,) w x y z nominal R_AS (R_i, from mount_deg);
    t_ns: (M,) session ns; quat: (M, 4) fused (or device) orientation sensor -> ENU;
    acc: (M, 3) m/s²; gyr: (M, 3) rad/s; mag: (M, 3) µT (any unit for device data);
    bias: (M, 3) gyroscope bias estimate, rad/s; period_s: the sensor's sample period.
    """

    unit: str
    sensor: int
    segment: str
    mount: np.ndarray
    t_ns: np.ndarray
    quat: np.ndarray
    acc: np.ndarray
    gyr: np.ndarray
    mag: np.ndarray
    bias: np.ndarray
    period_s: float

    @property
    def name(self) -> str:
        return f"{self.segment} ({self.unit}/{self.sensor})"


@dataclass
class Stillness:
    gyr_norm_max: float  # rad/s
    acc_std_max: float  # m/s²
    spread_deg: float
    # The quality figure's evidence (kinematics.quality): rms angle from the mean orientation,
    # deg, and the angle between the vertical and the mean accelerometer reading rotated into
    # ENU by the fused orientations, deg (what filter tilt and gravity disagree on).
    spread_rms_deg: float = 0.0
    gravity_residual_deg: float = 0.0

    def margin(self, th: Thresholds) -> float:
        """The largest fraction of a stillness limit used (1 = at the limit)."""
        return max(
            self.gyr_norm_max / th.gyr_rad_s,
            self.acc_std_max / th.acc_std,
            self.spread_deg / th.spread_deg,
        )


@dataclass
class BedCalibration:
    """Result for one bed: ok, or refused with a reason; per-sensor results when ok."""

    ok: bool
    reason: str | None
    reference: str | None
    sensors: list[SensorCalibration]
    applied: dict[tuple[str, int], np.ndarray]  # (unit, sensor) -> (4,) R_AS to apply


# --- eq. 4-10 ----------------------------------------------------------------------------------
def nominal_means(
    acc: np.ndarray, mag: np.ndarray, mount: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 1, 3, 4, 5: mean acceleration and magnetic field in the nominal segment frame,
    a_ri = R_i a_i averaged over the window. acc, mag: (M, 3) sensor frame; mount: (4,) R_i."""
    r = to_rotation(mount)
    return r.apply(np.mean(acc, axis=0)), r.apply(np.mean(mag, axis=0))


def triad_basis(acc_mean: np.ndarray, mag_mean: np.ndarray) -> np.ndarray:
    """Eq. 6-9: B_i with rows v1 = a/|a| (up), v2 = v1 x b / |v1 x b| (west),
    v3 = v1 x v2 (south), in the frame the means are expressed in. (3, 3)."""
    v1 = np.asarray(acc_mean, dtype=np.float64)
    v1 = v1 / np.linalg.norm(v1)
    v2 = np.cross(v1, mag_mean)
    n2 = np.linalg.norm(v2)
    if n2 < 1e-9:
        raise ValueError("magnetic field parallel to gravity: no TRIAD basis")
    v2 = v2 / n2
    v3 = np.cross(v1, v2)
    return np.vstack([v1, v2, v3])


def calibration_matrix(basis: np.ndarray, basis_ref: np.ndarray) -> np.ndarray:
    """Eq. 10: M_i = B_i⁻¹ B_ref (identity for the reference itself). (3, 3)."""
    return np.linalg.inv(basis) @ basis_ref


def gravity_correction(y_axis: np.ndarray) -> tuple[Rotation, float]:
    """The smallest rotation (ENU) taking the direction `y_axis` (3,) onto the vertical
    (0, 0, 1), and its angle in degrees (the tilt it removes)."""
    y = np.asarray(y_axis, dtype=np.float64)
    y = y / np.linalg.norm(y)
    axis = np.cross(y, [0.0, 0.0, 1.0])
    s, c = float(np.linalg.norm(axis)), float(y[2])
    angle = float(np.arctan2(s, c))
    if s < 1e-12:
        # Already vertical, or upside down (then any horizontal axis will do).
        rot = Rotation.identity() if c > 0 else Rotation.from_rotvec([np.pi, 0.0, 0.0])
        return rot, float(np.degrees(angle))
    return Rotation.from_rotvec(axis / s * angle), float(np.degrees(angle))


def body_frame(q_ea_ref: np.ndarray) -> tuple[np.ndarray, float]:
    """R_EB from the reference's nominal segment orientation (4,) (segment -> ENU): its Y axis
    turned onto the vertical by the smallest rotation, heading kept. Returns (4,) wxyz and the
    tilt removed, degrees."""
    r = to_rotation(q_ea_ref)
    g, tilt = gravity_correction(r.apply([0.0, 1.0, 0.0]))
    return from_rotation(g * r), tilt


def triad_mount(basis: np.ndarray, basis_ref: np.ndarray, mount: np.ndarray) -> np.ndarray:
    """The paper's sensor-to-segment rotation from eq. 10-13 plus the reference's gravity
    correction: R_AS = G' Mᵢᵀ R_i, G' the smallest rotation taking B_ref's v1 (up, in the
    reference's nominal frame) onto the segment Y axis. Returns (4,) wxyz."""
    m = calibration_matrix(basis, basis_ref)
    up = basis_ref[0]
    # Smallest rotation Q (reference nominal coordinates) with Q e_y = up; G' = Qᵀ.
    y = np.array([0.0, 1.0, 0.0])
    axis = np.cross(y, up)
    s, c = np.linalg.norm(axis), float(np.dot(y, up))
    q = Rotation.identity() if s < 1e-12 else Rotation.from_rotvec(axis / s * np.arctan2(s, c))
    r = q.inv() * Rotation.from_matrix(m.T) * to_rotation(mount)
    return from_rotation(r)


# --- stillness and data quality ------------------------------------------------------------------
def stillness(w: SensorWindow) -> Stillness:
    """Evidence that the sensor held still: max |ω - bias| (rad/s), max per-axis accelerometer
    std (m/s²), max angle of the fused orientations from their mean (deg)."""
    gyr = np.asarray(w.gyr) - np.asarray(w.bias)
    gmax = float(np.max(np.linalg.norm(gyr, axis=1))) if len(gyr) else 0.0
    astd = float(np.max(np.std(np.asarray(w.acc), axis=0))) if len(w.acc) > 1 else 0.0
    if not len(w.quat):
        return Stillness(gmax, astd, 0.0)
    r = to_rotation(w.quat)
    dev = np.degrees((r.mean().inv() * r).magnitude())
    grav = 0.0
    if len(w.acc) == len(w.quat):
        up = r.apply(np.asarray(w.acc, dtype=np.float64)).mean(axis=0)
        norm = float(np.linalg.norm(up))
        if norm > 0:
            grav = float(np.degrees(np.arccos(np.clip(up[2] / norm, -1.0, 1.0))))
    rms = float(np.sqrt(np.mean(dev**2)))
    return Stillness(gmax, astd, float(dev.max()), rms, grav)


def window_problem(
    w: SensorWindow, *, start_ns: int, end_ns: int, th: Thresholds
) -> tuple[str, str] | None:
    """('sensor missing' | 'gaps', detail) if the sensor's data does not cover the window."""
    t = np.asarray(w.t_ns, dtype=np.int64)
    if len(t) == 0:
        return "sensor missing", f"{w.name} sent no data in the window"
    edges = np.concatenate([[start_ns], t, [end_ns]])
    gap = float(np.max(np.diff(edges))) * 1e-9
    if gap > th.max_gap_s:
        return "gaps", f"{w.name} has a {gap:.2f} s hole (max {th.max_gap_s:g} s)"
    expected = (end_ns - start_ns) * 1e-9 / w.period_s
    if len(t) < th.min_coverage * expected:
        return "gaps", (
            f"{w.name} has {len(t)} of ~{expected:.0f} samples "
            f"(< {th.min_coverage:.0%}: packet loss)"
        )
    return None


def check_bed(
    windows: list[SensorWindow | None],
    names: list[str],
    *,
    start_ns: int,
    end_ns: int,
    th: Thresholds,
) -> tuple[str | None, list[Stillness | None]]:
    """The refusal reason for a bed's window (None if it may be calibrated) and the stillness
    figures per sensor. `windows[k]` None: sensor k (named `names[k]`) was never seen."""
    problems: dict[str, list[str]] = {}
    stats: list[Stillness | None] = []
    for w, name in zip(windows, names, strict=True):
        if w is None:
            problems.setdefault("sensor missing", []).append(f"{name} sent no data")
            stats.append(None)
            continue
        p = window_problem(w, start_ns=start_ns, end_ns=end_ns, th=th)
        if p is not None:
            problems.setdefault(p[0], []).append(p[1])
            stats.append(None)
            continue
        st = stillness(w)
        stats.append(st)
        moved = []
        if st.gyr_norm_max > th.gyr_rad_s:
            moved.append(
                f"gyro {np.degrees(st.gyr_norm_max):.1f} °/s > {np.degrees(th.gyr_rad_s):.1f}"
            )
        if st.acc_std_max > th.acc_std:
            moved.append(f"accel std {st.acc_std_max:.2f} m/s² > {th.acc_std:g}")
        if st.spread_deg > th.spread_deg:
            moved.append(f"orientation spread {st.spread_deg:.1f}° > {th.spread_deg:g}")
        if moved:
            problems.setdefault("moved", []).append(f"{w.name}: " + ", ".join(moved))
    if not problems:
        return None, stats
    order = ["sensor missing", "gaps", "moved"]
    reason = "; ".join(
        f"{k}: " + "; ".join(problems[k])
        for k in order + sorted(set(problems) - set(order))
        if k in problems
    )
    return reason, stats


# --- the whole bed -------------------------------------------------------------------------------
def calibrate_bed(
    windows: list[SensorWindow | None],
    names: list[str],
    *,
    reference: str,
    start_ns: int,
    end_ns: int,
    th: Thresholds | None = None,
) -> BedCalibration:
    """Check the window and compute every sensor's calibration (module docstring).

    windows/names: one per sensor of the bed (None if never seen); reference: the reference
    segment name (assignment.reference_segment).
    """
    th = th or Thresholds()
    reason, stats = check_bed(windows, names, start_ns=start_ns, end_ns=end_ns, th=th)
    if reason is not None:
        return BedCalibration(False, reason, reference, [], {})
    ws: list[SensorWindow] = [w for w in windows if w is not None]
    ref = next(w for w in ws if w.segment == reference)
    mean_q = {id(w): from_rotation(to_rotation(w.quat).mean()) for w in ws}
    # R_EB: the reference's nominal segment orientation with its tilt removed (heading kept).
    q_ea_ref = from_rotation(to_rotation(mean_q[id(ref)]) * to_rotation(ref.mount).inv())
    q_eb, tilt = body_frame(q_ea_ref)
    if tilt > th.max_tilt_deg:
        return BedCalibration(
            False,
            f"pose: reference {ref.name} is {tilt:.0f}° from vertical (max {th.max_tilt_deg:g}°): "
            "not the calibration pose, or its mount_deg is wrong",
            reference,
            [],
            {},
        )
    r_eb = to_rotation(q_eb)
    means = {id(w): nominal_means(w.acc, w.mag, w.mount) for w in ws}
    bases = {id(w): triad_basis(*means[id(w)]) for w in ws}
    b_ref = bases[id(ref)]
    out: list[SensorCalibration] = []
    applied: dict[tuple[str, int], np.ndarray] = {}
    for w, st in zip(windows, stats, strict=True):
        if w is None or st is None:
            continue
        q_as = from_rotation(r_eb.inv() * to_rotation(mean_q[id(w)]))
        applied[(w.unit, w.sensor)] = q_as
        corr = float(np.degrees((to_rotation(q_as) * to_rotation(w.mount).inv()).magnitude()))
        a_m, b_m = means[id(w)]
        m = calibration_matrix(bases[id(w)], b_ref)
        out.append(
            SensorCalibration(
                unit=w.unit,
                sensor=w.sensor,
                segment=w.segment,
                mount_nominal=_q(w.mount),
                sensor_to_segment=_q(q_as),
                correction_deg=corr,
                acc_mean=_v(a_m),
                mag_mean=_v(b_m),
                basis=_m(bases[id(w)]),
                m_matrix=_m(m),
                gyr_norm_max=st.gyr_norm_max,
                acc_std_max=st.acc_std_max,
                spread_deg=st.spread_deg,
                spread_rms_deg=st.spread_rms_deg,
                gravity_residual_deg=st.gravity_residual_deg,
                stillness_margin=st.margin(th),
            )
        )
    return BedCalibration(True, None, reference, out, applied)


def _q(q: np.ndarray) -> tuple[float, float, float, float]:
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def _v(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _m(m: np.ndarray) -> tuple:
    return tuple(_v(row) for row in m)
