"""Validation pipeline on plain arrays (paper 2.3): reference angles, alignment, agreement.

`validate_arrays` takes the IMU joint angles as recorded (session clock t_ns and degree columns)
and a parsed Motive take, and returns everything the CLI prints and plots.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from schemas.joints import JOINTS, SIDES
from services.validate.align import Alignment, align, resample
from services.validate.errors import ValidateError
from services.validate.metrics import Agreement, agreement
from services.validate.motive import MotiveTake
from services.validate.reference import ReferenceAngles, reference_angles


@dataclass(frozen=True)
class ValidationResult:
    """`t_s` (N,) IMU seconds from the first IMU sample; `imu` and `ref` column -> (N,) degrees
    on those times (the reference resampled through `alignment`)."""

    side: str
    arm: str  # rigid body names used
    forearm: str
    t_s: np.ndarray
    imu: dict[str, np.ndarray]
    ref: dict[str, np.ndarray]
    alignment: Alignment
    agreements: list[Agreement]
    reference: ReferenceAngles

    def summary(self) -> dict:
        """JSON-able summary (alignment, calibration window, agreement per motion)."""
        al = self.alignment
        return {
            "side": self.side,
            "rigid_bodies": {"arm": self.arm, "forearm": self.forearm},
            "calibration_window_s": list(self.reference.calib_window_s),
            "alignment": {
                "offset_s": al.offset_s,
                "rate": al.rate,
                "drift_ppm": al.drift_ppm,
                "coarse_lag_s": al.coarse_lag_s,
                "peak_corr": al.peak_corr,
                "windows": len(al.window_t_s),
                "windows_used": int(np.sum(al.window_used)),
                "window_rms_ms": al.window_rms_ms,
                "refined": al.refined,
            },
            "agreement": [a.as_dict() for a in self.agreements],
        }

    def to_json(self) -> str:
        def clean(v):
            if isinstance(v, float) and not np.isfinite(v):
                return None
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            if isinstance(v, list):
                return [clean(x) for x in v]
            return v

        return json.dumps(clean(self.summary()), indent=2)


def infer_side(columns: Mapping[str, np.ndarray], *, joint: str = "elbow") -> str:
    """The side whose `joint` columns are present; ValidateError if none or both."""
    have = [s for s in SIDES if all(c in columns for c in JOINTS[joint].columns(s))]
    if len(have) != 1:
        found = ", ".join(sorted(columns)) or "none"
        raise ValidateError(
            f"cannot tell the side from the recorded columns ({found}); pass --side right|left"
        )
    return have[0]


def resolve_rigid_bodies(
    take: MotiveTake,
    *,
    arm: str | None = None,
    forearm: str | None = None,
    units: Mapping[str, str] | None = None,
    side: str = "right",
) -> tuple[str, str]:
    """Names of the upper-arm and forearm rigid bodies.

    Given names win. Else, with `units` (segment -> unit id, from the recording's assignment),
    `<unit>:upper_arm` / `<unit>:forearm` (the simulator's names); else the only names ending
    in `upper_arm` and `forearm`; else Motive's defaults "Rigid Body 1" / "Rigid Body 2"."""
    names = list(take.rigid_bodies)

    def pick(given: str | None, segment: str, default: str) -> str | None:
        if given:
            take.rigid_body(given)  # raises with the list of names
            return given
        # This segment's unit first, then the units on the same side (one unit per arm).
        seg_units = units or {}
        cands = [seg_units.get(f"{side}_{segment}")]
        cands += [u for seg, u in seg_units.items() if seg.startswith(f"{side}_")]
        for unit in cands:
            if unit and f"{unit}:{segment}" in take.rigid_bodies:
                return f"{unit}:{segment}"
        ends = [n for n in names if n.lower().replace(" ", "_").endswith(segment)]
        if len(ends) == 1:
            return ends[0]
        return default if default in take.rigid_bodies else None

    a = pick(arm, "upper_arm", "Rigid Body 1")
    f = pick(forearm, "forearm", "Rigid Body 2")
    if a is None or f is None or a == f:
        have = ", ".join(repr(n) for n in names) or "none"
        raise ValidateError(
            f"cannot tell which rigid bodies are the upper arm and the forearm (rigid bodies: "
            f"{have}); pass --arm NAME --forearm NAME"
        )
    return a, f


def validate_arrays(
    *,
    t_ns: np.ndarray,
    angles: Mapping[str, np.ndarray],
    take: MotiveTake,
    arm: str,
    forearm: str,
    side: str | None = None,
    facing: str = "+z",
    up: str = "+y",
    max_lag_s: float | None = None,
    calib_window_s: tuple[float, float] | None = None,
) -> ValidationResult:
    """Compare recorded elbow angles with the optical reference.

    `t_ns` (N,) int64 session clock; `angles` column (`right_elbow_flexion_deg`, ...) -> (N,)
    degrees (NaN where absent); `take` the parsed Motive export; `arm`/`forearm` rigid body
    names; `facing`/`up` Motive axes (default: Y up, patient facing +Z)."""
    side = side or infer_side(angles)
    cols = JOINTS["elbow"].columns(side)
    missing = [c for c in cols if c not in angles]
    if missing:
        raise ValidateError(f"the recording has no {', '.join(missing)} column")
    t_ns = np.asarray(t_ns, dtype=np.int64)
    if len(t_ns) < 10:
        raise ValidateError(f"the recording has only {len(t_ns)} joint samples")
    t_s = (t_ns - t_ns[0]) * 1e-9
    imu = {c: np.asarray(angles[c], dtype=np.float64) for c in cols}
    ref = reference_angles(
        t_s=take.t_s,
        proximal_quat=take.rigid_body(arm).quat,
        distal_quat=take.rigid_body(forearm).quat,
        side=side,
        facing=facing,
        up=up,
        rate_hz=take.frame_rate_hz or None,
        calib_window_s=calib_window_s,
    )
    al = align(
        t_s,
        np.column_stack([imu[c] for c in cols]),
        ref.t_s,
        np.column_stack([ref.angles[c] for c in cols]),
        max_lag_s=max_lag_s,
    )
    on_imu = {c: resample(al, t_s, ref.t_s, ref.angles[c]) for c in cols}
    stats = [agreement(imu[c], on_imu[c], column=c) for c in cols]
    if all(s.n == 0 for s in stats):
        raise ValidateError("the recording and the Motive take do not overlap in time")
    return ValidationResult(
        side=side,
        arm=arm,
        forearm=forearm,
        t_s=t_s,
        imu=imu,
        ref=on_imu,
        alignment=al,
        agreements=stats,
        reference=ref,
    )
