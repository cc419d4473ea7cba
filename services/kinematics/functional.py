"""Functional calibration of a joint frame from the movements themselves (pure).

One implementation for every joint with a functional movement; `JOINT_SPECS` holds what differs
per joint (the hinge axis and the reading that cuts repetitions, whether the distal segment's
long-axis rotation is observed, the movement thresholds, the names in reasons): the elbow
(flexion about Z, pronation about the forearm's Y), the knee (flexion about Z read negative,
tibial rotation about the shank's Y), the wrist (palmar flexion about X; hinge only) and the
shoulder (a pendulum swing, flexion-extension about Z, fixes the rotation about the humerus'
and the thorax's long axes; hinge only). The text below is written for the elbow; for another
joint read its hinge for "flexion", its segments for "upper arm" and "forearm", and for the
wrist X for Z (its heading α turns X, not Z, onto the axis' XZ projection).

The static pose (paper eq. 1-13) fixes each segment frame's tilt from gravity, but not its
rotation about the segment's long (vertical) axis: fusion takes that heading from the reference
forearm's nominal mount, so a mounting error about the long axis survives, and the two sensors'
headings at the calibration instant differ by the orientation filter's error. Both reach the
angles, worst in pronation, where flexion leaks in. The elbow's flexion axis is perpendicular to
both long axes, so observing it in each segment's frame fixes exactly those two rotations.

With R = R_rel' (static-calibrated, mirrored for the left side, see `angles.joint_frame_quat`)
sampled at keyframes t_k (`lag_s` apart):

    spatial increment  ω_p Δt = rotvec(R_{k+1} R_k⁻¹)   in the upper-arm (proximal) frame
    body increment     ω_d Δt = rotvec(R_k⁻¹ R_{k+1})   in the forearm (distal) frame

The flexion axis is fixed in both frames during flexion (at a constant forearm rotation), the
pronation axis (the forearm's long axis) in the forearm frame. The stream is cut into
repetitions by the static-frame reading: a flexion repetition is an excursion of flexion above
`flexion_low_deg` rising `min_flexion_range_deg` above the rest before it, within `max_rep_s`;
a pronation stroke likewise of |pronation| above `pronation_low_deg` (a pronation-supination
cycle is two strokes). Each repetition keeps the scatter matrix Σ v vᵀ of its increments near
the prior axis (Z for flexion, Y for pronation, within `cone_deg`, faster than `min_speed_dps`);
an axis is the principal eigenvector of the pooled scatter (= SVD of the stacked increments, no
centring), signed like its prior, and each repetition's own axis measures its repeatability.

Stage 1, flexion (accepted after `min_flexion_reps` repetitions, 1: at the end of the first):
the joint frames keep the static Y (long axes) and take Z from the flexion axis, projected
perpendicular to Y, in each segment: K_p = Ry(α_p), K_d = Ry(α_d), α = atan2(a_x, a_z) of the
upper-arm (spatial) and forearm (body) flexion axis. The pronation zero is thus where both
segments' flexion axes coincide; the calibration pose then reads the pronation of
K_p⁻¹ S0 K_d (α_d - α_p after a static calibration, S0 = identity: the two sensors' heading
disagreement there), bounded by `max_zero_shift_deg` (more means the forearm was turned during
the flexions, or a wrong estimate). The forearm's α_d comes from its own gyroscope (body
increments) and is the sharper one; α_p goes through the filter's relative orientation.

Stage 2, pronation (after `min_pronation_reps` strokes): the forearm's Y becomes the pronation
axis a_y and X = a_y × a_d (Z the forearm's flexion axis made perpendicular to it; with a_y = Y
this is stage 1's K_d); then the upper arm turns about its Z so that flexion still reads 0 in
the calibration pose: K_p ← K_p Rz(e0), e = euler_ZXY(K_p⁻¹ S0 K_d). It is applied only if the
tilt of a_y off the static Y is significant (below) and makes the movement consistent: the
summed off-axis (cross-talk) energy fraction of the pronation strokes about K_d Y and of the
forearm's flexions about K_d Z drops by `min_consistency_gain`. The upper arm's tilt is not
estimated (it reaches flexion and pronation only to second order).

Angles are read from K_p⁻¹ R K_d (`angles.joint_frame_quat(correction=...)`).

Guard (otherwise the static frames stay): per axis a dominant direction (second/first singular
value <= `max_axis_ratio`), repetitions whose own axis is more than `max_spread_deg` off the
pooled one left out (an odd movement), but no more than `max_outlier_fraction` of them,
the axis within `max_correction_deg` of the static one (a bigger one means a wrong assignment,
not a mounting error). Significance instead of a fixed floor: a rotation x (α_p, α_d or the tilt)
is applied only if |x| >= `significance` · σ, σ² = s²/n + σ_f², with s the repetition-to-
repetition standard deviation of x over n repetitions (for the first repetition alone, n = 2:
its rising and falling halves, the scatter up to its peak and after it, two measurements of
the axis, so the estimate can be accepted at the end of the first flexion) and σ_f the
accuracy of what it is measured with: `heading_noise_deg` for α_d (one gyroscope),
`upper_heading_noise_deg` for α_p (the filter's relative heading, which also wanders over a
session), `tilt_noise_deg` for the tilt (the static Y carries the filter's tilt error in the
calibration window). An insignificant α is left at 0 (that segment keeps its static frame);
if nothing is significant the estimate is refused and the static frames stay, so a
well-mounted session is not made worse.

The first repetition while it rises (`progressive_range_deg` > 0; 20° by default): until
`min_flexion_reps` are complete, each time the open flexion excursion rises through
`progressive_range_deg` + k `progressive_step_deg` above its rest (a checkpoint: data time,
`evidence_ns`), the estimate is made from it up to there, with the movement's start below
`flexion_low_deg` (its usable increments of the `progressive_lead_s` before the excursion
opened). Its significance takes each increment's direction as a measurement of the axis
(n = their count in σ² = s²/n + σ_f²; two halves of a few increments each gave z >= 3 by
chance), with the same guard. Checkpoints are estimated in order until one is accepted (no
more in that excursion), so the outcome does not depend on how the stream was chunked or
when the attempts ran. What a rise gave is withdrawn (`not_significant`, the pipeline's
withdrawal) if the excursion ends without becoming a repetition or the completed repetition
is refused. A long-axis error leaks into the long-axis angle the more the joint is bent (the
knee's tibial rotation at 90° reads it nearly whole), so the first curl's upper half is what
a live session otherwise loses. The one-shot `estimate_joint` uses completed repetitions only.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from schemas.quat import (
    from_axis_angle,
    from_matrix,
    qangle,
    qconj,
    qmul,
    qrotvec,
    to_rotation,
)

X_AXIS, Y_AXIS, Z_AXIS = np.eye(3)
IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
MAX_REPS = 200  # per kind: the newest repetitions are kept (5-10 minutes of exercise)
DIGEST_SAMPLES = 256  # queued samples are turned into increments in chunks this large


@dataclass(frozen=True)
class FunctionalParams:
    """Tuning of the estimate (defaults suit the Table 4 protocol at 30-120 Hz).

    `lag_s` spacing of the keyframes an increment is taken over, s; `min_speed_dps` increments
    slower than this are ignored, °/s; `cone_deg` half-angle of the cone around the prior axis;
    `max_gap_s` keyframes further apart (a hole in the stream) end a repetition unused.
    Repetitions: `flexion_low_deg`, `min_flexion_range_deg`, `pronation_low_deg`,
    `min_pronation_range_deg`, `max_rep_s`, `min_flexion_reps`, `min_pronation_reps` (module
    docstring). Guard: `max_axis_ratio`, `max_spread_deg`, `max_outlier_fraction`,
    `max_correction_deg`,
    `max_zero_shift_deg`, `significance`, `heading_noise_deg`, `upper_heading_noise_deg`,
    `tilt_noise_deg` (degrees); `min_consistency_gain` the cross-talk drop stage 2 needs.
    `progressive_range_deg`, `progressive_step_deg`: the estimate of the first repetition while
    it rises (module docstring).
    """

    lag_s: float = 0.05
    min_speed_dps: float = 20.0
    cone_deg: float = 30.0
    max_gap_s: float = 0.2
    flexion_low_deg: float = 20.0
    min_flexion_range_deg: float = 60.0
    pronation_low_deg: float = 10.0
    min_pronation_range_deg: float = 40.0
    max_rep_s: float = 10.0
    # 1: the first repetition's significance takes the scatter between its rising and falling
    # halves (from the second on, repetition to repetition); 2 kept the first ~3 s of movement
    # longer in the static frames, 3 another ~3 s, neither safer at 0° mounting.
    min_flexion_reps: int = 1
    min_pronation_reps: int = 4
    # Before `min_flexion_reps` are complete, the open repetition is estimated from as it
    # rises: at `progressive_range_deg` above its rest and every `progressive_step_deg` more
    # (0 = off); its significance from its increments' directions (module docstring). A
    # long-axis error leaks into the knee's tibial rotation more the more it is bent, so the
    # first curl's upper half is what a live session loses. The pipeline stages an estimate
    # at `FunctionalCalibrator.evidence_ns` + its apply delay (data time: a rising repetition
    # has no end time to stage it after); 20 is the measured setting (docs/joints.md).
    progressive_range_deg: float = 20.0
    progressive_step_deg: float = 10.0
    # The rising estimate also takes the movement's start below `flexion_low_deg` (the usable
    # increments of this long before the excursion opened): the 30° checkpoint then has the
    # rise from the rest, not only from 20°.
    progressive_lead_s: float = 0.5
    max_axis_ratio: float = 0.25
    max_spread_deg: float = 2.0
    max_outlier_fraction: float = 0.25
    max_correction_deg: float = 15.0
    max_zero_shift_deg: float = 1.5
    significance: float = 3.0
    heading_noise_deg: float = 0.1
    upper_heading_noise_deg: float = 0.15
    tilt_noise_deg: float = 0.25
    min_consistency_gain: float = 0.25


@dataclass(frozen=True)
class JointSpec:
    """What one joint's functional calibration observes (a row of `JOINT_SPECS`).

    `sequence` the joint's Euler sequence (`schemas.joints`): its first angle turns about
    `hinge_axis` (X or Z of the static joint frame) and is the hinge reading times
    `hinge_sign` (positive = the clinical flexion); its third turns about the distal Y (every
    sequence here ends in Y). `axial`: the distal segment's rotation about its long axis (the
    third angle, |reading|) is observed too (stage 2; a Z hinge only). `params` the movement
    thresholds of `FunctionalParams` that differ from the elbow's. The names go into reasons.
    """

    sequence: str
    hinge_axis: tuple[float, float, float]
    hinge_sign: int
    axial: bool
    proximal_name: str
    distal_name: str
    hinge_name: str = "flexion"
    axial_name: str = "pronation"
    params: dict[str, float] = field(default_factory=dict)

    @property
    def hinge(self) -> np.ndarray:
        return np.asarray(self.hinge_axis, dtype=np.float64)


JOINT_SPECS: dict[str, JointSpec] = {
    "elbow": JointSpec("ZXY", (0.0, 0.0, 1.0), +1, True, "upper arm", "forearm"),
    # Knee flexion turns the shank backwards (negative about Z); tibial rotation at ~90° knee
    # flexion spans ~50°, so its strokes are shorter than the forearm's.
    "knee": JointSpec(
        "ZXY",
        (0.0, 0.0, 1.0),
        -1,
        True,
        "thigh",
        "shank",
        axial_name="tibial rotation",
        params={"pronation_low_deg": 8.0, "min_pronation_range_deg": 20.0},
    ),
    # Palmar flexion about X (the palm faces the body); deviation is no long-axis rotation and
    # the hand's long-axis rotation is the forearm's pronation: hinge only.
    "wrist": JointSpec(
        "XZY",
        (1.0, 0.0, 0.0),
        +1,
        False,
        "forearm",
        "hand",
        params={"flexion_low_deg": 15.0, "min_flexion_range_deg": 40.0},
    ),
    # A pendulum swing (forward ~35°, back ~25°) about the mediolateral axis; abduction or
    # humeral rotation are not used.
    "shoulder": JointSpec(
        "ZXY",
        (0.0, 0.0, 1.0),
        +1,
        False,
        "thorax",
        "upper arm",
        hinge_name="swing",
        params={"flexion_low_deg": 10.0, "min_flexion_range_deg": 25.0},
    ),
}


def joint_params(joint: str, params: FunctionalParams | None = None) -> FunctionalParams:
    """`params` (default tuning) with `joint`'s movement thresholds (`JointSpec.params`)."""
    return replace(params or FunctionalParams(), **JOINT_SPECS[joint].params)


