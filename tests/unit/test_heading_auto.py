"""The live `auto` heading (services/kinematics/heading.py: MagDisturbance, LiveHeading with the
bed's disturbance record): kinematics' pipeline takes fusion's FLAG_MAG_DIST per segment
sample and uses the joint-constraint heading only while either segment of the joint is
disturbed (with a hold-off), the magnetometer's otherwise.

A synthetic elbow (flexion, pronation and a carrying angle that changes with flexion, as a
real elbow's does: the constraint's hinge model is then slightly wrong) whose forearm heading
is off by up to 8° while its field is disturbed (30-60 s, flagged), and right otherwise. The
angles of each mode are compared with what the pipeline computes from the true orientations.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.batches import FLAG_CALIBRATED, FLAG_MAG_DIST, SEGMENT
from schemas.messages import Calibration
from schemas.quat import from_rotation
from services.kinematics.heading import MAG_HOLD_S, MagDisturbance
from services.kinematics.pipeline import BedKinematics, Params

RATE_HZ = 60.0
DIST_S = (30.0, 60.0)  # the forearm's field disturbed (flagged) in this interval
UPPER, FORE = "right_upper_arm", "right_forearm"
S = 1_000_000_000


def _z(angle: np.ndarray) -> Rotation:
    return Rotation.from_euler("z", np.asarray(angle)[:, None])


def elbow_session(*, carrying_deg: float = 1.0):
    """(t_ns, q_upper, q_fore true, q_fore measured, forearm flags, δ deg) over 90 s."""
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 90.0, 1.0 / RATE_HZ)
    moving = t > 5.0
    flex = np.deg2rad(60.0) * (1 - np.cos(2 * np.pi * t / 5.0)) * moving
    pron = np.deg2rad(40.0) * np.sin(2 * np.pi * t / 7.0) * moving
    carry = np.deg2rad(carrying_deg) * flex / np.deg2rad(120.0)
    body = Rotation.from_matrix(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    abd = np.deg2rad(10.0) * np.sin(2 * np.pi * t / 11) * moving
    upper = (
        _z(np.deg2rad(30.0) + 0.1 * np.sin(t / 3.0))
        * body
        * Rotation.from_euler("x", abd[:, None])
        * _z(np.deg2rad(10.0) * np.sin(t / 4.0) * moving)
    )
    fore = upper * Rotation.from_euler("ZXY", np.column_stack([flex, carry, pron]))
    a, b = DIST_S
    inside = (t >= a) & (t < b)
    delta = np.deg2rad(8.0) * np.sin(np.pi * (t - a) / (b - a)) ** 2 * inside
    noise = Rotation.from_rotvec(np.deg2rad(0.1) * rng.standard_normal((len(t), 3)))
    measured = _z(-delta) * fore * noise
    flags = np.full(len(t), FLAG_CALIBRATED, np.uint8) | (inside * FLAG_MAG_DIST).astype(np.uint8)
    t_ns = (t * S).astype(np.int64)
    return t_ns, from_rotation(upper), from_rotation(fore), from_rotation(measured), flags, delta


def _batch(t: np.ndarray, q: np.ndarray, flags: np.ndarray) -> np.ndarray:
    b = SEGMENT.empty(len(t))
    b["t_ns"], b["quat"], b["flags"] = t, q, flags
    return b


def run(
    heading: str,
    q_fore: np.ndarray,
    fore_flags: np.ndarray,
    t: np.ndarray,
    q_upper,
    upper_flags: np.ndarray | None = None,
):
    """The pipeline (functional calibration off: the heading filter runs from the static
    calibration at t = 0) on 6-sample batches: joint times (M,) ns, flexion and pronation
    (M, 2) deg, the bed. The upper arm's samples are clean unless `upper_flags` (N,)."""
    bed = BedKinematics(site="s", bed="b", params=Params(functional=False))
    cal = Calibration(site="s", bed="b", t_ns=int(t[0]), ok=True, heading=heading)
    bed.on_calibration(cal)
    if upper_flags is None:
        upper_flags = np.full(len(t), FLAG_CALIBRATED, np.uint8)
    out = []
    for k in range(0, len(t), 6):
        sl = slice(k, k + 6)
        bed.push(UPPER, _batch(t[sl], q_upper[sl], upper_flags[sl]), now_ns=int(t[sl][-1]))
        bed.push(FORE, _batch(t[sl], q_fore[sl], fore_flags[sl]), now_ns=int(t[sl][-1]))
        out += [x for _, x in bed.process(now_ns=int(t[sl][-1]))]
    out += [x for _, x in bed.process(now_ns=0, flush=True)]
    j = np.concatenate(out)
    return j["t_ns"], np.rad2deg(j["angles"][:, :2]), bed


