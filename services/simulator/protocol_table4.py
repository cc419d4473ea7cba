"""The paper's Table 4 movement protocol as smooth truth joint-angle trajectories.

Static calibration pose (arms at the sides, palms facing the body: all angles 0), 5 elbow
flexions 0 -> ~90° -> 0, 5 flexions to the maximum (~140-145°), a transition to elbow 90° with
the thumb up, 5 pronation-supination cycles (neutral -> pronation ~+75° -> supination ~-80° ->
neutral), back to 0 and a short static end. Every movement is a minimum-jerk (quintic) stroke
between rest points, so angles, velocities and accelerations are continuous (C2) and exactly
constant while the patient holds still.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

EXERCISES = ("flexion_90", "flexion_max", "pronation")
PHASES = ("static", "flexion_90", "flexion_max", "pronation", "transition")


def min_jerk(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk profile 10s³ - 15s⁴ + 6s⁵ for s in [0, 1] (clipped outside)."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


@dataclass
class Protocol:
    """Knots of rest points; between consecutive knots the angles follow a min-jerk stroke.

    `t` (K,) s, strictly increasing; `flexion_deg`, `pronation_deg` (K,) degrees at each knot;
    `labels` (K-1,) phase label of each interval; `reps` (exercise, t_start_s, t_end_s).
    """

    t: np.ndarray
    flexion_deg: np.ndarray
    pronation_deg: np.ndarray
    labels: np.ndarray
    reps: list[tuple[str, float, float]] = field(default_factory=list)
    # Intervals (start, end) s in which the patient is deliberately still (no shoulder sway).
    still: list[tuple[float, float]] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        return float(self.t[-1])

    def angles(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(flexion, pronation) in degrees at true times `t_s` (any shape); clamped outside."""
        t_s = np.asarray(t_s, dtype=np.float64)
        i = np.clip(np.searchsorted(self.t, t_s, side="right") - 1, 0, len(self.t) - 2)
        t0, t1 = self.t[i], self.t[i + 1]
        s = min_jerk((t_s - t0) / (t1 - t0))
        f = self.flexion_deg[i] + (self.flexion_deg[i + 1] - self.flexion_deg[i]) * s
        p = self.pronation_deg[i] + (self.pronation_deg[i + 1] - self.pronation_deg[i]) * s
        return f, p

    def phase(self, t_s: np.ndarray) -> np.ndarray:
        """Phase label (str array) at true times `t_s`; 'static' before and after the protocol."""
        t_s = np.asarray(t_s, dtype=np.float64)
        i = np.searchsorted(self.t, t_s, side="right") - 1
        out = np.full(t_s.shape, "static", dtype="<U11")
        inside = (i >= 0) & (i < len(self.labels))
        out[inside] = self.labels[i[inside]]
        return out

    def sway_envelope(self, t_s: np.ndarray, *, ramp_s: float = 1.0) -> np.ndarray:
        """0 while deliberately still, 1 elsewhere, with C2 min-jerk ramps of `ramp_s` s.

        The ramps lie outside the still intervals, so the still pose is exactly motionless.
        """
        t_s = np.asarray(t_s, dtype=np.float64)
        env = np.ones(t_s.shape)
        for a, b in self.still:
            # Distance outside [a, b]: 0 inside, growing linearly away from it.
            d = np.maximum(a - t_s, 0.0) + np.maximum(t_s - b, 0.0)
            env = np.minimum(env, min_jerk(d / ramp_s))
        return env


class Knots:
    """A protocol drawn knot by knot: `go` strokes to a rest point (both angles, degrees) in
    `dt` s, `hold` stays; `jitter` draws a duration ±10 %; `protocol` the result, still before
    `still_until` and from `still_from` on (the static poses)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.t: list[float] = [0.0]
        self.a: list[float] = [0.0]
        self.b: list[float] = [0.0]
        self.labels: list[str] = []
        self.reps: list[tuple[str, float, float]] = []

    @property
    def now(self) -> float:
        return self.t[-1]

    def go(self, dt: float, a: float, b: float, label: str) -> None:
        self.t.append(self.t[-1] + dt)
        self.a.append(a)
        self.b.append(b)
        self.labels.append(label)

    def hold(self, dt: float, label: str) -> None:
        self.go(dt, self.a[-1], self.b[-1], label)

    def jitter(self, x: float) -> float:
        return x * float(self.rng.uniform(0.9, 1.1))

    def protocol(self, *, still_until: float, still_from: float) -> Protocol:
        return Protocol(
            t=np.asarray(self.t),
            flexion_deg=np.asarray(self.a),
            pronation_deg=np.asarray(self.b),
            labels=np.asarray(self.labels, dtype="<U11"),
            reps=self.reps,
            still=[(-np.inf, still_until), (still_from, np.inf)],
        )


def build_protocol(
    *,
    rng: np.random.Generator,
    static_s: float = 5.0,
    end_static_s: float = 3.0,
    reps_per_exercise: int = 5,
) -> Protocol:
    """Draw one execution of the Table 4 protocol with rep-to-rep variability.

    `rng` seeds durations (±10 %) and peak angles (90 ± 3°, 142 ± 3° capped at 145°,
    pronation 75 ± 3°, supination -80 ± 3°). Total about 65 s with the default static time.
    """
    k = Knots(rng)
    go, hold, jitter = k.go, k.hold, k.jitter
    hold(static_s, "static")
    t_still_end = k.now

    # Item 1a: 5 flexions 0 -> ~90 -> 0.
    for _ in range(reps_per_exercise):
        start = k.now
        peak = float(rng.normal(90.0, 1.5))
        go(jitter(1.2), peak, 0.0, "flexion_90")
        hold(jitter(0.25), "flexion_90")
        go(jitter(1.2), 0.0, 0.0, "flexion_90")
        k.reps.append(("flexion_90", start, k.now))
        hold(jitter(0.4), "flexion_90")
    hold(0.6, "transition")

    # Item 1b: 5 flexions to the maximum possible.
    for _ in range(reps_per_exercise):
        start = k.now
        peak = min(float(rng.normal(142.0, 1.5)), 145.0)
        go(jitter(1.5), peak, 0.0, "flexion_max")
        hold(jitter(0.3), "flexion_max")
        go(jitter(1.5), 0.0, 0.0, "flexion_max")
        k.reps.append(("flexion_max", start, k.now))
        hold(jitter(0.4), "flexion_max")

    # Item 2: elbow to ~90° with the thumb up (pronation 0), then 5 pronation-supination cycles.
    elbow = float(rng.uniform(88.0, 92.0))
    go(jitter(1.5), elbow, 0.0, "transition")
    hold(0.8, "transition")
    for _ in range(reps_per_exercise):
        start = k.now
        go(jitter(0.9), elbow, float(rng.normal(75.0, 1.5)), "pronation")
        hold(jitter(0.2), "pronation")
        go(jitter(1.5), elbow, float(rng.normal(-80.0, 1.5)), "pronation")
        hold(jitter(0.2), "pronation")
        go(jitter(0.9), elbow, 0.0, "pronation")
        k.reps.append(("pronation", start, k.now))
        hold(jitter(0.3), "pronation")
    go(jitter(1.5), 0.0, 0.0, "transition")
    t_end_still = k.now
    hold(end_static_s, "static")

    return k.protocol(still_until=t_still_end, still_from=t_end_still)
