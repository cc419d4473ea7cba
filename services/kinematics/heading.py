"""Heading without the magnetometer (pure): the relative heading of a joint's two segments from
the joint constraint itself (Laidig et al., magnetometer-free tracking with joint constraints).

With 6D orientations (gravity and gyroscope only) each segment's heading drifts on its own, and
near a steel bed a 9D heading follows the disturbed field. Either way the distal segment's
orientation is off by a rotation δ(t) about the vertical: R_rel = R_EA(p)⁻¹ Rz(δ) R_EA(d). A
hinge-like joint cannot take every relative orientation, so δ is observable from the movement:

- **elbow** (upper arm -> forearm): flexion about the upper arm's Z, pronation about the
  forearm's Y; in `R_rel = Rz(flexion) Rx(carrying) Ry(pronation)` the two axes stay
  perpendicular (the carrying angle stays at its calibration-pose value, 0), i.e.
  j1ᴱ · Rz(δ) j2ᴱ = 0 with j1ᴱ the flexion axis and j2ᴱ the forearm's long axis in ENU.
  A heading error shows up in it whenever the forearm is not vertical; with the arm hanging
  δ turns about both long axes and is not observable (the estimate then holds).
- **knee** (thigh -> shank): the same constraint, flexion about the thigh's Z and tibial
  rotation about the shank's Y (varus/valgus, the middle angle, stays at 0).

The axes must be the joint's own: in the static frames a mounting error tilts them and biases
δ, so the caller passes the orientations in the functional joint frames (R_EA K) when it has
them. δ(t) is piecewise linear (knots every `knot_s`), fitted to the whole series at once with a
smoothness prior and δ ≈ 0 at an anchor (the calibration pose), so stretches without
information (the arm hanging, stillness) carry the estimate over from both sides
(`estimate_heading`, reprocessing). Live, `LiveHeading` is the causal counterpart: δ and its
rate a Kalman state (a disturbance coming in turns a heading steadily), one Gauss-Newton update
per batch of aligned samples. A bed's `auto`
setting switches per joint on fusion's FLAG_MAG_DIST (`MagDisturbance`): the constraint from
when either segment's filter reports a disturbance (a flag after the filter had a reference
field) until `MAG_HOLD_S` after it, or, if a segment's filter never had a reference (its
heading followed the field in), until the magnetometer's heading agrees with the constraint
again; the magnetometer's heading otherwise (the applied δ decays back to 0), bit for bit where
nothing was disturbed. The constraint's δ is estimated all along, also while the magnetometer's
heading is applied, so a disturbance starts from it.

Why not `qmt.headingCorrection` (MIT, by the VQF authors; its 2D `euler` constraint is the
same equation): its start-up tries δ and δ + π and keeps the lower cost, and with the upper arm
vertical a pure flexion fits both, so on the simulator's Table 4 sessions (qmt 0.2.4) it
settled on δ ≈ 157-179° (seed 0); on seed 1 it drifted to -6° (static-frame axes, ±6°
mounting; not retried in the functional frames). It also brings aiohttp, pyzmq, qasync and
transplant into the install. Here the fit starts at 0 and moves smoothly, which keeps it on
the right branch.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import sparse
from scipy.optimize import least_squares

from schemas.batches import FLAG_MAG_DIST
from schemas.errors import KinestreamError
from schemas.joints import split_joint_id
from schemas.quat import from_axis_angle, qmirror, qmul
from services.kinematics.functional import FunctionalResult

if TYPE_CHECKING:  # pipeline imports this module (the live filter)
    from services.kinematics.pipeline import Params

# Joints whose heading the constraint fixes: (axis in the proximal frame, axis in the distal
# frame), in the segment (joint) frames of docs/joints.md.
HEADING_JOINTS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "elbow": ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)),
    "knee": ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)),
}
HEADING_MODES = ("magnetometer", "joint", "auto")


class HeadingError(KinestreamError):
    """A joint-constraint heading cannot be estimated (too few samples, an unknown joint)."""


@dataclass(frozen=True)
class HeadingParams:
    """sample_hz: the constraint is evaluated on the samples thinned to this rate; knot_s: δ(t)
    is piecewise linear between knots this far apart; noise_deg: the constraint's error per
    sample (filter tilt noise, soft tissue); drift_deg_s: how fast δ may change (6D gyro drift,
    a disturbance coming in), the smoothness prior between knots; anchor_deg: the prior's width
    at the anchor (the calibration pose, where both frames agree by construction)."""

    sample_hz: float = 10.0
    knot_s: float = 2.0
    noise_deg: float = 0.5
    drift_deg_s: float = 0.3
    anchor_deg: float = 0.1


@dataclass
class HeadingResult:
    """δ (N,) rad about ENU Z at each sample (apply as Rz(δ) ⊗ R_EA(distal)) and the
    information per sample (N,): |∂constraint/∂δ| (0: not observable there, the arm hanging;
    1: both axes horizontal and perpendicular)."""

    delta_rad: np.ndarray
    information: np.ndarray


def constraint_terms(
    q_prox: np.ndarray, q_dist: np.ndarray, *, joint: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The constraint j1ᴱ · Rz(δ) j2ᴱ = a cos δ + b sin δ + c (0 for perpendicular axes), per
    sample: (a, b, c) (N,) each, from segment -> ENU orientations (N, 4) wxyz."""
    ax1, ax2 = (np.asarray(a) for a in HEADING_JOINTS[joint])
    j1, j2 = _rotate(q_prox, ax1), _rotate(q_dist, ax2)
    a = j1[:, 0] * j2[:, 0] + j1[:, 1] * j2[:, 1]
    b = j1[:, 1] * j2[:, 0] - j1[:, 0] * j2[:, 1]
    return a, b, j1[:, 2] * j2[:, 2]


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """One vector (3,) rotated by unit quaternions (N, 4) wxyz: (N, 3). Plain numpy (scipy's
    Rotation costs ~0.2 ms per call, too much per live batch): v + 2w (u × v) + 2u × (u × v)."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    cx, cy, cz = y * v[2] - z * v[1], z * v[0] - x * v[2], x * v[1] - y * v[0]  # u × v
    return np.column_stack([
        v[0] + 2.0 * (w * cx + y * cz - z * cy),
        v[1] + 2.0 * (w * cy + z * cx - x * cz),
        v[2] + 2.0 * (w * cz + x * cy - y * cx),
    ])  # fmt: skip


def _interp_matrix(knots: np.ndarray, t: np.ndarray) -> sparse.csr_matrix:
    """(M, K) matrix of linear interpolation from knot values to times t (M,)."""
    n = len(knots)
    k = np.clip(np.searchsorted(knots, t, side="right") - 1, 0, n - 2)
    f = (t - knots[k]) / np.maximum(knots[k + 1] - knots[k], 1e-12)
    rows = np.arange(len(t))
    return sparse.csr_matrix(
        (np.concatenate([1 - f, f]), (np.concatenate([rows, rows]), np.concatenate([k, k + 1]))),
        shape=(len(t), n),
    )


def estimate_heading(
    t_ns: np.ndarray,
    q_prox: np.ndarray,
    q_dist: np.ndarray,
    *,
    joint: str,
    anchor_ns: int | None = None,
    params: HeadingParams | None = None,
) -> HeadingResult:
    """δ(t) for a joint (`elbow`, `knee`) from its two segments' orientations (N, 4) wxyz,
    segment -> ENU in the joint's frames (flexion axis Z proximal, long axis Y distal), paired
    on times `t_ns` (N,) ascending; δ(anchor_ns) ≈ 0 (default: the first sample).

    The knots δ_k minimise Σ (constraint_i / noise)² + Σ ((δ_k+1 - δ_k) / (drift knot_s))² +
    (δ(anchor) / anchor)² (scipy least_squares, sparse), started from δ = 0."""
    p = params or HeadingParams()
    if joint not in HEADING_JOINTS:
        raise HeadingError(f"no joint-constraint heading for {joint!r} ({sorted(HEADING_JOINTS)})")
    t = np.asarray(t_ns, dtype=np.int64)
    if len(t) < 2:
        raise HeadingError(f"{joint}: {len(t)} samples, the heading needs at least 2")
    ts = (t - t[0]) * 1e-9
    span = float(ts[-1])
    a, b, c = constraint_terms(np.asarray(q_prox), np.asarray(q_dist), joint=joint)
    # Thinned to sample_hz (neighbouring samples carry the same information).
    keep = np.unique(np.searchsorted(ts, np.arange(0.0, span + 1e-9, 1.0 / p.sample_hz)))
    keep = keep[keep < len(ts)]
    tk, ak, bk, ck = ts[keep], a[keep], b[keep], c[keep]
    n_knots = max(int(np.ceil(span / p.knot_s)), 1) + 1
    knots = np.linspace(0.0, span, n_knots)
    interp = _interp_matrix(knots, tk)
    t_anchor = 0.0 if anchor_ns is None else float(np.clip((anchor_ns - t[0]) * 1e-9, 0, span))
    anchor = _interp_matrix(knots, np.array([t_anchor]))
    diff = sparse.diags(
        [-np.ones(n_knots - 1), np.ones(n_knots - 1)], [0, 1], shape=(n_knots - 1, n_knots)
    )
    w_meas = 1.0 / np.deg2rad(p.noise_deg)
    w_smooth = 1.0 / (np.deg2rad(p.drift_deg_s) * max(knots[1] - knots[0], 1e-9))
    w_anchor = 1.0 / np.deg2rad(p.anchor_deg)

    def residuals(d: np.ndarray) -> np.ndarray:
        di = interp @ d
        r = ak * np.cos(di) + bk * np.sin(di) + ck
        return np.concatenate([w_meas * r, w_smooth * (diff @ d), w_anchor * (anchor @ d)])

    def jacobian(d: np.ndarray) -> sparse.csr_matrix:
        di = interp @ d
        g = w_meas * (bk * np.cos(di) - ak * np.sin(di))
        return sparse.vstack([sparse.diags(g) @ interp, w_smooth * diff, w_anchor * anchor]).tocsr()

    fit = least_squares(residuals, np.zeros(n_knots), jac=jacobian, tr_solver="lsmr")
    return HeadingResult(delta_rad=np.interp(ts, knots, fit.x), information=np.hypot(a, b))


def correct_heading(q_dist: np.ndarray, delta_rad: np.ndarray) -> np.ndarray:
    """The distal orientations (N, 4) turned by δ (N,) about ENU Z: Rz(δ) ⊗ R_EA(distal)."""
    return qmul(from_axis_angle(np.array([0.0, 0.0, 1.0]), np.asarray(delta_rad)), q_dist)


def joint_heading(
    jid: str,
    t_prox: np.ndarray,
    q_prox: np.ndarray,
    t_dist: np.ndarray,
    q_dist: np.ndarray,
    *,
    functional: FunctionalResult | None = None,
    anchor_ns: int | None = None,
    align: Params | None = None,
    params: HeadingParams | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, HeadingResult]:
    """A joint's two segment streams (segment -> ENU, static frames) paired on the distal times
    as the angles pair them (`offline.align_segments`), the distal one heading-corrected:
    (t_ns (M,), q_prox (M, 4), q_dist corrected (M, 4), the estimate). The constraint is
    evaluated in the functional joint frames R_EA K when `functional` is an accepted estimate
    (K in the mirrored space for the left side, as `FunctionalResult` keeps it)."""
    from services.kinematics.offline import align_segments  # offline's pairing, no cycle

    side, joint = split_joint_id(jid)
    t, qp, qd = align_segments(t_prox, q_prox, t_dist, q_dist, params=align)
    kp = kd = None
    if functional is not None and functional.ok:
        kp, kd = functional.k_prox, functional.k_dist
        if side == "left":
            kp, kd = qmirror(kp), qmirror(kd)
    res = estimate_heading(
        t, qp if kp is None else qmul(qp, kp), qd if kd is None else qmul(qd, kd),
        joint=joint.name, anchor_ns=anchor_ns, params=params,
    )  # fmt: skip
    return t, qp, correct_heading(qd, res.delta_rad), res


# --- live -----------------------------------------------------------------------------------
MAG_HOLD_S = 2.0  # `auto`: a segment counts as disturbed this long after its last flagged sample
MAG_KEEP_S = 10.0  # the flagged intervals kept per segment (the aligned samples lag far less)
MAG_TAU_S = 1.0  # `auto`, no disturbance: δ returns to the magnetometer's heading this fast
MAG_RELEASE_DEG = 0.5  # `auto`: back to the magnetometer once it agrees with the constraint


class MagDisturbance:
    """Which segments' orientation filters report a magnetic disturbance, and when (`auto`).

    Fusion sets `FLAG_MAG_DIST` on each segment sample whose filter held the heading on the
    gyroscope (VQF's `magDistDetected`). VQF also sets it from its start until it has accepted
    a reference field (`magRefNorm == 0`: 5 s of turning at ≥ 20 °/s), which is no disturbance:
    there it corrects the heading from the field all along (at half gain), as in
    `magnetometer` mode, and it may never get there (the simulator's upper arm never does, clean
    or not). So a segment's flags count only after its first clean sample (`referenced`: the
    filter had a reference then, and a flag means the field left it). A segment is disturbed at
    time t when any of its counted samples in [t - hold, t] was flagged: a disturbance starts at
    once and ends only after `hold_s` of clean samples, so a flag that flickers does not make
    the heading switch back and forth. Kept as the flagged samples' intervals, merged across
    gaps up to `hold_s` (the same answer, a few intervals per segment), the newest `keep_s` of
    them."""

    __slots__ = ("hold_ns", "keep_ns", "referenced", "runs")

    def __init__(self, *, hold_s: float = MAG_HOLD_S, keep_s: float = MAG_KEEP_S) -> None:
        self.hold_ns = int(hold_s * 1e9)
        self.keep_ns = int(keep_s * 1e9)
        self.runs: dict[str, tuple[list[int], list[int]]] = {}  # segment -> (starts, ends)
        self.referenced: dict[str, int] = {}  # segment -> time of its first clean sample

    def push(self, segment: str, t_ns: np.ndarray, flags: np.ndarray) -> None:
        """A segment's samples: times (N,) ns ascending, their `SEGMENT` flags (N,)."""
        dist = (np.asarray(flags) & FLAG_MAG_DIST) != 0
        t_all = np.asarray(t_ns, dtype=np.int64)
        ref = self.referenced.get(segment)
        clean = np.flatnonzero(~dist)
        if len(clean) and (ref is None or int(t_all[clean[0]]) < ref):  # (< ref: late samples)
            ref = self.referenced[segment] = int(t_all[clean[0]])
        if ref is None:
            return  # no reference field yet: nothing to be disturbed from
        hit = np.flatnonzero(dist & (t_all > ref))
        if not len(hit):
            return
        ft = t_all[hit]
        cut = np.flatnonzero(np.diff(ft) > self.hold_ns)
        starts = ft[np.concatenate([[0], cut + 1])].tolist()
        ends = ft[np.concatenate([cut, [len(ft) - 1]])].tolist()
        s, e = self.runs.setdefault(segment, ([], []))
        if e and s[-1] <= starts[0] and starts[0] - e[-1] <= self.hold_ns:
            e[-1] = max(e[-1], ends[0])  # the newest interval goes on
            starts, ends = starts[1:], ends[1:]
        s += starts
        e += ends
        if len(s) > 1 and any(b < a for a, b in itertools.pairwise(s)):  # late samples
            order = sorted(range(len(s)), key=s.__getitem__)
            s[:], e[:] = [s[i] for i in order], [e[i] for i in order]
        old = max(e) - self.keep_ns
        while len(s) > 1 and e[0] < old:
            del s[0], e[0]

    def disturbed(self, segments: tuple[str, ...], t_ns: np.ndarray) -> np.ndarray:
        """(M,) bool: any of `segments` disturbed at times `t_ns` (M,) ns (class docstring).
        The intervals are more than `hold` apart, so the last one starting by t decides."""
        t = np.asarray(t_ns, dtype=np.int64)
        out = np.zeros(len(t), dtype=bool)
        for seg in segments:
            run = self.runs.get(seg)
            if not run or not run[0]:
                continue
            s, e = np.asarray(run[0]), np.asarray(run[1])
            k = np.searchsorted(s, t, side="right") - 1
            out |= (k >= 0) & (e[np.maximum(k, 0)] >= t - self.hold_ns)
        return out