def test_auto_uses_the_constraint_only_while_a_segment_is_disturbed() -> None:
    t, qu, q_true, q_meas, flags, delta = elbow_session()
    clean = np.full(len(t), FLAG_CALIBRATED, np.uint8)
    t_ref, ref, _ = run("magnetometer", q_true, clean, t, qu)  # the truth through the pipeline
    got = {h: run(h, q_meas, flags, t, qu) for h in ("magnetometer", "joint", "auto")}
    for tj, _, _ in got.values():
        assert np.array_equal(tj, t_ref)
    ts = t_ref / S
    err = {h: (a - ref)[:, 1] for h, (_, a, _) in got.items()}  # pronation, deg
    before = ts < DIST_S[0]
    during = (ts >= DIST_S[0] + 2.0) & (ts < DIST_S[1])
    settled = ts > DIST_S[1] + MAG_HOLD_S + 5.0  # hold-off, then 5 time constants of the decay

    def rms(e: np.ndarray) -> float:
        return float(np.sqrt(np.mean(e**2)))

    assert np.rad2deg(delta).max() == pytest.approx(8.0, abs=0.01)
    # The filter's heading error shows in pronation while the field is disturbed.
    assert np.abs(err["magnetometer"][during]).max() > 5.0
    assert rms(err["magnetometer"][before]) < 0.2  # the noise only
    # auto: the magnetometer's angles exactly before any disturbance ...
    assert np.array_equal(got["auto"][1][before], got["magnetometer"][1][before])
    # ... the constraint's while disturbed (the same filter as `joint`: measured 0.67°, 0.46°
    # without the carrying angle, against 3.47°) ...
    assert rms(err["auto"][during]) < 0.8
    assert rms(err["auto"][during]) < 0.25 * rms(err["magnetometer"][during])
    # ... and the magnetometer's again once the hold-off and the decay are over.
    assert np.abs(got["auto"][1][settled] - got["magnetometer"][1][settled]).max() < 0.05
    # `joint` also pays the hinge model's error where the magnetometer was right: the
    # carrying angle changing with flexion (1°) biases δ (measured 0.43° against 0.10°).
    assert rms(err["joint"][before]) > 3.0 * rms(err["auto"][before])
    h = got["auto"][2].joints["right_elbow"].heading
    n_dist = round((DIST_S[1] - DIST_S[0] + MAG_HOLD_S) * RATE_HZ)
    assert h.constrained == pytest.approx(n_dist, abs=12)  # two batches either side
    assert h.magnetic == len(t) - h.constrained


def test_auto_without_a_flag_equals_magnetometer() -> None:
    t, qu, _, q_meas, flags, _ = elbow_session()
    clean = flags & ~np.uint8(FLAG_MAG_DIST)
    _, a_mag, _ = run("magnetometer", q_meas, clean, t, qu)
    _, a_auto, bed = run("auto", q_meas, clean, t, qu)
    assert np.array_equal(a_auto, a_mag)
    assert bed.joints["right_elbow"].heading.constrained == 0