@dataclass(frozen=True)
class AxisEstimate:
    """One functional axis: `axis` (3,) unit in its segment frame and the evidence for it."""

    axis: np.ndarray
    rep_axes: np.ndarray  # (n, 3) each repetition's own axis, signed like `axis`
    excitation_deg: float  # total rotation of the increments used
    increments: int
    axis_ratio: float  # second / first singular value (0 = a perfect hinge)
    spread_deg: float  # largest angle between a kept repetition's axis and the pooled one
    from_prior_deg: float  # angle to the static-calibrated axis
    outliers: int = 0  # repetitions left out: their axis was > max_spread_deg off

    @property
    def reps(self) -> int:
        """Repetitions used (outliers not counted)."""
        return len(self.rep_axes)

    def problems(self, name: str, p: FunctionalParams) -> list[str]:
        out = []
        if self.axis_ratio > p.max_axis_ratio:
            out.append(f"{name}: no dominant axis (ratio {self.axis_ratio:.2f})")
        if self.outliers > p.max_outlier_fraction * (self.reps + self.outliers):
            out.append(
                f"{name}: axis not repeatable ({self.outliers} of {self.reps + self.outliers} "
                f"repetitions more than {p.max_spread_deg:g}° off)"
            )
        if self.from_prior_deg > p.max_correction_deg:
            out.append(f"{name}: axis {self.from_prior_deg:.1f}° from the static frame")
        return out