@dataclass(frozen=True)
class LiveHeadingParams:
    """The live filter: δ moves at a rate that decays with `rate_tau_s` (a disturbance coming
    in turns a 9D heading at a steady ~1°/s for seconds, which a plain random walk of δ trails
    by a degree), with random walks on δ (`walk_deg_sqrt_s`, °/√s: the 6D drift) and on the
    rate (`rate_walk_deg_s`, °/s/√s); each sample's constraint has `noise_deg` of error at
    `sample_hz` (denser samples count proportionally less: neighbours carry the same
    information), and δ starts at 0 ± `start_deg` (rate 0 ± `start_rate_deg_s`) at the static
    calibration (both frames agree there). `auto` without a disturbance: the applied δ decays
    to 0 with `mag_tau_s` (the magnetometer's heading) while the constraint's δ is still
    estimated; after a disturbance, on a pair with a segment whose filter had no reference
    field, the constraint stays until |δ| ≤ `release_deg` (the magnetometer's heading agrees
    with it again)."""

    walk_deg_sqrt_s: float = 0.2
    noise_deg: float = 0.5
    sample_hz: float = 10.0
    start_deg: float = 0.1
    mag_tau_s: float = MAG_TAU_S
    release_deg: float = MAG_RELEASE_DEG
    rate_walk_deg_s: float = 0.5
    rate_tau_s: float = 3.0
    start_rate_deg_s: float = 0.1


