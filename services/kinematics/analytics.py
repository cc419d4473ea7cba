"""Exercise analytics per joint motion (pure): ROM, repetitions with hysteresis, peak velocity.

Each motion column (e.g. `right_elbow_flexion_deg`) gets a `MotionTracker`: running min/max,
angular velocity (a difference over `velocity_span_s`, deg/s) and a repetition detector:

- excursion (flexion-like motions): a repetition leaves rest (below `low_deg`), passes
  `high_deg` and comes back below `low_deg`. The elbow's repetitions are labelled by their peak:
  `flexion_90` below `max_split_deg`, `flexion_max` above (the paper's Table 4 items 1a/1b).
- cycle (pronation-supination, rotations): leaves neutral (|angle| < `low_deg`), reaches both
  +`high_deg` and -`high_deg` (either order) and comes back to neutral.

A repetition longer than `max_rep_s` is a held posture (e.g. the elbow kept at 90° for the
pronation block), not counted. Hysteresis (two thresholds) keeps noise around one threshold
from counting twice. The detectors run on runs of threshold zones, so per-sample Python work is
avoided: cost is a few numpy passes per batch. A joint's trackers share what only depends on
the times (the velocity's time base: one 2-D pass for all motions while every angle is finite).

Live analytics are cumulative (every repetition so far, each period): a finished repetition
never changes, so its JSON is kept and a snapshot's payload (`JointAnalytics.payload`) costs the
new repetitions plus a byte join, not the whole session again (the same bytes as
`snapshot(...).to_bytes()`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from schemas.joints import JOINTS, Joint
from schemas.messages import Analytics, CalibrationQuality, MotionAnalytics, Repetition


@dataclass(frozen=True)
class Detector:
    """Repetition detector of one motion: `kind` "excursion" or "cycle"; thresholds in degrees."""

    kind: str = "excursion"
    low_deg: float = 10.0
    high_deg: float = 30.0
    exercise: str = ""  # label; "" = the motion name
    max_split_deg: float | None = None  # excursion: peak above -> f"{exercise}_max" style label
    labels: tuple[str, str] = ("", "")  # (below split, above split)
    max_rep_s: float = 10.0


# Per (joint, motion) detectors; any other motion gets DEFAULT_DETECTOR (an excursion).
DETECTORS: dict[tuple[str, str], Detector] = {
    ("elbow", "flexion"): Detector(
        "excursion",
        low_deg=20.0,
        high_deg=45.0,
        max_split_deg=115.0,
        labels=("flexion_90", "flexion_max"),
    ),
    ("elbow", "pronation"): Detector("cycle", low_deg=10.0, high_deg=30.0, exercise="pronation"),
    ("shoulder", "rotation"): Detector("cycle", low_deg=10.0, high_deg=25.0),
    ("hip", "rotation"): Detector("cycle", low_deg=10.0, high_deg=25.0),
    ("knee", "rotation"): Detector("cycle", low_deg=5.0, high_deg=15.0),
    ("ankle", "rotation"): Detector("cycle", low_deg=5.0, high_deg=15.0),
    ("wrist", "deviation"): Detector("cycle", low_deg=5.0, high_deg=15.0),
    ("ankle", "inversion"): Detector("cycle", low_deg=5.0, high_deg=15.0),
}
DEFAULT_DETECTOR = Detector("excursion", low_deg=10.0, high_deg=30.0)

_MIN, _MAX = np.minimum.reduce, np.maximum.reduce  # array.min()/max() without the wrapper

# Detector states besides the zones +1/-1 (excursion active / cycle's first extreme).
REST, BOTH, VOID = 0, 2, 9
DIGEST_SAMPLES = 256  # JointAnalytics runs its trackers on chunks this large
REST_MARGIN_DEG = 2.0  # a repetition starts where the angle last sat this close to its rest level
# A motion's empty repetition list in an Analytics payload (a key: inside a JSON string its
# quotes would be escaped, so the bytes occur once per motion, in order).
_NO_REPS = b'"repetitions":[]'
_NO_MOTIONS = b'"motions":[]'  # (the same for the message's motions)


@dataclass
class _Buffer:
    """Samples since the current candidate repetition started: t ns, angle and velocity deg(/s)."""

    t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    a: np.ndarray = field(default_factory=lambda: np.zeros(0))
    w: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def extend(self, t: np.ndarray, a: np.ndarray, w: np.ndarray) -> None:
        self.t = np.concatenate([self.t, t])
        self.a = np.concatenate([self.a, a])
        self.w = np.concatenate([self.w, w])

    def drop_first(self, n: int) -> None:
        self.t, self.a, self.w = self.t[n:], self.a[n:], self.w[n:]


class MotionTracker:
    """ROM, peak velocity and repetitions of one motion column (degrees, session time ns).

    `column` e.g. "right_elbow_flexion_deg"; `name` the motion name (default exercise label);
    `detector` thresholds; `velocity_span_s` time base of the velocity difference, s.
    """

    def __init__(
        self, *, column: str, name: str, detector: Detector, velocity_span_s: float = 0.05
    ) -> None:
        self.column = column
        self.detector = detector
        self.exercise = detector.exercise or name
        self.span_ns = int(velocity_span_s * 1e9)
        self.min_deg = np.inf
        self.max_deg = -np.inf
        self.peak_velocity = 0.0
        self.repetitions: list[Repetition] = []
        self.counts: dict[str, int] = {}
        self._hist_t = np.zeros(0, np.int64)  # recent samples for the velocity difference
        self._hist_a = np.zeros(0)
        self._buf = _Buffer()
        self._state = REST  # excursion: 1 active; cycle: +1/-1 one extreme seen, BOTH
        self._start = 0  # index in _buf of the last rest sample before the candidate
        self._rest_first = 0  # index in _buf where the rest before the candidate began
        self._reps_json: list[bytes] = []  # each repetition's JSON (finished: never changes)
        self._reps_joined = (0, b"")  # (repetitions joined, their JSON list's items)
        self._motion_json: tuple = (None, b"")  # (figures, snapshot's JSON) (`motion_json`)
        # Zone table (see `_zones`): with side="right", bin i holds edges[i-1] <= a < edges[i].
        lo, hi, up = detector.low_deg, detector.high_deg, np.inf
        self._edges: np.ndarray | None = None
        self._lut = np.zeros(0, np.int8)
        cycle = detector.kind == "cycle"
        if (0 < lo < hi) if cycle else (lo < hi):  # (else the masks' overriding order decides)
            if cycle:  # a < -hi; [-hi, -lo]; (-lo, lo); [lo, hi]; a > hi
                self._edges = np.array([-hi, np.nextafter(-lo, up), lo, np.nextafter(hi, up)])
                self._lut = np.array([-1, 9, 0, 9, 1], np.int8)
            else:  # a < lo; [lo, hi]; a > hi
                self._edges = np.array([lo, np.nextafter(hi, up)])
                self._lut = np.array([0, 9, 1], np.int8)

    # --- input -----------------------------------------------------------------------------
    def push(self, t_ns: np.ndarray, deg: np.ndarray) -> list[Repetition]:
        """Add samples: times (N,) int64 ns, angles (N,) degrees (NaN ignored). New reps out."""
        # (Per call a few dozen numpy calls on ~100 samples: their overhead is the cost, so
        # the cheapest equivalent forms: count_nonzero rather than all, slices not indices.)
        t_ns = np.asarray(t_ns, dtype=np.int64)
        deg = np.asarray(deg, dtype=np.float64)
        ok = np.isfinite(deg)
        if np.count_nonzero(ok) != len(ok):
            t_ns, deg = t_ns[ok], deg[ok]
        if len(t_ns) == 0:
            return []
        w = self._velocity(t_ns, deg)
        fin = np.isfinite(w)
        n_fin = np.count_nonzero(fin)
        peak = float(_MAX(np.abs(w if n_fin == len(w) else w[fin]))) if n_fin else None
        return self._add(t_ns, deg, w, peak)

    def _add(
        self,
        t_ns: np.ndarray,
        deg: np.ndarray,
        w: np.ndarray,
        peak: float | None,
        *,
        column: np.ndarray | None = None,
    ) -> list[Repetition]:
        """Finite samples with their velocities (`peak` the largest finite |w|, None: none;
        `column` the same angles as `deg` where the range is taken, default `deg`)."""
        c = deg if column is None else column
        self.min_deg = min(self.min_deg, float(_MIN(c)))
        self.max_deg = max(self.max_deg, float(_MAX(c)))
        if peak is not None:
            self.peak_velocity = max(self.peak_velocity, peak)
        base = len(self._buf.t)
        self._buf.extend(t_ns, deg, w)
        new = self._detect(base)
        self._trim()
        return new

    def _velocity(self, t: np.ndarray, a: np.ndarray) -> np.ndarray:
        """deg/s at each new sample: backward difference over ~span (NaN across long gaps)."""
        n_hist = len(self._hist_t)
        ht = np.concatenate([self._hist_t, t])
        ha = np.concatenate([self._hist_a, a])
        tn = ht[n_hist:]  # the new samples
        j = ht.searchsorted(tn - self.span_ns, side="right") - 1
        np.maximum(j, 0, out=j)
        dt = (tn - ht.take(j)) * 1e-9  # (take: the same as ht[j], cheaper)
        ok = (dt > 0) & (dt <= 4 * self.span_ns * 1e-9)
        w = np.full(len(tn), np.nan)
        np.divide(ha[n_hist:] - ha.take(j), dt, out=w, where=ok)
        # The history: samples within 2 spans of the newest (times increase: a suffix).
        cut = int(ht.searchsorted(ht[-1] - 2 * self.span_ns, side="left"))
        self._hist_t, self._hist_a = ht[cut:], ha[cut:]
        return w

    # --- repetitions -----------------------------------------------------------------------
    def _zones(self, a: np.ndarray) -> np.ndarray:
        """Zone of each (finite) angle: 0 rest, +1/-1 past the high threshold, 9 between."""
        # One searchsorted over the thresholds and a table: the same zones as the masks
        # (z[a < low] = 0; z[a > high] = 1; ...), strict inequalities kept by nextafter.
        if self._edges is None:
            return self._zones_masks(a)
        return self._lut[self._edges.searchsorted(a, side="right")]

    def _zones_masks(self, a: np.ndarray) -> np.ndarray:
        d = self.detector
        z = np.full(len(a), 9, np.int8)  # 9 = between thresholds: does not change state
        if d.kind == "cycle":
            z[np.abs(a) < d.low_deg] = 0
            z[a > d.high_deg] = 1
            z[a < -d.high_deg] = -1
        else:
            z[a < d.low_deg] = 0
            z[a > d.high_deg] = 1
        return z

    def _detect(self, base: int) -> list[Repetition]:
        """Run the state machine over the zone runs of the samples from `base` on."""
        z = self._zones(self._buf.a[base:])
        idx = (z != 9).nonzero()[0]
        if len(idx) == 0:
            return []
        zz = z[idx]
        change = (zz[1:] != zz[:-1]).nonzero()[0]
        if len(change) == 0:  # one run (most batches): no run arrays to build
            runs = [(int(zz[0]), int(idx[0]) + base, int(idx[-1]) + base)]
        else:
            starts = np.concatenate(([0], change + 1))
            ends = np.concatenate([starts[1:], [len(zz)]]) - 1
            runs = zip(
                zz[starts].tolist(), (idx[starts] + base).tolist(), (idx[ends] + base).tolist(),
                strict=True,
            )  # fmt: skip
        cycle = self.detector.kind == "cycle"
        new: list[Repetition] = []
        for zone, first, last in runs:
            st = self._state
            if zone == 0:
                if st == BOTH or (st == 1 and not cycle):
                    rep = self._finish(first)
                    if rep is not None:
                        new.append(rep)
                    st = REST
                elif st == VOID:
                    st = REST
                if st == REST:
                    if self._state != REST:
                        self._rest_first = first  # a new rest run begins
                    self._start = last  # the last rest sample before leaving rest
            elif st == REST:
                st = zone  # excursion: 1 = active; cycle: the first extreme seen (+1/-1)
            elif cycle and st == -zone:
                st = BOTH
            self._state = st
        return new

    def _finish(self, end: int) -> Repetition | None:
        """Close the candidate at buffer index `end` (first sample back at rest)."""
        b, d = self._buf, self.detector
        # The movement starts where the angle last sat at its rest level (within REST_MARGIN),
        # so the repetition's ROM includes the extension it started from.
        rest = b.a[self._rest_first : self._start + 1]
        level = np.abs(rest) if d.kind == "cycle" else rest
        i0 = self._rest_first + int(np.flatnonzero(level <= level.min() + REST_MARGIN_DEG)[-1])
        t0, t1 = int(b.t[i0]), int(b.t[end])
        if (t1 - t0) * 1e-9 > d.max_rep_s:
            return None  # a held posture, not a repetition
        # ROM over the rest it started from and the movement; velocity over the movement.
        a, w = b.a[self._rest_first : end + 1], b.w[i0 : end + 1]
        peak = float(np.nanmax(np.abs(w))) if np.any(np.isfinite(w)) else 0.0
        hi = float(a.max())
        if d.max_split_deg is not None:
            label = d.labels[1] if hi > d.max_split_deg else d.labels[0]
        else:
            label = self.exercise
        self.counts[label] = self.counts.get(label, 0) + 1
        rep = Repetition(
            index=len(self.repetitions) + 1,
            exercise=label,
            t_start_ns=t0,
            t_end_ns=t1,
            min_deg=float(a.min()),
            max_deg=hi,
            peak_velocity_deg_s=peak,
        )
        self.repetitions.append(rep)
        return rep

    def _trim(self) -> None:
        """Drop samples before the rest run (at most max_rep_s kept); abandon held postures."""
        b = self._buf
        if len(b.t) == 0:
            return
        max_ns = int(self.detector.max_rep_s * 1e9)
        if self._state not in (REST, VOID) and b.t[-1] - b.t[self._start] > max_ns:
            self._state = VOID  # a held posture: wait for rest again, count nothing
        if self._state == VOID:
            cut = len(b.t) - 1
            self._start = self._rest_first = cut
        else:
            old = int(b.t.searchsorted(b.t[-1] - max_ns))
            self._rest_first = min(max(self._rest_first, old), self._start)
            cut = self._rest_first
        if cut > 0:
            b.drop_first(cut)
            self._start -= cut
            self._rest_first -= cut

    # --- output ----------------------------------------------------------------------------
    def snapshot(self) -> MotionAnalytics:
        return self._snapshot(list(self.repetitions))

    def _snapshot(self, repetitions: list[Repetition]) -> MotionAnalytics:
        has = np.isfinite(self.min_deg)
        return MotionAnalytics(
            column=self.column,
            min_deg=float(self.min_deg) if has else 0.0,
            max_deg=float(self.max_deg) if has else 0.0,
            peak_velocity_deg_s=self.peak_velocity,
            repetitions=repetitions,
            counts=dict(self.counts),
        )

    def motion_json(self) -> bytes:
        """`snapshot().to_bytes()`, byte for byte: kept until a figure or the repetitions
        change (late in a session most periods change nothing but the message's time)."""
        # The figures' own objects: a kept float is the same object (min/max return one of
        # their arguments), so `is` tells exactly that nothing changed.
        key = (self.min_deg, self.max_deg, self.peak_velocity, len(self.repetitions))
        seen, out = self._motion_json
        same = seen is not None and seen[3] == key[3]
        if same and seen[0] is key[0] and seen[1] is key[1] and seen[2] is key[2]:
            return out
        light = self._snapshot([]).to_bytes()
        parts = light.split(_NO_REPS)
        if len(parts) != 2:  # (cannot happen: see _NO_REPS)
            out = self.snapshot().to_bytes()
        else:
            out = b"".join((parts[0], b'"repetitions":[', self.repetitions_json(), b"]", parts[1]))
        self._motion_json = (key, out)
        return out

    def repetitions_json(self) -> bytes:
        """The items of `repetitions` as JSON (`snapshot().to_bytes()`'s list, without the
        brackets): each repetition serialised once, the list joined once per new repetition."""
        n, joined = self._reps_joined
        if n != len(self.repetitions):
            for rep in self.repetitions[len(self._reps_json) :]:
                self._reps_json.append(rep.to_bytes())
            joined = b",".join(self._reps_json)
            self._reps_joined = (len(self._reps_json), joined)
        return joined


class JointAnalytics:
    """Analytics of one joint of one side: a `MotionTracker` per motion (`schemas.joints`)."""

    def __init__(self, *, side: str, joint: Joint | str, velocity_span_s: float = 0.05) -> None:
        self.side = side
        self.joint = JOINTS[joint] if isinstance(joint, str) else joint
        self.joint_id = f"{side}_{self.joint.name}"
        self.samples = 0
        self.last_t_ns = 0
        self._pending_t: list[np.ndarray] = []
        self._pending_a: list[np.ndarray] = []
        self._pending_n = 0
        # The trackers' velocity history while every angle was finite (one for all motions,
        # `_velocity`); `_shared` False: each tracker keeps its own (a column dropped samples).
        self._shared = True
        self._hist_t = np.zeros(0, np.int64)
        self._hist_a = np.zeros((len(self.joint.motions), 0))  # (M, K)
        self.trackers = [
            MotionTracker(
                column=col,
                name=m.name,
                detector=DETECTORS.get((self.joint.name, m.name), DEFAULT_DETECTOR),
                velocity_span_s=velocity_span_s,
            )
            for m, col in zip(self.joint.motions, self.joint.columns(side), strict=True)
        ]

    def push(self, t_ns: np.ndarray, angles_rad: np.ndarray) -> list[Repetition]:
        """Add a joint batch: times (N,) ns, angles (N, 3) rad (motion order).

        Queued and run in chunks of `DIGEST_SAMPLES` (the hot path sees small batches; the
        result does not depend on the chunking); returns the repetitions completed now.
        """
        if len(t_ns) == 0:
            return []
        self.samples += len(t_ns)
        self.last_t_ns = int(t_ns[-1])
        self._pending_t.append(np.asarray(t_ns, dtype=np.int64))
        self._pending_a.append(np.asarray(angles_rad, dtype=np.float64))
        self._pending_n += len(t_ns)
        return self.digest() if self._pending_n >= DIGEST_SAMPLES else []

    def digest(self) -> list[Repetition]:
        """Run the trackers on everything queued; returns the repetitions completed."""
        if not self._pending_n:
            return []
        t = np.concatenate(self._pending_t)
        deg = np.rad2deg(np.concatenate(self._pending_a))
        self._pending_t, self._pending_a, self._pending_n = [], [], 0
        m = len(self.trackers)
        new: list[Repetition] = []
        # Each motion's angles as a contiguous row (cheap row-wise numpy calls).
        rows = np.ascontiguousarray(deg[:, :m].T)
        fin = np.isfinite(rows)
        if np.count_nonzero(fin) == fin.size:
            if self._shared:
                w, peaks = self._velocity(t, rows)
                for k, tr in enumerate(self.trackers):
                    # (min/max over the column, as `push` takes it: the same reduction loop)
                    new += tr._add(t, rows[k], w[k], None if peaks is None else peaks[k],
                                   column=deg[:, k])  # fmt: skip
                return new
        elif self._shared:  # a column dropped samples: each tracker on its own from here
            self._shared = False
            for k, tr in enumerate(self.trackers):
                tr._hist_t, tr._hist_a = self._hist_t, self._hist_a[k]
        for k, tr in enumerate(self.trackers):
            new += tr.push(t, deg[:, k])
        h = self.trackers[0]._hist_t
        if all(np.array_equal(tr._hist_t, h) for tr in self.trackers[1:]):
            # The same velocity history again (the dropped samples aged out): shared.
            self._hist_t = h
            self._hist_a = np.stack([tr._hist_a for tr in self.trackers])
            self._shared = True
        return new

    def _velocity(self, t: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, list[float] | None]:
        """`MotionTracker._velocity` of every motion at once (the same times, all finite;
        `a` (M, N) degrees): (M, N) deg/s, and each motion's largest finite |velocity| (None:
        none finite)."""
        ht = np.concatenate([self._hist_t, t])
        ha = np.concatenate([self._hist_a, a], axis=1)
        span = self.trackers[0].span_ns
        j = ht.searchsorted(t - span, side="right") - 1
        np.maximum(j, 0, out=j)
        dt = (t - ht.take(j)) * 1e-9
        ok = (dt > 0) & (dt <= 4 * span * 1e-9)
        n_ok = np.count_nonzero(ok)
        if n_ok == len(t):  # (the usual case: the same quotients, no mask or fill needed)
            w = np.divide(a - ha.take(j, axis=1), dt)
        else:
            w = np.full(a.shape, np.nan)
            np.divide(a - ha.take(j, axis=1), dt, out=w, where=ok)
        cut = int(ht.searchsorted(ht[-1] - 2 * span, side="left"))
        self._hist_t, self._hist_a = ht[cut:], ha[:, cut:]
        # Where the time base is valid the velocity is finite (finite angles, dt > 0).
        if not n_ok:
            return w, None
        aw = np.abs(w if n_ok == len(t) else w[:, ok])
        return w, _MAX(aw, axis=1).tolist()

    def snapshot(
        self,
        *,
        site: str,
        bed: str,
        t_ns: int | None = None,
        calibration_quality: CalibrationQuality | None = None,
    ) -> Analytics:
        """`schemas.messages.Analytics` of everything pushed so far."""
        self.digest()
        return self._analytics(site, bed, t_ns, calibration_quality,
                               [tr.snapshot() for tr in self.trackers])  # fmt: skip

    def _analytics(self, site, bed, t_ns, quality, motions) -> Analytics:
        return Analytics(
            site=site,
            bed=bed,
            t_ns=self.last_t_ns if t_ns is None else int(t_ns),
            joint=self.joint_id,
            motions=motions,
            calibration_quality=quality,
        )

    def payload(
        self,
        *,
        site: str,
        bed: str,
        t_ns: int | None = None,
        calibration_quality: CalibrationQuality | None = None,
    ) -> bytes:
        """`snapshot(...).to_bytes()`, byte for byte, at the cost of what changed since the
        last payload: the message without motions, each motion's kept JSON joined in."""
        self.digest()
        light = self._analytics(site, bed, t_ns, calibration_quality, []).to_bytes()
        parts = light.split(_NO_MOTIONS)
        if len(parts) != 2:  # (cannot happen: see _NO_REPS)
            return self.snapshot(site=site, bed=bed, t_ns=t_ns,
                                 calibration_quality=calibration_quality).to_bytes()  # fmt: skip
        motions = b",".join([tr.motion_json() for tr in self.trackers])
        return b"".join((parts[0], b'"motions":[', motions, b"]", parts[1]))