def test_the_disturbance_record_holds_off_a_flickering_flag() -> None:
    m = MagDisturbance(hold_s=2.0, keep_s=10.0)
    t = np.arange(0, 40 * S, S // 10)  # 10 Hz, 40 s
    ts = t / S
    flick = (ts >= 10) & (ts < 20) & ((t // (3 * S // 10)) % 2 == 0)  # on/off every 0.3 s
    for k in range(0, len(t), 7):
        m.push(FORE, t[k : k + 7], flick[k : k + 7].astype(np.uint8) * FLAG_MAG_DIST)
    d = m.disturbed((UPPER, FORE), t)
    first, last = int(t[flick].min()), int(t[flick].max())
    assert np.array_equal(d, (t >= first) & (t <= last + 2 * S))  # one interval, no chatter
    assert m.runs[FORE] == ([first], [last])
    assert not m.disturbed((UPPER,), t).any()  # the other segment never was
    # A second disturbance 30 s later: the first interval ages out of the record.
    upper_flags = np.array([FLAG_CALIBRATED, FLAG_MAG_DIST | FLAG_CALIBRATED], np.uint8)
    m.push(UPPER, np.array([59, 60]) * S, upper_flags)  # clean first: it has a reference
    m.push(FORE, np.array([61 * S]), np.array([FLAG_MAG_DIST], np.uint8))
    assert m.runs[FORE] == ([61 * S], [61 * S])
    assert m.disturbed((FORE,), np.array([60, 61, 63, 63.5]) * S).tolist() == [
        False, True, True, False,
    ]  # fmt: skip
    assert m.disturbed((UPPER, FORE), np.array([60 * S])).tolist() == [True]


NO_REF_S = (
    11.0  # the forearm's filter accepts a reference field this late (as VQF on the simulator)
)


def _no_reference_flags(t: np.ndarray, fore_flags: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(upper, forearm) flags as VQF sets them on the simulator: the upper arm's filter never
    has a reference field (every sample flagged), the forearm's from NO_REF_S on (flagged
    before it), plus `fore_flags`' disturbance."""
    upper = np.full(len(t), FLAG_CALIBRATED | FLAG_MAG_DIST, np.uint8)
    fore = fore_flags | ((t < NO_REF_S * S) * FLAG_MAG_DIST).astype(np.uint8)
    return upper, fore


def test_flags_before_a_reference_field_are_no_disturbance() -> None:
    """VQF flags a filter's samples from its start until it accepts a reference field; only a
    flag after a clean sample (the field left the reference) is a disturbance."""
    m = MagDisturbance(hold_s=2.0, keep_s=10.0)
    t = np.arange(0, 30 * S, S // 10)  # 10 Hz, 30 s
    ts = t / S
    upper = np.full(len(t), FLAG_MAG_DIST, np.uint8)  # never a reference
    fore = (((ts < 5) | ((ts >= 15) & (ts < 20))) * FLAG_MAG_DIST).astype(np.uint8)
    for k in range(0, len(t), 7):
        m.push(UPPER, t[k : k + 7], upper[k : k + 7])
        m.push(FORE, t[k : k + 7], fore[k : k + 7])
    assert not m.disturbed((UPPER,), t).any()
    assert UPPER not in m.referenced and m.referenced[FORE] == 5 * S
    d = m.disturbed((UPPER, FORE), t)
    last = int(t[fore.astype(bool)].max())
    assert np.array_equal(d, (t >= 15 * S) & (t <= last + 2 * S))  # 15-22 s, not 0-5 s
    # A late batch with an earlier clean sample moves the reference back; flags before the
    # first clean sample never count, whenever they arrive.
    m2 = MagDisturbance()
    m2.push(FORE, np.array([10, 11]) * S, np.array([0, FLAG_MAG_DIST], np.uint8))
    m2.push(FORE, np.array([8, 9]) * S, np.array([FLAG_MAG_DIST, 0], np.uint8))
    assert m2.referenced[FORE] == 9 * S and m2.runs[FORE] == ([11 * S], [11 * S])


def test_auto_equals_magnetometer_where_the_flags_are_only_a_missing_reference() -> None:
    """The simulator's clean session in miniature: the upper arm flagged all along, the forearm
    for its first 11 s, no disturbance: auto reads the magnetometer's angles bit for bit (it
    took the constraint whenever either segment was flagged, i.e. the whole session, before)."""
    t, qu, _, q_meas, flags, _ = elbow_session()
    clean = flags & ~np.uint8(FLAG_MAG_DIST)
    up, fore = _no_reference_flags(t, clean)
    _, a_mag, _ = run("magnetometer", q_meas, fore, t, qu, up)
    _, a_auto, bed = run("auto", q_meas, fore, t, qu, up)
    assert np.array_equal(a_auto, a_mag)
    h = bed.joints["right_elbow"].heading
    assert h.constrained == 0 and h.magnetic == len(a_mag)


def test_auto_keeps_the_constraint_until_a_heading_without_reference_is_back() -> None:
    """The upper arm's filter has no reference field, so a disturbance pulls its heading in
    (VQF corrects from the field all along, at half gain) and it comes back slowly after the
    field has gone: the relative heading error rises to 8° during the forearm's flagged 30-60 s
    and decays with 6 s after. auto stays on the constraint until the two agree within
    `MAG_RELEASE_DEG` instead of returning 2 s after the flag (where the magnetometer's
    heading was still ~6° off), then takes the magnetometer's again."""
    t, qu, q_true, _, flags, _ = elbow_session()
    ts = t / S
    a, b = DIST_S
    rise = np.clip((ts - a) / 10.0, 0.0, 1.0)
    delta = np.deg2rad(8.0) * rise * np.exp(-np.clip(ts - b, 0.0, None) / 6.0)
    q_meas = from_rotation(_z(-delta) * Rotation.from_quat(q_true[:, [1, 2, 3, 0]]))
    up, fore = _no_reference_flags(t, flags)
    clean = np.full(len(t), FLAG_CALIBRATED, np.uint8)
    t_ref, ref, _ = run("magnetometer", q_true, clean, t, qu)
    got = {h: run(h, q_meas, fore, t, qu, up) for h in ("magnetometer", "auto")}
    err = {h: (x - ref)[:, 1] for h, (_, x, _) in got.items()}
    tj = t_ref / S

    def rms(e: np.ndarray) -> float:
        return float(np.sqrt(np.mean(e**2)))

    after = (tj > b + MAG_HOLD_S) & (tj < b + 15.0)  # the flag is over, the heading not yet
    assert rms(err["magnetometer"][after]) > 1.0
    assert rms(err["auto"][after]) < 0.3 * rms(err["magnetometer"][after])
    before = tj < a
    assert np.array_equal(got["auto"][1][before], got["magnetometer"][1][before])
    h = got["auto"][2].joints["right_elbow"].heading
    assert not h.engaged and h.magnetic > 0  # released once they agree ...
    end = tj > tj[-1] - 3.0
    assert np.abs(got["auto"][1][end] - got["magnetometer"][1][end]).max() < 0.05  # ... and back


def test_auto_engages_with_the_constraints_delta_already_learnt() -> None:
    """The magnetometer's relative heading is 1.5° off before the disturbance too (the
    simulator's is ~1°): auto reads the magnetometer's angles bit for bit until the flag, but
    the constraint's δ was estimated all along, so from the first disturbed batch auto is on
    it (the filter before restarted δ at 0 ± 0.1° there: pronation ~1.5° off for seconds)."""
    t, qu, q_true, _, flags, _ = elbow_session(carrying_deg=0.0)
    ts = t / S
    a, _ = DIST_S
    delta = np.deg2rad(1.5) + np.deg2rad(8.0) * np.clip((ts - a) / 10.0, 0.0, 1.0)
    q_meas = from_rotation(_z(-delta) * Rotation.from_quat(q_true[:, [1, 2, 3, 0]]))
    clean = np.full(len(t), FLAG_CALIBRATED, np.uint8)
    t_ref, ref, _ = run("magnetometer", q_true, clean, t, qu)
    got = {h: run(h, q_meas, flags, t, qu) for h in ("magnetometer", "auto")}
    tj = t_ref / S
    err = {h: np.abs(x - ref)[:, 1] for h, (_, x, _) in got.items()}
    before = tj < a
    assert np.array_equal(got["auto"][1][before], got["magnetometer"][1][before])
    assert err["magnetometer"][before & (tj > 10.0)].mean() > 0.5  # the 1.5° shows (0.88°)
    first = (tj >= a + 0.2) & (tj < a + 2.0)  # the disturbance's first seconds
    assert err["auto"][first].max() < 0.3


def test_the_service_engine_reads_the_flags_from_fusions_bundles() -> None:
    """The same session through kinematics' `Engine` (the service's logic: fusion's segment
    bundles and the bed's static Calibration with `heading = "auto"` as bytes), one bundle
    of both segments per batch: the angles are the pipeline's above."""
    from schemas import bundles, keys
    from schemas.bundles import BundleWriter
    from services.kinematics.engine import Engine
    from services.kinematics.settings import KinematicsSettings

    t, qu, _, q_meas, flags, _ = elbow_session()
    _, want, _ = run("auto", q_meas, flags, t, qu)
    eng = Engine(KinematicsSettings(site="s", functional=False))
    cal = Calibration(site="s", bed="b", t_ns=int(t[0]), ok=True, heading="auto")
    upper_flags = np.full(len(t), FLAG_CALIBRATED, np.uint8)
    got = []
    for k in range(0, len(t), 6):
        sl = slice(k, k + 6)
        w = BundleWriter()
        w.add(SEGMENT, "b", UPPER, _batch(t[sl], qu[sl], upper_flags[sl]))
        w.add(SEGMENT, "b", FORE, _batch(t[sl], q_meas[sl], flags[sl]))
        eng.on_segments(w.finish(), now_ns=int(t[sl][-1]))
        if k == 0:  # the bed exists now; fusion's calibration follows its first data
            eng.on_calibration(keys.bed_calibration("s", "b"), cal.to_bytes())
        for key, payload in eng.process(now_ns=int(t[sl][-1])):
            if "/data/joint/" in key:
                got += [st.samples for st in bundles.decode_streams(payload)]
    a = np.rad2deg(np.concatenate(got)["angles"][:, :2])
    n = min(len(a), len(want))
    assert n > len(t) - 12
    # The first batch went in before the calibration (not calibrated-frames yet in the
    # pipeline above either); from the second on the two agree to rounding.
    assert np.abs(a[6:n] - want[6:n]).max() < 1e-9
    assert eng.beds["b"].joints["right_elbow"].heading.constrained > 0