# Per joint where the defaults are not the best (measured, docs/benchmarks.md): the simulator's
# knee read 0.01-0.03° more tibial rotation with δ's rate in the state, clean or disturbed, so
# it keeps δ a plain random walk.
LIVE_HEADING_PARAMS: dict[str, LiveHeadingParams] = {
    "knee": LiveHeadingParams(walk_deg_sqrt_s=0.4, rate_walk_deg_s=0.0, start_rate_deg_s=0.0),
}


class LiveHeading:
    """The joint-constraint heading of one joint, causal (kinematics): a Gauss-Newton / Kalman
    update of (δ, its rate) per batch of aligned samples, O(batch) numpy, no history kept. The
    batch's samples are corrected with the δ that includes them.

    With `mag` (the bed's `MagDisturbance`, `auto`) and the joint's two `segments`, a batch
    during which either segment is disturbed engages the constraint (its δ applied);
    otherwise the magnetometer's heading is trusted: the applied δ (`applied_rad`) returns to
    0 (time constant `mag_tau_s`, no jump) while δ is still estimated from every batch, so
    that a disturbance starts from the constraint's current δ (the magnetometer's relative
    heading is itself ~1° off on the simulator: restarting δ at 0 ± `start_deg` when a flag
    rose cost that much for seconds). The
    constraint is released when the disturbance is over: at once if both segments' filters
    had a reference field (VQF held their headings on the gyroscope meanwhile, so they are
    right again), else only once |δ| ≤ `release_deg`: a filter without a reference corrects
    from the field all along (at half gain), its heading followed the disturbance in and comes
    back at that gain (on the simulator's upper arm ~30 s to within 1°). `constrained` counts
    the samples corrected from the constraint, `magnetic` the others."""

    __slots__ = (
        "applied_rad",
        "constrained",
        "cov",
        "delta_rad",
        "engaged",
        "joint",
        "mag",
        "magnetic",
        "p",
        "segments",
        "state",
        "t_ns",
        "var",
    )

    def __init__(
        self,
        joint: str,
        *,
        params: LiveHeadingParams | None = None,
        mag: MagDisturbance | None = None,
        segments: tuple[str, str] | None = None,
    ) -> None:
        if joint not in HEADING_JOINTS:
            raise HeadingError(f"no joint-constraint heading for {joint!r}")
        if mag is not None and segments is None:
            raise HeadingError(f"{joint}: auto heading needs the joint's two segments")
        self.joint = joint
        self.p = params or LIVE_HEADING_PARAMS.get(joint) or LiveHeadingParams()
        self.delta_rad = 0.0
        self.var = np.deg2rad(self.p.start_deg) ** 2
        self.state = (0.0, 0.0)  # (δ rad, its rate rad/s)
        # (a floor: with no rate at all, as δ alone, the covariance stays invertible)
        rate_var = float(np.deg2rad(max(self.p.start_rate_deg_s, 1e-6)) ** 2)
        self.cov = ((float(self.var), 0.0), (0.0, rate_var))  # of (δ, rate)
        self.t_ns: int | None = None
        self.mag = mag
        self.segments = segments or ("", "")
        self.constrained = 0
        self.magnetic = 0
        self.engaged = False  # `auto`: the constraint in force (a disturbance, not yet over)
        self.applied_rad = 0.0  # the δ applied to the last batch (`auto`: 0 on the magnetometer)

    def update(
        self,
        t_ns: np.ndarray,
        q_prox: np.ndarray,
        q_dist: np.ndarray,
        *,
        k_prox: np.ndarray | None = None,
        k_dist: np.ndarray | None = None,
    ) -> np.ndarray:
        """The distal orientations (M, 4) heading-corrected, after updating δ with this batch
        (times (M,) ns ascending, segment -> ENU; K: the joint frames in real space, if any)."""
        if len(t_ns) == 0:
            return q_dist
        p = self.p
        t_last = int(t_ns[-1])
        dt = max(t_last - self.t_ns, 0) * 1e-9 if self.t_ns is not None else 0.0
        self.t_ns = t_last
        # The constraint's δ is estimated on every batch, `auto` too while the magnetometer's
        # heading is in force (then only kept, not applied), so a disturbance finds it
        # converged: the magnetometer's own relative heading is ~1° off on the simulator,
        # which a δ restarted at 0 ± start_deg took the disturbance's length to learn.
        disturbed = self.mag is not None and bool(self.mag.disturbed(self.segments, t_ns).any())
        self._constrain(t_ns, q_prox, q_dist, k_prox=k_prox, k_dist=k_dist, dt=dt)
        if self.mag is not None:
            if disturbed:
                self.engaged = True
            elif self.engaged and (
                all(seg in self.mag.referenced for seg in self.segments)
                or abs(self.delta_rad) <= np.deg2rad(p.release_deg)
            ):
                self.engaged = False
        if self.mag is not None and not self.engaged:
            self.magnetic += len(t_ns)
            self.applied_rad *= float(np.exp(-dt / p.mag_tau_s))
            if self.applied_rad == 0.0:
                return q_dist
            return correct_heading(q_dist, np.full(len(t_ns), self.applied_rad))
        self.constrained += len(t_ns)
        self.applied_rad = self.delta_rad
        return correct_heading(q_dist, np.full(len(t_ns), self.delta_rad))

    def _constrain(
        self,
        t_ns: np.ndarray,
        q_prox: np.ndarray,
        q_dist: np.ndarray,
        *,
        k_prox: np.ndarray | None,
        k_dist: np.ndarray | None,
        dt: float,
    ) -> None:
        """δ, its rate and their covariance updated from one batch's constraint: predict
        (δ += rate dt, the rate decays with `rate_tau_s`; random walks on both), then a
        Gauss-Newton step of the batch's constraint about the prediction."""
        p = self.p
        d0, v0 = self.state
        (s00, s01), (_, s11) = self.cov
        if dt > 0.0:  # predict; 2×2 in plain floats (numpy's per-call cost is the batch's)
            f = float(np.exp(-dt / p.rate_tau_s)) if p.rate_tau_s > 0 else 0.0
            d0, v0 = d0 + dt * v0, f * v0
            s00, s01, s11 = (
                s00 + 2.0 * dt * s01 + dt * dt * s11 + np.deg2rad(p.walk_deg_sqrt_s) ** 2 * dt,
                f * (s01 + dt * s11),
                f * f * s11 + np.deg2rad(p.rate_walk_deg_s) ** 2 * dt,
            )
        qp = q_prox if k_prox is None else qmul(q_prox, k_prox)
        qd = q_dist if k_dist is None else qmul(q_dist, k_dist)
        a, b, c = constraint_terms(qp, qd, joint=self.joint)
        rate = (
            len(t_ns) / max((int(t_ns[-1]) - int(t_ns[0])) * 1e-9, 1e-3)
            if len(t_ns) > 1
            else p.sample_hz
        )
        w = min(p.sample_hz / rate, 1.0) / np.deg2rad(p.noise_deg) ** 2
        det = s00 * s11 - s01 * s01
        i00, i01, i11 = s11 / det, -s01 / det, s00 / det  # the prior's information
        d, v = d0, v0
        for _ in range(2):  # Gauss-Newton about the prior; the second step is a refinement
            r = a * np.cos(d) + b * np.sin(d) + c
            h = b * np.cos(d) - a * np.sin(d)
            j00 = i00 + w * float(h @ h)  # the posterior's information (j01 = i01, j11 = i11)
            g0 = i00 * (d - d0) + i01 * (v - v0) + w * float(h @ r)
            g1 = i01 * (d - d0) + i11 * (v - v0)
            jdet = j00 * i11 - i01 * i01
            d, v = d - (i11 * g0 - i01 * g1) / jdet, v - (j00 * g1 - i01 * g0) / jdet
        self.state = (float(d), float(v))
        self.cov = ((i11 / jdet, -i01 / jdet), (-i01 / jdet, j00 / jdet))
        self.delta_rad, self.var = float(d), i11 / jdet


def live_heading(
    joint: str,
    mode: str,
    *,
    t_ns: int | None = None,
    mag: MagDisturbance | None = None,
    segments: tuple[str, str] | None = None,
) -> LiveHeading | None:
    """A joint's live heading filter for a bed's `heading` mode (None: the filter's heading),
    δ = 0 at `t_ns` (the static calibration; None: its first batch). `auto` switches on the
    segments' disturbance flags in `mag` (the bed's `MagDisturbance`; without it `auto` is
    `joint`)."""
    if mode == "magnetometer" or joint not in HEADING_JOINTS:
        return None
    h = LiveHeading(joint, mag=mag if mode == "auto" else None, segments=segments)
    h.t_ns = t_ns
    return h