@dataclass(frozen=True)
class Significance:
    """A rotation estimate `value_deg`, its uncertainty `sigma_deg` and z = |value| / sigma."""

    value_deg: float
    sigma_deg: float

    @property
    def z(self) -> float:
        return abs(self.value_deg) / self.sigma_deg if self.sigma_deg > 0 else np.inf

    def __str__(self) -> str:
        return f"{self.value_deg:+.2f}° ± {self.sigma_deg:.2f}° (z {self.z:.1f})"


@dataclass(frozen=True)
class FunctionalResult:
    """Outcome: `ok` with the corrections (K_p, K_d) (4,) wxyz, or the `reason` it was refused.

    `stage` "flexion" (long-axis rotations only) or "pronation" (refined with the forearm's
    long axis); `refine_reason` why the refinement was not applied (None if it was, or if
    there is no pronation movement yet). The axes: `flexion` in the forearm frame, `upper` the
    flexion axis in the upper-arm frame, `pronation` in the forearm frame.
    """

    ok: bool
    reason: str | None = None
    k_prox: np.ndarray = field(default_factory=lambda: IDENTITY.copy())
    k_dist: np.ndarray = field(default_factory=lambda: IDENTITY.copy())
    flexion: AxisEstimate | None = None
    pronation: AxisEstimate | None = None
    upper: AxisEstimate | None = None
    stage: str | None = None
    heading_upper: Significance | None = None
    heading_fore: Significance | None = None
    tilt: Significance | None = None
    refine_reason: str | None = None
    not_significant: bool = False  # refused because no rotation is significant (enough data)

    @property
    def correction(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(K_p, K_d) for `angles.joint_angles(correction=...)`, or None when refused."""
        return (self.k_prox, self.k_dist) if self.ok else None

    @property
    def correction_deg(self) -> tuple[float, float]:
        """Rotation angles of K_p and K_d, degrees."""
        return float(np.rad2deg(qangle(self.k_prox))), float(np.rad2deg(qangle(self.k_dist)))


# --- increments and repetitions ---------------------------------------------------------------
def keyframes(t_ns: np.ndarray, *, lag_s: float, origin_ns: int) -> np.ndarray:
    """Indices (K,) of the first sample in each `lag_s` bin counted from `origin_ns`."""
    lag_ns = max(int(lag_s * 1e9), 1)
    b = (np.asarray(t_ns, dtype=np.int64) - origin_ns) // lag_ns
    return np.flatnonzero(np.concatenate([[True], np.diff(b) > 0]))


def _cone(
    v: np.ndarray, norm: np.ndarray, fast: np.ndarray, prior: np.ndarray, cos_cone: float
) -> np.ndarray:
    """Mask (M,) of increments `v` (M, 3) (norms (M,)) that are `fast` and within the cone of
    half-angle acos(`cos_cone`) around `prior` (3,)."""
    return fast & (np.abs(v @ prior) >= cos_cone * norm)


@dataclass(frozen=True)
class AxisRepetition:
    """One repetition's evidence: per increment stream k, scatter Σ v vᵀ (k, 3, 3) rad², total
    rotation (k,) rad and count (k,); `t_end_ns` when it ended; `peak_deg` its peak reading."""

    scatter: np.ndarray
    excitation: np.ndarray
    count: np.ndarray
    t_end_ns: int
    peak_deg: float
    # (2, k, 3, 3) the scatter up to the peak and after it (rising, falling): two measurements
    # of the axis within one repetition, the first repetition's significance
    halves: np.ndarray | None = None
    half_count: np.ndarray | None = None  # (2, k)
    # A rising repetition's (`Repetitions.partial`) per stream: the direction of each of its
    # increments (n_k, 3), each a measurement of the axis (its significance)
    part_axes: tuple[np.ndarray, ...] | None = None
    # (k, 3, 3) eigenvectors of each stream's scatter (principal axis the last column): a
    # repetition never changes, so its own axis is solved once, not at every estimate
    eigvecs: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "eigvecs", np.linalg.eigh(self.scatter)[1])


@dataclass(frozen=True)
class RepStack:
    """Repetitions' evidence stacked (n first), in order: `scatter` (n, k, 3, 3), `eigvecs`
    (n, k, 3, 3), `excitation` (n, k), `count` (n, k), `t_end_ns` (n,)."""

    scatter: np.ndarray
    eigvecs: np.ndarray
    excitation: np.ndarray
    count: np.ndarray
    t_end_ns: np.ndarray

    def __len__(self) -> int:
        return len(self.t_end_ns)

    @staticmethod
    def of(reps: list[AxisRepetition]) -> RepStack:
        return RepStack(
            np.stack([r.scatter for r in reps]),
            np.stack([r.eigvecs for r in reps]),
            np.stack([r.excitation for r in reps]),
            np.stack([r.count for r in reps]),
            np.asarray([r.t_end_ns for r in reps], dtype=np.int64),
        )

    def plus(self, rep: AxisRepetition) -> RepStack:
        """These and `rep` after them."""
        one = RepStack.of([rep])
        return RepStack(
            *(np.concatenate([a, b]) for a, b in zip(self.fields(), one.fields(), strict=True))
        )

    def fields(self) -> tuple[np.ndarray, ...]:
        return (self.scatter, self.eigvecs, self.excitation, self.count, self.t_end_ns)

    def scatter_sum(self, stream: int) -> np.ndarray:
        """Σ of the scatters of `stream` (3, 3), added in order from 0 (as Python's `sum`)."""
        s = self.scatter[:, stream]
        return np.cumsum(np.concatenate([np.zeros((1, 3, 3)), s]), axis=0)[-1]


class _RepBuffer:
    """The newest `MAX_REPS` completed repetitions' arrays (as `Repetitions.done`), appended in
    O(1) amortised and read as contiguous slices (no restacking per estimate)."""

    def __init__(self, streams: int) -> None:
        cap = 2 * MAX_REPS
        self._a = (
            np.zeros((cap, streams, 3, 3)),
            np.zeros((cap, streams, 3, 3)),
            np.zeros((cap, streams)),
            np.zeros((cap, streams), dtype=np.int64),
            np.zeros(cap, dtype=np.int64),
        )
        self._lo = self._hi = 0

    def append(self, rep: AxisRepetition) -> None:
        if self._hi == len(self._a[4]):  # full: move the kept ones to the front
            n = self._hi - self._lo
            for a in self._a:
                a[:n] = a[self._lo : self._hi]
            self._lo, self._hi = 0, n
        i = self._hi
        for a, v in zip(
            self._a,
            (rep.scatter, rep.eigvecs, rep.excitation, rep.count, rep.t_end_ns),
            strict=True,
        ):
            a[i] = v
        self._hi += 1
        if self._hi - self._lo > MAX_REPS:
            self._lo += 1

    def stack(self) -> RepStack:
        return RepStack(*(a[self._lo : self._hi] for a in self._a))


class Repetitions:
    """Cuts a reading (deg) into excursions above `low_deg` and keeps those that rise at least
    `min_range_deg` above the rest before them within `max_ns`, each with the scatter of
    `streams` increment streams (streaming: state carries over between `feed` calls).

    With `checkpoint_deg` > 0, until `checkpoint_reps` are complete: each time the open
    excursion rises through `checkpoint_deg` + k `checkpoint_step_deg` above its rest, the
    repetition so far (ending at that pair; `part_axes` its increments' directions, with those
    of the movement's start below `low` over `lead_ns`) is queued in `partials`, until one is
    `settled` (accepted: no more checkpoints) or the excursion ends. `events` counts
    completions, checkpoints and the end of an excursion that had one without becoming a
    repetition."""

    def __init__(
        self,
        *,
        low_deg: float,
        min_range_deg: float,
        max_ns: int,
        streams: int,
        checkpoint_deg: float = 0.0,
        checkpoint_step_deg: float = 10.0,
        checkpoint_reps: int = 1,
        lead_ns: int = 0,
    ) -> None:
        self.low = low_deg
        self.min_range = min_range_deg
        self.max_ns = max_ns
        self.streams = streams
        self.checkpoint = checkpoint_deg
        self.checkpoint_step = max(checkpoint_step_deg, 1e-6)
        self.checkpoint_reps = checkpoint_reps
        self.lead_ns = lead_ns
        # The usable increments of the last `lead_ns` below `low` (the movement's start before
        # the excursion opens), per stream: (end times, increments) chunks; `partials` only.
        self._lead: list[list[tuple[np.ndarray, np.ndarray]]] = [[] for _ in range(streams)]
        self.done: deque[AxisRepetition] = deque(maxlen=MAX_REPS)
        self._buf = _RepBuffer(streams)  # `done` as arrays
        self.completed = 0  # ever, including forgotten ones
        self.events = 0
        self.partials: list[AxisRepetition] = []  # the open excursion's, not yet estimated
        self.settled: AxisRepetition | None = None  # the open excursion's accepted one
        self.ended_ns = 0  # when the latest excursion that had a checkpoint ended
        self.open = False
        self._rest = np.inf  # lowest reading since the last excursion
        self._last_ns = 0
        self._reset_run()

    def stack(self) -> RepStack:
        """`done` as arrays (views: valid until the next repetition completes)."""
        return self._buf.stack()

    @property
    def progressive(self) -> bool:
        """Checkpoints are taken: fewer than `checkpoint_reps` repetitions completed so far."""
        return self.checkpoint > 0 and self.completed < self.checkpoint_reps

    def rising(self, t_ns: int) -> bool:
        """Checkpoints may come at `t_ns`: progressive, none accepted in the open excursion,
        and that not older than `max_ns` (it could not become a repetition any more)."""
        return (
            self.progressive
            and self.settled is None
            and not (self.open and t_ns - self._start_ns > self.max_ns)
        )

    def _reset_run(self) -> None:
        self._start_ns = 0
        self._peak = -np.inf
        self._s = np.zeros((self.streams, 3, 3))
        self._exc = np.zeros(self.streams)
        self._n = np.zeros(self.streams, dtype=np.int64)
        self._halves = np.zeros((2, self.streams, 3, 3))  # up to the peak so far, after it
        self._half_n = np.zeros((2, self.streams), dtype=np.int64)
        self._incs: list[list[np.ndarray]] = [[] for _ in range(self.streams)]  # progressive
        self._level = 0  # checkpoints this excursion has passed
        self._snapped = False  # it had a checkpoint
        self.partials, self.settled = [], None

    def feed(
        self,
        t_ns: np.ndarray,
        value: np.ndarray,
        ok: np.ndarray,
        vecs: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    ) -> None:
        """Pairs (M,): end time ns, reading at the end deg, no gap before it; per stream the
        increments (M, 3) rad, their norms (M,) rad and which to use (M,) bool."""
        if len(t_ns) == 0:
            return
        inside = ok & (value > self.low)
        if not self.open and not inside.any():  # the common case: resting, or other movement
            if ok.any():
                self._rest = min(self._rest, float(value[ok].min()))
            if self.lead_ns and self.progressive:
                self._keep_lead(t_ns, vecs, 0, len(t_ns))
            self._last_ns = int(t_ns[-1])
            return
        flips = np.flatnonzero(inside[1:] != inside[:-1]) + 1
        bounds = np.concatenate([[0], flips, [len(t_ns)]])
        for a, b in itertools.pairwise(bounds.tolist()):
            if not inside[a]:
                if self.open:  # the run ended at a: below the threshold, or a gap (unusable)
                    self._close(int(t_ns[a - 1]) if a > 0 else self._last_ns, bool(ok[a]))
                good = ok[a:b]
                if good.any():
                    self._rest = min(self._rest, float(value[a:b][good].min()))
                if self.lead_ns and self.progressive:
                    self._keep_lead(t_ns, vecs, a, b)
                continue
            if not self.open:
                self.open = True
                self._reset_run()
                self._start_ns = int(t_ns[a])
                if self.progressive:  # the movement's start below `low` leads the excursion
                    since = self._start_ns - self.lead_ns
                    for k in range(self.streams):
                        self._incs[k] = [u[tl >= since] for tl, u in self._lead[k]]
                self._lead = [[] for _ in range(self.streams)]
            track = self.progressive and self.settled is None
            young = (t_ns[a:b] - self._start_ns <= self.max_ns) if track else None
            cps = self._checkpoints(value[a:b], young) if track else []
            j = int(np.argmax(value[a:b]))
            split = 0  # increments [a, a + split) rise to a new peak, the rest fall after it
            if float(value[a + j]) > self._peak:
                self._peak = float(value[a + j])
                self._halves[0] += self._halves[1]
                self._half_n[0] += self._half_n[1]
                self._halves[1], self._half_n[1] = 0.0, 0
                split = j + 1
            whole = 0 if split == b - a else 1 if split == 0 else None  # the half = the run
            for k, (v, norm, m) in enumerate(vecs):
                use = m[a:b]
                u = v[a:b][use]
                # Only where there are increments: the sums start at +0.0 and so never become
                # -0.0, and adding +0.0 changes no bit. A half that is the whole run takes its
                # scatter (the same array product).
                if len(u):
                    g = u.T @ u
                    self._s[k] += g
                    self._exc[k] += norm[a:b][use].sum()
                    self._n[k] += len(u)
                    if whole is not None:
                        self._halves[whole, k] += g
                        self._half_n[whole, k] += len(u)
                    else:
                        for h, sl in ((0, slice(a, a + split)), (1, slice(a + split, b))):
                            uh = v[sl][m[sl]]
                            if len(uh):
                                self._halves[h, k] += uh.T @ uh
                                self._half_n[h, k] += len(uh)
                if track:
                    self._incs[k].append(u[young[use]])
            for c in cps:
                self._snapshot(a, c, t_ns, value, vecs)
        self._last_ns = int(t_ns[-1])

    def _keep_lead(self, t_ns: np.ndarray, vecs: list, a: int, b: int) -> None:
        """Keep the usable increments of pairs [a, b) (below `low`) of the last `lead_ns`."""
        since = int(t_ns[b - 1]) - self.lead_ns
        for k, (v, _, m) in enumerate(vecs):
            use = m[a:b]
            chunks = [(tl, u) for tl, u in self._lead[k] if tl[-1] >= since]
            if use.any():
                chunks.append((t_ns[a:b][use], v[a:b][use]))
            self._lead[k] = chunks

    def _checkpoints(self, value: np.ndarray, young: np.ndarray) -> list[int]:
        """Offsets in `value` (a run's readings; `young` those within `max_ns` of its start)
        where it passed a new checkpoint, in order (every one, however the stream was
        chunked)."""
        rest = self._rest if np.isfinite(self._rest) else self.low
        peak = np.maximum.accumulate(np.where(young, value, -np.inf))
        level = np.floor((peak - rest - self.checkpoint) / self.checkpoint_step)
        level = np.maximum(np.where(np.isfinite(level), level + 1, 0).astype(np.int64), self._level)
        up = np.flatnonzero(np.diff(np.concatenate([[self._level], level])) > 0)
        if len(up):
            self._level = int(level[-1])
        return up.tolist()

    def _snapshot(self, a: int, c: int, t_ns: np.ndarray, value: np.ndarray, vecs: list) -> None:
        """Queue the open excursion up to pair a + c in `partials` (the increments of this run
        before pair a are in `_incs` minus the latest chunk, which holds [a, b))."""
        scat, exc, cnt = np.zeros((self.streams, 3, 3)), np.zeros(self.streams), []
        parts = []
        for k, (v, _, m) in enumerate(vecs):
            sl = slice(a, a + c + 1)
            u = np.concatenate([*self._incs[k][:-1], v[sl][m[sl]]])
            scat[k] = u.T @ u
            norm = np.linalg.norm(u, axis=1)
            exc[k] = float(norm.sum())
            cnt.append(len(u))
            parts.append(u / norm[:, None])
        t_c = int(t_ns[a + c])
        self.partials.append(
            AxisRepetition(
                scat, exc, np.asarray(cnt), t_c, float(value[a + c]), part_axes=tuple(parts)
            )
        )
        self._snapped = True
        self.events += 1

    def _close(self, t_end_ns: int, clean: bool) -> None:
        self.open = False
        rest = self._rest if np.isfinite(self._rest) else self.low
        self._rest = np.inf
        had_partial, self._incs = self._snapped, []
        self.partials, self.settled, self._snapped = [], None, False
        if had_partial:
            self.ended_ns = t_end_ns
        if (
            clean
            and t_end_ns - self._start_ns <= self.max_ns
            and self._peak - rest >= self.min_range
            and self._n.min() >= 3
        ):
            rep = AxisRepetition(
                self._s.copy(),
                self._exc.copy(),
                self._n.copy(),
                t_end_ns,
                self._peak,
                self._halves.copy(),
                self._half_n.copy(),
            )
            self.done.append(rep)
            self._buf.append(rep)
            self.completed += 1
            self.events += 1
        elif had_partial:  # what a progressive estimate took did not become a repetition
            self.events += 1


# --- axes, headings, frames -------------------------------------------------------------------
def _principal(s: np.ndarray, prior: np.ndarray) -> tuple[np.ndarray, float]:
    """Principal axis (3,) of a scatter matrix (3, 3), signed like `prior`; and s2/s1."""
    w, v = np.linalg.eigh(s)
    axis = v[:, 2] if v[:, 2] @ prior >= 0 else -v[:, 2]
    ratio = float(np.sqrt(max(w[1], 0.0) / w[2])) if w[2] > 0 else 1.0
    return axis, ratio


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    # |.| >= 0 (or NaN): np.minimum is the clip to [-1, 1] (the same bits), and cheaper
    return float(np.rad2deg(np.arccos(np.minimum(abs(a @ b), 1.0))))


def axis_estimate(
    reps: list[AxisRepetition] | RepStack,
    stream: int,
    prior: np.ndarray,
    *,
    max_spread_deg: float,
) -> AxisEstimate:
    """Pooled and per-repetition axes of increment stream `stream` of `reps` (non-empty).

    Repetitions whose own axis is more than `max_spread_deg` off the pooled one (an odd
    movement) are left out and the rest pooled again, so one of them does not spoil a session.
    """
    st = reps if isinstance(reps, RepStack) else RepStack.of(reps)
    s = st.scatter[:, stream]  # s[keep] below: a contiguous copy, as from np.stack
    # each repetition's principal axis, (n, 3), solved when it was made (a strided view, as
    # the stacked eigh's was: the same matmul path, the same bits)
    rep_axes = st.eigvecs[:, stream, :, 2]
    keep = np.ones(len(st), dtype=bool)
    for _ in range(2):  # pool, drop the repetitions far off it, pool the rest
        axis, ratio = _principal(s[keep].sum(axis=0), prior)
        off = np.rad2deg(np.arccos(np.minimum(np.abs(rep_axes @ axis), 1.0)))  # as _angle_deg
        keep = off <= max_spread_deg
        if not keep.any():
            keep = off <= off.min()
    rep_axes = rep_axes * np.where(rep_axes @ axis < 0, -1.0, 1.0)[:, None]
    # Added in order (cumsum is sequential, as the sum over the repetitions was).
    exc = np.cumsum(st.excitation[keep, stream])[-1]
    return AxisEstimate(
        axis=axis,
        rep_axes=rep_axes[keep],
        excitation_deg=float(np.rad2deg(exc)),
        increments=int(st.count[keep, stream].sum()),
        axis_ratio=ratio,
        spread_deg=float(off[keep].max()),
        from_prior_deg=_angle_deg(axis, prior),
        outliers=int((~keep).sum()),
    )


def half_axes(rep: AxisRepetition, stream: int, axis: np.ndarray) -> np.ndarray | None:
    """(2, 3) the principal axes of a repetition's rising and falling halves of increment
    stream `stream`, signed like `axis`; None when a half has fewer than 3 increments. A
    rising repetition's: its increments' directions (n, 3), None when fewer than 3."""
    if rep.part_axes is not None:
        ax = rep.part_axes[stream]
        return ax * np.where(ax @ axis < 0, -1.0, 1.0)[:, None] if len(ax) >= 3 else None
    if rep.halves is None or rep.half_count is None or rep.half_count[:, stream].min() < 3:
        return None
    ax = np.linalg.eigh(rep.halves[:, stream])[1][:, :, 2]
    return ax * np.where(ax @ axis < 0, -1.0, 1.0)[:, None]


def heading(a: np.ndarray, prior: np.ndarray = Z_AXIS) -> np.ndarray:
    """Rotation angle(s) about Y, rad, taking `prior` (Z or X) onto the XZ projection of
    axis/axes (..., 3): atan2(a_x, a_z) for Z."""
    a = np.asarray(a, dtype=np.float64)
    px, pz = float(prior[0]), float(prior[2])
    return np.arctan2(pz * a[..., 0] - px * a[..., 2], px * a[..., 0] + pz * a[..., 2])


def _significance(value: float, per_rep: np.ndarray, noise_deg: float) -> Significance:
    """`value` rad with per-repetition values (n,) or vectors (n, d) rad: σ² = s²/n + noise²,
    s² the per-component sample variance (module docstring)."""
    x = np.asarray(per_rep, dtype=np.float64).reshape(len(per_rep), -1)
    n, d = x.shape
    var = float(np.sum((x - x.mean(axis=0)) ** 2) / (d * (n - 1))) if n > 1 else np.inf
    sigma = float(np.sqrt(np.rad2deg(np.sqrt(var)) ** 2 / n + noise_deg**2))
    return Significance(float(np.rad2deg(value)), sigma)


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


def _flexion_zero(
    kp: np.ndarray, kd: np.ndarray, s0: np.ndarray, spec: JointSpec = JOINT_SPECS["elbow"]
) -> np.ndarray:
    """K_p turned about the hinge axis so that the hinge reads 0 in the calibration pose `s0`."""
    s = qmul(qmul(qconj(kp), s0), kd)
    e = to_rotation(s).as_euler(spec.sequence)
    return qmul(kp, from_axis_angle(spec.hinge, e[0]))


def _pose_pronation_deg(
    kp: np.ndarray, kd: np.ndarray, s0: np.ndarray, spec: JointSpec = JOINT_SPECS["elbow"]
) -> float:
    """The long-axis angle (deg; the elbow's pronation) read in the calibration pose `s0`
    through the corrections."""
    s = qmul(qmul(qconj(kp), s0), kd)
    return float(np.rad2deg(to_rotation(s).as_euler(spec.sequence)[2]))


def _refined_dist(pronation_axis: np.ndarray, fore_axis: np.ndarray) -> np.ndarray:
    """Stage 2's K_d (4,): Y the pronation axis, X = Y × the forearm's flexion axis."""
    return from_matrix(_frame(pronation_axis, 1, fore_axis))


def corrections(
    upper_axis: np.ndarray,
    fore_axis: np.ndarray,
    pronation_axis: np.ndarray | None = None,
    *,
    s0: np.ndarray = IDENTITY,
    spec: JointSpec = JOINT_SPECS["elbow"],
) -> tuple[np.ndarray, np.ndarray]:
    """(K_p, K_d) (4,) wxyz from the flexion axis (3,) in the upper-arm and forearm frames
    (another joint: its hinge axis in its segments, `spec`; the pronation stage needs a Z one).

    Stage 1: each frame turns about its Y (`heading`) so its Z lies along the axis' XZ
    projection. Stage 2, with the forearm's `pronation_axis` (3,): the forearm's Y is that axis
    and its X = Y × `fore_axis` (Z in the plane of the two axes). Either way K_p then turns
    about its Z so that flexion reads 0 in the calibration pose `s0` (4,). Pass Z_AXIS for a
    segment whose rotation is not applied (the hinge axis for another joint).
    """
    kp = from_axis_angle(Y_AXIS, heading(upper_axis, spec.hinge))
    if pronation_axis is None:
        kd = from_axis_angle(Y_AXIS, heading(fore_axis, spec.hinge))
    else:
        kd = _refined_dist(pronation_axis, fore_axis)
    return _flexion_zero(kp, kd, np.asarray(s0, dtype=np.float64), spec), kd


def _readings_deg(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flexion and pronation (deg) of quaternions (..., 4) wxyz: the first and third intrinsic
    ZXY angles, atan2(-R01, R11) and atan2(-R20, R22) (as `angles.euler`, without scipy)."""
    w, x, y, z = (q[..., k] for k in range(4))
    f = np.arctan2(-2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z))
    pr = np.arctan2(-2.0 * (x * z - w * y), 1.0 - 2.0 * (x * x + y * y))
    return np.rad2deg(f), np.rad2deg(pr)


def _reading_deg(q: np.ndarray) -> tuple[float, float]:
    """`_readings_deg` of one quaternion (4,), in plain floats (cheap per batch)."""
    w, x, y, z = q.tolist()
    f = math.atan2(-2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z))
    pr = math.atan2(-2.0 * (x * z - w * y), 1.0 - 2.0 * (x * x + y * y))
    return math.degrees(f), math.degrees(pr)


def _joint_readings_deg(spec: JointSpec, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hinge reading (sign applied) and long-axis angle (deg) of quaternions (N, 4) wxyz."""
    if spec.sequence == "ZXY":
        f, pr = _readings_deg(q)
    else:
        e = np.rad2deg(to_rotation(q).as_euler(spec.sequence))
        f, pr = e[:, 0], e[:, 2]
    return spec.hinge_sign * f, pr


def _joint_reading_deg(spec: JointSpec, q: np.ndarray) -> tuple[float, float]:
    """`_joint_readings_deg` of one quaternion (4,), in plain floats."""
    if spec.sequence == "ZXY":
        f, pr = _reading_deg(q)
        return spec.hinge_sign * f, pr
    fs, prs = _joint_readings_deg(spec, np.asarray(q, dtype=np.float64)[None])
    return float(fs[0]), float(prs[0])


def _off_axis(s: np.ndarray, u: np.ndarray) -> float:
    """Fraction of a scatter's (3, 3) energy off the direction `u` (3,): the cross-talk."""
    return float(1.0 - (u @ s @ u) / np.trace(s)) if np.trace(s) > 0 else 0.0


# --- the calibrator ---------------------------------------------------------------------------
class FunctionalCalibrator:
    """Accumulates a joint's relative orientation stream and estimates its joint frame.

    Only per-repetition scatter matrices are kept (bounded), so it can run for a session.
    `joint` a key of `JOINT_SPECS`; `params` the tuning (another joint than the elbow takes
    its own movement thresholds over them, `joint_params`); `s0` (4,) the relative
    orientation in the calibration pose. The `flexion` repetitions are the hinge's, the
    `pronation` ones the distal long axis' (none for a hinge-only joint).
    """

    def __init__(
        self,
        *,
        params: FunctionalParams | None = None,
        s0: np.ndarray = IDENTITY,
        joint: str = "elbow",
    ) -> None:
        self.joint = joint
        self.spec = JOINT_SPECS[joint]
        self.params = p = params or FunctionalParams()
        if joint != "elbow":
            self.params = p = joint_params(joint, p)
        self.s0 = np.asarray(s0, dtype=np.float64)
        max_ns = int(p.max_rep_s * 1e9)
        # Flexion: streams 0 = forearm (body), 1 = upper arm (spatial); pronation: 0 = forearm.
        flex_range, pron_range = p.min_flexion_range_deg, p.min_pronation_range_deg
        self.flexion = Repetitions(
            low_deg=p.flexion_low_deg,
            min_range_deg=flex_range,
            max_ns=max_ns,
            streams=2,
            checkpoint_deg=p.progressive_range_deg,
            checkpoint_step_deg=p.progressive_step_deg,
            checkpoint_reps=p.min_flexion_reps,
            lead_ns=int(p.progressive_lead_s * 1e9),
        )
        self.pronation = Repetitions(
            low_deg=p.pronation_low_deg, min_range_deg=pron_range, max_ns=max_ns, streams=1
        )
        self._pending_t: list[np.ndarray] = []  # pushed, not yet turned into increments
        self._pending_q: list[np.ndarray] = []
        self._pending_n = 0
        self._tail_t = np.zeros(0, np.int64)
        self._tail_q = np.zeros((0, 4))
        self._origin: int | None = None
        self._digest_at: int | None = None  # digest once the stream reaches this time (ns)
        self._above = (False, False)  # latest batch's flexion, |pronation| above their `low`
        self._last_t = 0
        self._seen = (0, 0)  # repetition events (`Repetitions.events`) at the latest estimate
        self._partial_ok = False  # the latest accepted estimate came from a rising repetition
        self.evidence_ns = 0  # session time of the newest movement the latest estimate used
        self._stage1_memo: tuple[tuple[bytes, bytes], tuple] | None = None  # `_stage1`
        # `push` runs once per batch: its constants at hand
        self._flexion_low, self._pronation_low = p.flexion_low_deg, p.pronation_low_deg
        self._lag_ns = max(int(p.lag_s * 1e9), 1)

    def push(self, t_ns: np.ndarray, q_rel: np.ndarray, *, digest: bool = True) -> None:
        """Add relative orientations (N, 4) wxyz (mirrored space) at times (N,) ns.

        Cheap: samples are queued and turned into increments in chunks of `DIGEST_SAMPLES`,
        and as soon as a repetition may have ended (the batch's last reading fell below a
        repetition threshold: digested one keyframe later, when the pair that ends it is in),
        so `has_news` is prompt. The result does not depend on the chunking. `digest` False:
        only queued; `digest_due` says when the caller should call `digest` (a service puts
        that work after its joint angles are out).
        """
        if len(t_ns) == 0:
            return
        t_last = int(t_ns[-1])
        f, pr = _joint_reading_deg(self.spec, q_rel[-1])
        above = (f > self._flexion_low, abs(pr) > self._pronation_low)
        if self._digest_at is None:
            fell = (self._above[0] and not above[0]) or (self._above[1] and not above[1])
            # While the first repetition rises, every batch is digested: prompt checkpoints.
            if fell or (above[0] and self.flexion.rising(t_last)):
                self._digest_at = t_last + self._lag_ns
        self._above = above
        self._pending_t.append(np.asarray(t_ns, dtype=np.int64))
        self._pending_q.append(np.asarray(q_rel, dtype=np.float64))
        self._pending_n += len(t_ns)
        self._last_t = t_last
        if self._origin is None:
            self._origin = int(t_ns[0])
        if digest and self.digest_due:
            self._digest()

    @property
    def digest_due(self) -> bool:
        """Queued samples make a chunk, or a repetition may have ended (see `push`)."""
        at = self._digest_at
        return self._pending_n >= DIGEST_SAMPLES or (at is not None and self._last_t >= at)

    def digest(self) -> None:
        """Turn the queued samples into increments now (`has_news` may change)."""
        self._digest()

    @property
    def span_ns(self) -> tuple[int, int]:
        """Session times (ns) of the first and the latest sample pushed (0, 0 before any)."""
        return (self._origin or 0, self._last_t)

    @property
    def has_news(self) -> bool:
        """A repetition completed (in what was digested) since the latest `estimate`, or the
        rising first one passed a checkpoint or ended without becoming a repetition."""
        return (self.flexion.events, self.pronation.events) != self._seen

    def _digest(self) -> None:
        if not self._pending_n:
            return
        p = self.params
        t = np.concatenate([self._tail_t, *self._pending_t])
        q = np.concatenate([self._tail_q, *self._pending_q])
        self._pending_t, self._pending_q, self._pending_n = [], [], 0
        self._digest_at = None
        assert self._origin is not None
        # Keyframe bins are anchored at the first sample ever seen, so chunks chain exactly;
        # the tail is the newest keyframe, the start of the next increment.
        key = keyframes(t, lag_s=p.lag_s, origin_ns=self._origin)
        self._tail_t, self._tail_q = t[key[-1:]], q[key[-1:]]
        if len(key) < 2:
            return
        tk, qk = t[key], q[key]
        dt = np.diff(tk)
        ok = dt <= p.max_gap_s * 1e9
        q0i, q1 = qconj(qk[:-1]), qk[1:]
        spatial = qrotvec(qmul(q1, q0i))
        body = qrotvec(qmul(q0i, q1))
        n_s, n_b = np.linalg.norm(spatial, axis=1), np.linalg.norm(body, axis=1)
        slow = np.deg2rad(p.min_speed_dps) * 1e-9 * dt  # rad: slower increments are ignored
        fast_s, fast_b = ok & (n_s >= slow), ok & (n_b >= slow)
        cos_cone = float(np.cos(np.deg2rad(p.cone_deg)))
        flex, pron = _joint_readings_deg(self.spec, q1)
        hinge = self.spec.hinge
        self.flexion.feed(
            tk[1:],
            flex,
            ok,
            [
                (body, n_b, _cone(body, n_b, fast_b, hinge, cos_cone)),
                (spatial, n_s, _cone(spatial, n_s, fast_s, hinge, cos_cone)),
            ],
        )
        if self.spec.axial:
            pron_use = _cone(body, n_b, fast_b, Y_AXIS, cos_cone)
            self.pronation.feed(tk[1:], np.abs(pron), ok, [(body, n_b, pron_use)])

    def estimate(self) -> FunctionalResult:
        """Estimate now from every repetition so far (cheap: a few 3×3 eigenproblems); before
        `min_flexion_reps` are complete, with the rising one up to its newest checkpoint."""
        self._digest()
        self._seen = (self.flexion.events, self.pronation.events)
        fx = self.flexion
        flex, pron = fx.stack(), self.pronation.stack()
        first = fx.done[0] if len(fx.done) else None
        ends = [int(st.t_end_ns.max()) for st in (flex, pron) if len(st)]
        partial = None
        if fx.progressive and fx.settled is not None:  # the open excursion's accepted one
            partial = fx.settled
            res = self._estimate(flex.plus(partial), first or partial, pron)
        elif fx.progressive and fx.partials:
            # Every checkpoint in order until one is accepted (then no more this excursion):
            # the same outcome however the stream was chunked and the attempts timed.
            while fx.partials:
                partial = fx.partials.pop(0)
                res = self._estimate(flex.plus(partial), first or partial, pron)
                if res.ok:
                    fx.settled, fx.partials = partial, []
        else:
            res = self._estimate(flex, first, pron)
        self.evidence_ns = max([*ends, partial.t_end_ns if partial else fx.ended_ns])
        if res.ok:
            self._partial_ok = partial is not None
        elif self._partial_ok:
            # What a rising repetition gave is not confirmed: withdrawn (the static frames).
            self._partial_ok = False
            res = replace(res, not_significant=True)
        return res

    def _stage1(self, z_p: np.ndarray, z_d: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """`corrections` (K_p, K_d) of stage 1 and the long-axis angle the calibration pose
        would read through them (0 in the static frames). The same axes as the latest
        estimate's (both segments insignificant: the hinge) give the same, kept (copies)."""
        key = (z_p.tobytes(), z_d.tobytes())
        if self._stage1_memo is None or self._stage1_memo[0] != key:
            kp, kd = corrections(z_p, z_d, s0=self.s0, spec=self.spec)
            shift = abs(_pose_pronation_deg(kp, kd, self.s0, self.spec))
            self._stage1_memo = (key, (kp, kd, shift))
        kp, kd, shift = self._stage1_memo[1]
        return kp.copy(), kd.copy(), shift

    def _estimate(
        self, flex: RepStack, first: AxisRepetition | None, pron_reps: RepStack
    ) -> FunctionalResult:
        """From the flexion repetitions `flex` (`first` the first of them) and the pronation
        strokes `pron_reps`."""
        p, spec = self.params, self.spec
        hinge, hn, pn, dn = spec.hinge, spec.hinge_name, spec.proximal_name, spec.distal_name
        if len(flex) < p.min_flexion_reps:
            return FunctionalResult(
                False,
                f"{hn}: {len(flex)} repetition(s) of >= {p.min_flexion_range_deg:g}° so "
                f"far, need {p.min_flexion_reps} ({hn} movement)",
            )
        fore = axis_estimate(flex, 0, hinge, max_spread_deg=p.max_spread_deg)
        upper = axis_estimate(flex, 1, hinge, max_spread_deg=p.max_spread_deg)
        problems = fore.problems(f"{hn} ({dn})", p) + upper.problems(f"{hn} ({pn})", p)
        a_d, a_p = float(heading(fore.axis, hinge)), float(heading(upper.axis, hinge))
        per_d, per_p = fore.rep_axes, upper.rep_axes
        if len(flex) == 1 and first is not None:  # the first: its rising and falling halves
            per_d = _or(half_axes(first, 0, fore.axis), per_d)
            per_p = _or(half_axes(first, 1, upper.axis), per_p)
        sig_d = _significance(a_d, heading(per_d, hinge), p.heading_noise_deg)
        sig_p = _significance(a_p, heading(per_p, hinge), p.upper_heading_noise_deg)
        # An insignificant rotation is not applied: that segment keeps its static frame.
        use_d, use_p = sig_d.z >= p.significance, sig_p.z >= p.significance
        z_d = fore.axis if use_d else hinge
        z_p = upper.axis if use_p else hinge
        kp, kd, shift = self._stage1(z_p, z_d)
        if shift > p.max_zero_shift_deg:
            problems.append(
                f"{hn} axes of {dn} and {pn} {shift:.1f}° apart (max "
                f"{p.max_zero_shift_deg:g}°): {dn} turned during the {hn}s?"
            )
        info = {"flexion": fore, "upper": upper, "heading_upper": sig_p, "heading_fore": sig_d}
        if problems:
            return FunctionalResult(False, "; ".join(problems), **info)
        stage, refine_reason, tilt, pron = "flexion", None, None, None
        if spec.axial and len(pron_reps) >= p.min_pronation_reps:
            pron = axis_estimate(pron_reps, 0, Y_AXIS, max_spread_deg=p.max_spread_deg)
            tilt_vec = pron.axis[[0, 2]]  # small-angle tilt of the pronation axis off static Y
            tilt = _significance(
                float(np.linalg.norm(tilt_vec)), pron.rep_axes[:, [0, 2]], p.tilt_noise_deg
            )
            kd2 = _refined_dist(pron.axis, z_d)  # `corrections`' K_d (its K_p not needed)
            refine_reason = _refine_problem(pron, tilt, kd, kd2, flex, pron_reps, p, spec)
            if refine_reason is None:
                kp, kd = corrections(z_p, z_d, pron.axis, s0=self.s0)
                stage = "pronation"
        info |= {"pronation": pron, "tilt": tilt, "refine_reason": refine_reason, "stage": stage}
        if not (use_d or use_p or stage == "pronation"):
            reason = (
                f"correction not significant ({pn} {sig_p}, {dn} {sig_d}, need z >= "
                f"{p.significance:g}): the static frames are kept"
            )
            return FunctionalResult(False, reason, kp, kd, not_significant=True, **info)
        return FunctionalResult(True, None, kp, kd, **info)


def _or(a: np.ndarray | None, b: np.ndarray) -> np.ndarray:
    return b if a is None else a


def _refine_problem(
    pron: AxisEstimate,
    tilt: Significance,
    kd1: np.ndarray,
    kd2: np.ndarray,
    flex: RepStack,
    pron_reps: RepStack,
    p: FunctionalParams,
    spec: JointSpec = JOINT_SPECS["elbow"],
) -> str | None:
    """Why the pronation refinement K_d1 -> K_d2 is not applied, or None (module docstring)."""
    an = spec.axial_name
    problems = pron.problems(an, p)
    if problems:
        return "; ".join(problems)
    if tilt.z < p.significance:
        return f"{an} axis tilt {tilt} not significant"
    s_flex, s_pron = flex.scatter_sum(0), pron_reps.scatter_sum(0)

    def crosstalk(kd: np.ndarray) -> float:
        r = to_rotation(kd)  # once for both axes (the same rotation, the same bits)
        return _off_axis(s_pron, r.apply(Y_AXIS)) + _off_axis(s_flex, r.apply(Z_AXIS))

    before, after = crosstalk(kd1), crosstalk(kd2)
    if after > (1.0 - p.min_consistency_gain) * before:
        return (
            f"{an} axis does not make the movement consistent enough (cross-talk "
            f"{before:.2e} -> {after:.2e}, need -{p.min_consistency_gain:.0%})"
        )
    return None


def estimate_joint(
    joint: str,
    t_ns: np.ndarray,
    q_rel: np.ndarray,
    *,
    params: FunctionalParams | None = None,
    s0: np.ndarray = IDENTITY,
) -> FunctionalResult:
    """One-shot estimate of `joint` (a key of `JOINT_SPECS`) from a whole recording: times
    (N,) ns, R_rel' (N, 4) wxyz (mirrored); from completed repetitions only (the estimate of
    a rising one is the live calibrator's)."""
    p = replace(joint_params(joint, params), progressive_range_deg=0.0)
    cal = FunctionalCalibrator(params=p, s0=s0, joint=joint)
    cal.push(t_ns, q_rel)
    return cal.estimate()


def estimate_elbow(
    t_ns: np.ndarray,
    q_rel: np.ndarray,
    *,
    params: FunctionalParams | None = None,
    s0: np.ndarray = IDENTITY,
) -> FunctionalResult:
    """`estimate_joint("elbow", ...)`."""
    return estimate_joint("elbow", t_ns, q_rel, params=params, s0=s0)
