"""Functional-movement protocols of the knee, wrist and shoulder (truth trajectories).

The same shape as the Table 4 protocol (`protocol_table4`): a static calibration pose (every
angle 0), then the joint's functional movement, a static end; minimum-jerk strokes between
rest points with ±10 % durations and ±1.5° peaks. The protocol's first angle is the joint's
hinge motion, the second the motion `body.SECOND_MOTION` names:

- knee (standing knee curls): 5 flexions 0 -> ~90° -> 0, then the knee held at ~90° and 5
  tibial rotation cycles (internal ~+25°, external ~-30°);
- wrist: 5 palmar flexions 0 -> ~60° -> 0 with a dorsal extension to ~-45° between them
  (deviation stays 0: the wrist's functional calibration is hinge-only);
- shoulder (pendulum, Codman): 8 swings forward ~+35° and back ~-25° (rotation stays 0).

`movements` leaves parts out, for sessions without the functional movement: "all", "hinge"
(no axial cycles), "axial" (no hinge repetitions: the knee is bent to 90° and rotated only),
"none" (static pose and slow sway only).
"""

from __future__ import annotations

import numpy as np

from services.simulator.protocol_table4 import Knots, Protocol

JOINT_EXERCISES = {
    "knee": ("knee_flex", "knee_rot"),
    "wrist": ("wrist_flex",),
    "shoulder": ("pendulum",),
}
MOVEMENTS = ("all", "hinge", "axial", "none")


def build_joint_protocol(
    joint: str,
    *,
    rng: np.random.Generator,
    static_s: float = 5.0,
    end_static_s: float = 3.0,
    reps_per_exercise: int = 5,
    movements: str = "all",
) -> Protocol:
    """One execution of `joint`'s functional protocol (module docstring)."""
    if joint not in JOINT_EXERCISES:
        raise ValueError(f"no functional protocol for {joint!r} (have {sorted(JOINT_EXERCISES)})")
    if movements not in MOVEMENTS:
        raise ValueError(f"movements must be one of {MOVEMENTS}, not {movements!r}")
    hinge_on = movements in ("all", "hinge")
    axial_on = movements in ("all", "axial")
    k = Knots(rng)
    go, hold, jitter = k.go, k.hold, k.jitter

    def peak(x: float) -> float:
        return float(rng.normal(x, 1.5))

    hold(static_s, "static")
    t_still_end = k.now
    if joint == "knee":
        if hinge_on:
            for _ in range(reps_per_exercise):
                start = k.now
                go(jitter(1.3), peak(90.0), 0.0, "knee_flex")
                hold(jitter(0.25), "knee_flex")
                go(jitter(1.3), 0.0, 0.0, "knee_flex")
                k.reps.append(("knee_flex", start, k.now))
                hold(jitter(0.4), "knee_flex")
        if axial_on:
            bent = float(rng.uniform(85.0, 95.0))
            go(jitter(1.5), bent, 0.0, "transition")
            hold(0.8, "transition")
            for _ in range(reps_per_exercise):
                start = k.now
                go(jitter(0.9), bent, peak(25.0), "knee_rot")
                hold(jitter(0.2), "knee_rot")
                go(jitter(1.4), bent, peak(-30.0), "knee_rot")
                hold(jitter(0.2), "knee_rot")
                go(jitter(0.9), bent, 0.0, "knee_rot")
                k.reps.append(("knee_rot", start, k.now))
                hold(jitter(0.3), "knee_rot")
            go(jitter(1.5), 0.0, 0.0, "transition")
    elif joint == "wrist" and hinge_on:
        for _ in range(reps_per_exercise):
            start = k.now
            go(jitter(0.9), peak(60.0), 0.0, "wrist_flex")
            hold(jitter(0.2), "wrist_flex")
            go(jitter(1.3), peak(-45.0), 0.0, "wrist_flex")
            hold(jitter(0.2), "wrist_flex")
            go(jitter(0.8), 0.0, 0.0, "wrist_flex")
            k.reps.append(("wrist_flex", start, k.now))
            hold(jitter(0.3), "wrist_flex")
    elif joint == "shoulder" and hinge_on:
        for _ in range(reps_per_exercise + 3):
            start = k.now
            go(jitter(0.8), peak(35.0), 0.0, "pendulum")
            go(jitter(1.4), peak(-25.0), 0.0, "pendulum")
            go(jitter(0.7), 0.0, 0.0, "pendulum")
            k.reps.append(("pendulum", start, k.now))
        hold(0.3, "transition")
    if len(k.t) == 2:  # nothing but the pose: a while of (swaying) standing instead
        hold(20.0, "transition")
    t_end_still = k.now
    hold(end_static_s, "static")
    return k.protocol(still_until=t_still_end, still_from=t_end_still)
