"""Functional calibration of the elbow joint frame from the movements themselves (pure).

The static pose (paper eq. 1-13) fixes the segment frames in one posture; a few degrees of
mounting error remain in them and reach the angles (worst in pronation, where flexion leaks
in). The movements reveal the joint's own axes: during flexion the forearm turns relative to
the upper arm about the flexion axis, fixed in the upper-arm frame; during pronation-supination
it turns about its long axis, fixed in the forearm frame. With R = R_rel' (static-calibrated,
mirrored for the left side, see `angles.joint_frame_quat`) sampled at times t_k:

    spatial increment  ω_p Δt = rotvec(R_{k+1} R_k⁻¹)   in the upper-arm (proximal) frame
    body increment     ω_d Δt = rotvec(R_k⁻¹ R_{k+1})   in the forearm (distal) frame

Increments near the prior axis (Z for flexion in the proximal frame, Y for pronation in the
distal frame, within `cone_deg`) are collected, and each axis is the principal right-singular
vector of the stacked increments (SVD, no centring: the axis passes through the origin), signed
to point like its prior (positive flexion about +Z, positive pronation about +Y).

The joint frames are then, in the static-calibrated segment frames:
  proximal K_p: Z = flexion axis (primary), X ⟂ Y_static, Y = Z × X;
  distal   K_d: Y = pronation axis (primary), X ⟂ Z_static, Z = X × Y;
and their remaining rotation about those axes is fixed by the calibration pose, where flexion
and pronation read 0 by convention: with S0 = R in the calibration pose (identity after a
static calibration) and e = euler_ZXY(K_p⁻¹ S0 K_d), K_p ← K_p Rz(e0), K_d ← K_d Ry(-e2).
Angles are then read from K_p⁻¹ R K_d (`angles.joint_frame_quat(correction=...)`).

Guard (otherwise the static-only frames stay): each axis needs `min_excitation_deg` of rotation
in its cone, a dominant axis (second/first singular value <= `max_axis_ratio`), estimates from
the first and second halves of the data agreeing within `max_spread_deg`, and a correction no
larger than `max_correction_deg` (a bigger one means a wrong assignment, not a mounting error).
A correction smaller than `min_correction_deg` on both segments is not applied either: that is
within the orientation filter's own accuracy (VQF: ~0.5-1° between two sensors, varying over a
session), where the estimate fits filter error rather than mounting error and could make a
well-mounted session worse; the static frames are kept.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from services.kinematics.quatmath import (
    from_axis_angle,
    from_matrix,
    qangle,
    qconj,
    qmul,
    qrotvec,
)

X_AXIS, Y_AXIS, Z_AXIS = np.eye(3)
IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
MAX_INCREMENTS = 20_000  # per axis: ~15 min of movement; older increments are forgotten
DIGEST_SAMPLES = 256  # queued samples are turned into increments in chunks this large


@dataclass(frozen=True)
class FunctionalParams:
    """Tuning of the estimate (defaults suit the Table 4 protocol at 30-120 Hz).

    `lag_s` spacing of the orientation pairs an increment is taken over, s; `min_speed_dps`
    increments slower than this are ignored, °/s; `cone_deg` half-angle of the cone around the
    prior axis; `min_excitation_deg` total rotation needed per axis; `max_axis_ratio`,
    `max_spread_deg`, `max_correction_deg`, `min_correction_deg` the guard (module docstring);
    `max_gap_s` pairs further apart (a hole in the stream) are skipped.
    """

    lag_s: float = 0.05
    min_speed_dps: float = 20.0
    cone_deg: float = 30.0
    min_excitation_deg: float = 600.0
    max_axis_ratio: float = 0.25
    max_spread_deg: float = 2.0
    max_correction_deg: float = 15.0
    min_correction_deg: float = 1.0
    max_gap_s: float = 0.2


@dataclass(frozen=True)
class AxisEstimate:
    """One functional axis: `axis` (3,) unit in its segment frame and the evidence for it."""

    axis: np.ndarray
    excitation_deg: float  # total rotation of the increments used
    increments: int
    axis_ratio: float  # second / first singular value (0 = a perfect hinge)
    spread_deg: float  # first-half vs second-half estimate
    from_prior_deg: float  # angle to the static-calibrated axis

    def problems(self, name: str, p: FunctionalParams) -> list[str]:
        out = []
        if self.excitation_deg < p.min_excitation_deg:
            out.append(
                f"{name}: {self.excitation_deg:.0f}° of movement, need {p.min_excitation_deg:.0f}°"
            )
        if self.axis_ratio > p.max_axis_ratio:
            out.append(f"{name}: no dominant axis (ratio {self.axis_ratio:.2f})")
        if self.spread_deg > p.max_spread_deg:
            out.append(f"{name}: axis not repeatable ({self.spread_deg:.1f}° between halves)")
        if self.from_prior_deg > p.max_correction_deg:
            out.append(f"{name}: axis {self.from_prior_deg:.1f}° from the static frame")
        return out


@dataclass(frozen=True)
class FunctionalResult:
    """Outcome: `ok` with the corrections (K_p, K_d) (4,) wxyz, or the `reason` it was refused."""

    ok: bool
    reason: str | None = None
    k_prox: np.ndarray = field(default_factory=lambda: IDENTITY.copy())
    k_dist: np.ndarray = field(default_factory=lambda: IDENTITY.copy())
    flexion: AxisEstimate | None = None
    pronation: AxisEstimate | None = None

    @property
    def correction(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(K_p, K_d) for `angles.joint_angles(correction=...)`, or None when refused."""
        return (self.k_prox, self.k_dist) if self.ok else None

    @property
    def correction_deg(self) -> tuple[float, float]:
        """Rotation angles of K_p and K_d, degrees."""
        return float(np.rad2deg(qangle(self.k_prox))), float(np.rad2deg(qangle(self.k_dist)))


