"""A calibration quality figure per joint, for clinicians (pure: numbers in, a verdict out).

One number in degrees, `uncertainty_deg`, an estimate of how far the joint's angle zero and
axes may be off because of the calibration, from three pieces of evidence:

- **stillness** (the static pose): the rms angle of each sensor's fused orientations from their
  mean over the calibration window. The pose the zero is taken from is only as well defined as
  the patient held it; both sensors in quadrature. `stillness_margin` is the largest fraction of
  a refusal limit any sensor used (gyro, accelerometer std, orientation spread): 1 = at the
  limit.
- **gravity residual** (the gravity alignment): the angle between the vertical and the mean of
  the accelerometer rotated into ENU by the orientation the calibration used, per sensor: what
  the filter's tilt and the measured gravity disagree on in the window (a tilt error of the
  segment frame, which reaches the angles one to one). Both sensors in quadrature.
- **functional fit** (joints with a functional calibration, docs/joints.md): the σ of each
  rotation it applied (σ² = s²/n + σ_f², the repetition scatter and the measuring accuracy), in
  quadrature; a rotation found not significant counts as √(value² + σ²) (the static frame is
  kept, so its error is about that large). Without an accepted or a significance-refused
  estimate the rotation about the segments' long axes is **not checked** (a static pose cannot
  see it): the figure then leaves it out and the grade is at best "fair", and says why.

Live, the evidence comes with fusion's static calibration (`SensorCalibration.spread_rms_deg`,
`gravity_residual_deg`, `stillness_margin`: `evidence_from_calibration`); kinematics computes
the figure when a calibration (static or functional) arrives and publishes it with the
analytics (`Analytics.calibration_quality`, `quality_message`).

uncertainty_deg = √(stillness² + gravity² + functional²); grade "good" ≤ `GOOD_DEG`, "fair" ≤
`FAIR_DEG`, else "poor". Why these numbers: the simulator's sessions through the pipeline read
0.3-0.7° RMSE with the functional calibration (docs/benchmarks.md), and 2-3° are the paper's
optical-capture differences; above that a clinician should recalibrate.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from schemas.messages import CalibrationQuality, SensorCalibration
from schemas.quat import to_rotation
from services.kinematics.functional import FunctionalResult

GOOD_DEG = 1.0
FAIR_DEG = 2.5


@dataclass(frozen=True)
class SensorEvidence:
    """What the static calibration window shows of one sensor (angles in degrees)."""

    segment: str
    samples: int
    gyr_norm_max_rad_s: float  # max |ω - bias|
    acc_std_max: float  # m/s², max per-axis std
    spread_deg: float  # max angle from the mean orientation (the refusal check's figure)
    spread_rms_deg: float
    gravity_residual_deg: float
    margin: float | None = None  # the stillness margin as fusion computed it (its own limits)


def gravity_residual_deg(quat: np.ndarray, acc: np.ndarray) -> float:
    """Angle (deg) between the vertical and the mean accelerometer reading rotated into ENU by
    the fused orientations: quat (M, 4) wxyz sensor -> ENU, acc (M, 3) sensor frame."""
    up = to_rotation(quat).apply(np.asarray(acc)).mean(axis=0)
    c = float(up[2] / np.linalg.norm(up))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def sensor_evidence(
    segment: str, *, quat: np.ndarray, acc: np.ndarray, gyr: np.ndarray, bias: np.ndarray
) -> SensorEvidence:
    """The evidence of one sensor's calibration window: quat (M, 4) wxyz sensor -> ENU as the
    calibration used it, acc (M, 3) m/s², gyr and bias (M, 3) rad/s."""
    r = to_rotation(quat)
    dev = np.degrees((r.mean().inv() * r).magnitude())
    w = np.linalg.norm(np.asarray(gyr) - np.asarray(bias), axis=1)
    return SensorEvidence(
        segment=segment,
        samples=len(dev),
        gyr_norm_max_rad_s=float(w.max()),
        acc_std_max=float(np.max(np.std(np.asarray(acc), axis=0))),
        spread_deg=float(dev.max()),
        spread_rms_deg=float(np.sqrt(np.mean(dev**2))),
        gravity_residual_deg=gravity_residual_deg(quat, acc),
    )


def evidence_from_calibration(s: SensorCalibration) -> SensorEvidence | None:
    """The evidence a calibration message carries for one sensor, None if it carries none
    (a calibration recorded before the fields existed)."""
    if s.spread_rms_deg is None or s.gravity_residual_deg is None:
        return None
    return SensorEvidence(
        segment=s.segment,
        samples=0,
        gyr_norm_max_rad_s=s.gyr_norm_max,
        acc_std_max=s.acc_std_max,
        spread_deg=s.spread_deg if s.spread_deg is not None else 0.0,
        spread_rms_deg=s.spread_rms_deg,
        gravity_residual_deg=s.gravity_residual_deg,
        margin=s.stillness_margin,
    )


@dataclass(frozen=True)
class JointQuality:
    """The verdict for one joint (module docstring); `to_dict` for JSON."""

    joint: str
    uncertainty_deg: float
    grade: str  # good | fair | poor
    stillness_deg: float
    stillness_margin: float
    gravity_deg: float
    functional_deg: float | None  # None: the long-axis rotation was not checked
    functional: str  # applied | not significant | refused | none
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def message(self, *, calibration_t_ns: int = 0) -> CalibrationQuality:
        """As the contract's `CalibrationQuality` (published with the joint's analytics)."""
        return CalibrationQuality(**self.to_dict(), calibration_t_ns=calibration_t_ns)

    def sentence(self) -> str:
        """One line for a report: `right_elbow: good, ±0.4° (stillness 0.1°, ...)`."""
        func = "not checked" if self.functional_deg is None else f"{self.functional_deg:.2f}°"
        s = (
            f"{self.joint}: {self.grade}, ±{self.uncertainty_deg:.2f}° (stillness "
            f"{self.stillness_deg:.2f}°, gravity {self.gravity_deg:.2f}°, long axes {func})"
        )
        return s + ("; " + "; ".join(self.notes) if self.notes else "")


def _hyp(*xs: float) -> float:
    return float(np.sqrt(sum(x * x for x in xs)))


def _functional_deg(f: FunctionalResult) -> float | None:
    """The functional fit's own uncertainty (module docstring), None if it tells nothing (an
    estimate from one measurement has an infinite σ: it is not evidence of anything)."""
    sig = [s for s in (f.heading_upper, f.heading_fore) if s is not None]
    if f.stage == "pronation" and f.tilt is not None:
        sig.append(f.tilt)
    sig = [s for s in sig if np.isfinite(s.sigma_deg) and np.isfinite(s.value_deg)]
    if not sig:
        return None
    if f.ok:
        # Applied rotations: their σ; an insignificant one was left at 0, so its error is the
        # value itself (within σ).
        return _hyp(*(s.sigma_deg if s.z >= 3.0 else _hyp(s.value_deg, s.sigma_deg) for s in sig))
    if f.not_significant:
        return _hyp(*(_hyp(s.value_deg, s.sigma_deg) for s in sig))
    return None


def joint_quality(
    joint: str,
    proximal: SensorEvidence,
    distal: SensorEvidence,
    *,
    functional: FunctionalResult | None,
    gyr_limit_rad_s: float = 0.1,
    acc_std_limit: float = 0.15,
    spread_limit_deg: float = 3.0,
) -> JointQuality:
    """The quality figure of joint `joint` from its two sensors' calibration-window evidence and
    its functional estimate (None: the joint has no functional calibration, or none yet). The
    limits are the static calibration's refusal thresholds (fusion's `Thresholds`; defaults
    its defaults), used for evidence without fusion's own `margin`."""
    ev = (proximal, distal)
    still = _hyp(*(e.spread_rms_deg for e in ev))
    grav = _hyp(*(e.gravity_residual_deg for e in ev))
    margin = max(
        e.margin if e.margin is not None else
        max(e.gyr_norm_max_rad_s / gyr_limit_rad_s, e.acc_std_max / acc_std_limit,
            e.spread_deg / spread_limit_deg)
        for e in ev
    )  # fmt: skip
    notes: list[str] = []
    if functional is None:
        fdeg, fstate = None, "none"
        notes.append("static calibration only: the rotation about the long axes is not checked")
    else:
        fdeg = _functional_deg(functional)
        if functional.ok:
            fstate = "applied"
        elif functional.not_significant:
            fstate = "not significant"
        else:
            fstate = "refused"
            notes.append(f"functional calibration refused: {functional.reason}")
    total = _hyp(still, grav, fdeg or 0.0)
    grade = "good" if total <= GOOD_DEG else "fair" if total <= FAIR_DEG else "poor"
    if fdeg is None and grade == "good":
        grade = "fair"
    if margin > 0.8:
        notes.append(f"the pose was held near the stillness limit ({margin:.0%} of it)")
    return JointQuality(
        joint=joint,
        uncertainty_deg=total,
        grade=grade,
        stillness_deg=still,
        stillness_margin=float(margin),
        gravity_deg=grav,
        functional_deg=fdeg,
        functional=fstate,
        notes=notes,
    )