def increments(
    t_ns: np.ndarray,
    q: np.ndarray,
    *,
    lag_s: float,
    max_gap_s: float,
    origin_ns: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Spatial and body rotation increments of a relative-orientation stream.

    `t_ns` (N,) int64, `q` (N, 4) wxyz. Keyframes are the first sample in each `lag_s` bin
    counted from `origin_ns` (default the first sample); returns (t_ns (M,) of each pair's
    end, spatial rotvecs (M, 3), body rotvecs (M, 3)) rad.
    """
    t_ns = np.asarray(t_ns, dtype=np.int64)
    if len(t_ns) < 2:
        z = np.zeros((0, 3))
        return np.zeros(0, np.int64), z, z
    lag_ns = max(int(lag_s * 1e9), 1)
    b = (t_ns - (t_ns[0] if origin_ns is None else origin_ns)) // lag_ns
    key = np.flatnonzero(np.concatenate([[True], np.diff(b) > 0]))
    tk, qk = t_ns[key], np.asarray(q, dtype=np.float64)[key]
    ok = np.diff(tk) <= max_gap_s * 1e9
    q0, q1 = qk[:-1][ok], qk[1:][ok]
    spatial = qrotvec(qmul(q1, qconj(q0)))
    body = qrotvec(qmul(qconj(q0), q1))
    return tk[1:][ok], spatial, body


def principal_axis(
    v: np.ndarray, prior: np.ndarray
) -> tuple[np.ndarray, float] | tuple[None, float]:
    """Principal direction (3,) of rotvecs `v` (M, 3), signed like `prior`; and s2/s1."""
    if len(v) < 3:
        return None, 1.0
    _, s, wt = np.linalg.svd(v, full_matrices=False)
    axis = wt[0] if wt[0] @ prior >= 0 else -wt[0]
    return axis, float(s[1] / s[0]) if s[0] > 0 else 1.0


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.rad2deg(np.arccos(np.clip(abs(a @ b), -1.0, 1.0))))


def estimate_axis(v: np.ndarray, prior: np.ndarray) -> AxisEstimate | None:
    """`AxisEstimate` from the time-ordered increments `v` (M, 3) rad near `prior` (3,)."""
    axis, ratio = principal_axis(v, prior)
    if axis is None:
        return None
    half = len(v) // 2
    a1, _ = principal_axis(v[:half], prior)
    a2, _ = principal_axis(v[half:], prior)
    spread = _angle_deg(a1, a2) if a1 is not None and a2 is not None else 180.0
    return AxisEstimate(
        axis=axis,
        excitation_deg=float(np.rad2deg(np.linalg.norm(v, axis=1).sum())),
        increments=len(v),
        axis_ratio=ratio,
        spread_deg=spread,
        from_prior_deg=_angle_deg(axis, prior),
    )


def select(v: np.ndarray, dt_s: np.ndarray, prior: np.ndarray, p: FunctionalParams) -> np.ndarray:
    """Mask (M,) of increments `v` (M, 3) rad over `dt_s` (M,) s moving about `prior`."""
    norm = np.linalg.norm(v, axis=1)
    fast = norm >= np.deg2rad(p.min_speed_dps) * dt_s
    cosang = np.abs(v @ prior) / np.maximum(norm, 1e-12)
    return fast & (cosang >= np.cos(np.deg2rad(p.cone_deg)))


def _frame(primary: np.ndarray, which: int, reference: np.ndarray) -> np.ndarray:
    """Rotation matrix whose axis `which` (1 = Y, 2 = Z) is `primary`, X ⟂ `reference`."""
    if which == 2:  # Z primary, X = Y_ref × Z
        z = primary / np.linalg.norm(primary)
        x = np.cross(reference, z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
    else:  # Y primary, X = Y × Z_ref
        y = primary / np.linalg.norm(primary)
        x = np.cross(y, reference)
        x /= np.linalg.norm(x)
        z = np.cross(x, y)
    return np.column_stack([x, y, z])


def corrections(
    flexion_axis: np.ndarray, pronation_axis: np.ndarray, *, s0: np.ndarray = IDENTITY
) -> tuple[np.ndarray, np.ndarray]:
    """(K_p, K_d) (4,) wxyz from the two axes and the calibration-pose orientation `s0` (4,)."""
    kp = from_matrix(_frame(flexion_axis, 2, Y_AXIS))
    kd = from_matrix(_frame(pronation_axis, 1, Z_AXIS))
    s = qmul(qmul(qconj(kp), s0), kd)
    e = Rotation.from_quat(s[[1, 2, 3, 0]]).as_euler("ZXY")
    kp = qmul(kp, from_axis_angle(Z_AXIS, e[0]))
    kd = qmul(kd, from_axis_angle(Y_AXIS, -e[2]))
    return kp, kd


class FunctionalCalibrator:
    """Accumulates a joint's relative orientation stream and estimates the elbow frame.

    Only the selected increments are kept (a few kB per minute), so it can run for a session.
    `params` the tuning; `s0` (4,) the relative orientation in the calibration pose.
    """

    def __init__(
        self, *, params: FunctionalParams | None = None, s0: np.ndarray = IDENTITY
    ) -> None:
        self.params = params or FunctionalParams()
        self.s0 = np.asarray(s0, dtype=np.float64)
        self._flex = np.zeros((0, 3))
        self._pron = np.zeros((0, 3))
        self._pending_t: list[np.ndarray] = []  # pushed, not yet turned into increments
        self._pending_q: list[np.ndarray] = []
        self._pending_n = 0
        self._tail_t = np.zeros(0, np.int64)
        self._tail_q = np.zeros((0, 4))
        self._origin: int | None = None
        self._last_t = 0

    def push(self, t_ns: np.ndarray, q_rel: np.ndarray) -> None:
        """Add relative orientations (N, 4) wxyz (mirrored space) at times (N,) ns.

        Cheap: samples are queued and turned into increments in chunks of `DIGEST_SAMPLES`
        (the hot path sees small batches; the result does not depend on the chunking).
        """
        if len(t_ns) == 0:
            return
        self._pending_t.append(np.asarray(t_ns, dtype=np.int64))
        self._pending_q.append(np.asarray(q_rel, dtype=np.float64))
        self._pending_n += len(t_ns)
        self._last_t = int(t_ns[-1])
        if self._origin is None:
            self._origin = int(t_ns[0])
        if self._pending_n >= DIGEST_SAMPLES:
            self._digest()

    @property
    def span_ns(self) -> tuple[int, int]:
        """Session times (ns) of the first and the latest sample pushed (0, 0 before any)."""
        return (self._origin or 0, self._last_t)

    def _digest(self) -> None:
        if not self._pending_n:
            return
        p = self.params
        t = np.concatenate([self._tail_t, *self._pending_t])
        q = np.concatenate([self._tail_q, *self._pending_q])
        self._pending_t, self._pending_q, self._pending_n = [], [], 0
        if self._origin is None:
            self._origin = int(t[0])
        # Bins are anchored at the first sample ever seen, so chunks chain exactly; the tail
        # is the newest keyframe, the start of the next increment.
        tk, sp, bo = increments(t, q, lag_s=p.lag_s, max_gap_s=p.max_gap_s, origin_ns=self._origin)
        lag_ns = max(int(p.lag_s * 1e9), 1)
        bins = (t - self._origin) // lag_ns
        last_key = int(np.flatnonzero(bins == bins[-1])[0])
        self._tail_t, self._tail_q = t[last_key : last_key + 1], q[last_key : last_key + 1]
        if len(tk):
            dt = np.full(len(tk), p.lag_s)
            # Bounded memory: the newest MAX_INCREMENTS per axis.
            self._flex = np.concatenate([self._flex, sp[select(sp, dt, Z_AXIS, p)]])
            self._flex = self._flex[-MAX_INCREMENTS:]
            self._pron = np.concatenate([self._pron, bo[select(bo, dt, Y_AXIS, p)]])
            self._pron = self._pron[-MAX_INCREMENTS:]

    def estimate(self) -> FunctionalResult:
        """Estimate now from everything pushed (cheap: two small SVDs)."""
        p = self.params
        self._digest()
        flex = estimate_axis(self._flex, Z_AXIS)
        pron = estimate_axis(self._pron, Y_AXIS)
        problems: list[str] = []
        if flex is None:
            problems.append("flexion: no flexion movement")
        else:
            problems += flex.problems("flexion", p)
        if pron is None:
            problems.append("pronation: no pronation-supination movement")
        else:
            problems += pron.problems("pronation", p)
        if problems:
            return FunctionalResult(False, "; ".join(problems), flexion=flex, pronation=pron)
        kp, kd = corrections(flex.axis, pron.axis, s0=self.s0)
        result = FunctionalResult(True, None, kp, kd, flex, pron)
        big = max(result.correction_deg)
        if big > p.max_correction_deg:
            reason = f"correction {big:.1f}° too large (max {p.max_correction_deg:g}°)"
        elif big < p.min_correction_deg:
            reason = (
                f"correction {big:.2f}° below {p.min_correction_deg:g}° (the filter's accuracy): "
                "the static frames are kept"
            )
        else:
            return result
        # Refused, but the estimate is kept for reporting (`correction` is None).
        return FunctionalResult(False, reason, kp, kd, flex, pron)


def estimate_elbow(
    t_ns: np.ndarray,
    q_rel: np.ndarray,
    *,
    params: FunctionalParams | None = None,
    s0: np.ndarray = IDENTITY,
) -> FunctionalResult:
    """One-shot estimate from a whole recording: times (N,) ns, R_rel' (N, 4) wxyz (mirrored)."""
    cal = FunctionalCalibrator(params=params, s0=s0)
    cal.push(t_ns, q_rel)
    return cal.estimate()
