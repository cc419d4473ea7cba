"""Per-bed kinematics (pure): segment batches in, joint-angle batches, analytics and the
functional calibration out. The Zenoh edge (`service.py`) only moves bytes.

A `BedKinematics` learns the bed's segments from the data; each joint of `schemas.joints`
whose two segments have both been seen gets a `JointAligner` (align.py), a `JointAnalytics`
(analytics.py) and, for a joint with a functional movement (`functional.JOINT_SPECS`: elbow,
knee, wrist, shoulder), a `FunctionalCalibrator` (functional.py). Until the
functional estimate is accepted (after the first flexion repetitions) the angles use the static
calibration alone; from then on the corrected joint frame. The estimate is refined from all
the movement so far whenever a repetition completes and replaces the applied one when it moved
by more than `REPUBLISH_DEG`; it is withdrawn if more movement makes it insignificant; a new
static calibration (or a segment's frame changing, FLAG_CALIBRATED) starts it over.

Each joint's calibration quality figure (quality.py) is computed from the static calibration's
window evidence and the functional estimate in force (`joint_quality`), and goes out with the
joint's analytics (`Analytics.calibration_quality`).
"""

from __future__ import annotations

import itertools
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from schemas.batches import FLAG_CALIBRATED
from schemas.joints import joints_for, split_joint_id
from schemas.messages import Analytics, Calibration, CalibrationQuality, SensorCalibration
from schemas.quat import qangle, qconj, qmirror, qmul
from services.kinematics.align import MS, Aligned, JointAligner
from services.kinematics.analytics import JointAnalytics
from services.kinematics.angles import (
    euler,
    joint_batch,
    joint_frame_quat,
    motions_from_euler,
    relative_quat,
)
from services.kinematics.functional import (
    IDENTITY,
    JOINT_SPECS,
    FunctionalCalibrator,
    FunctionalParams,
    FunctionalResult,
)
from services.kinematics.heading import LiveHeading, MagDisturbance, live_heading
from services.kinematics.quality import JointQuality, evidence_from_calibration, joint_quality

FUNCTIONAL_JOINTS = tuple(JOINT_SPECS)  # joints with a functional calibration
# A joint whose second segment appears late starts from the first one's last second of data.
RECENT_NS = 1_000_000_000
RECENT_BATCHES = 64
REPUBLISH_DEG = 0.25  # a refined estimate replaces the applied one when it moved this much
APPLY_DELAY_NS = 500_000_000  # an estimate applies this long after the data it used


def _corrected(q_rel: np.ndarray, result: FunctionalResult | None) -> np.ndarray:
    """Relative orientations (N, 4) in the functional joint frame K_p⁻¹ q K_d (or as they are)."""
    if result is None or not len(q_rel):
        return q_rel
    kp, kd = result.correction
    return qmul(qmul(qconj(kp), q_rel), kd)


def corrected_sensors(
    sensors: list[SensorCalibration], corrections: dict[str, np.ndarray], side: str
) -> list[SensorCalibration]:
    """The sensor entries of a static calibration on the segments `corrections` names (segment
    -> K (4,) wxyz, as `FunctionalResult.k_prox`/`k_dist`, in the mirrored space for the left
    `side`), as a functional calibration publishes them: the equivalent mount R_AS' = K⁻¹ R_AS
    (K in real space, P K P on the left) with w >= 0, and `correction_deg` the angle between
    R_AS' and the nominal mount."""
    ks = {seg: qmirror(k) for seg, k in corrections.items()} if side == "left" else corrections
    out = []
    for s in sensors:
        k = ks.get(s.segment)
        if k is None:
            continue
        q_as = qmul(qconj(k), np.asarray(s.sensor_to_segment))
        q_as = -q_as if q_as[0] < 0 else q_as
        off = qmul(q_as, qconj(np.asarray(s.mount_nominal)))
        out.append(
            s.model_copy(
                update={
                    "sensor_to_segment": tuple(float(x) for x in q_as),
                    "correction_deg": float(np.rad2deg(qangle(off))),
                }
            )
        )
    return out


def _moved_deg(a: FunctionalResult, b: FunctionalResult) -> float:
    """Largest angle between the corrections of two estimates, degrees."""
    d = [qangle(qmul(qconj(x), y)) for x, y in ((a.k_prox, b.k_prox), (a.k_dist, b.k_dist))]
    return float(np.rad2deg(max(d)))


Pulled = tuple["BedKinematics", "JointState", Aligned]


def _heading_corrected(bed: BedKinematics, js: JointState, a: Aligned) -> Pulled:
    """The distal samples heading-corrected by the joint's live filter (heading.LiveHeading:
    the bed's `heading` setting, from its static calibration) in the applied functional joint
    frames; as they are before the calibration and, for a joint with a functional calibration,
    until it is accepted or found not significant (the static frames are the joint's then): in
    the static frames a mounting error biases δ, and a biased δ would keep the functional
    estimate from being accepted."""
    if js.heading is None or not len(a) or not bed._calibrated(js):
        return bed, js, a
    static_is_joint = js.estimate is not None and js.estimate.not_significant
    if js.result is None and js.functional is not None and not static_is_joint:
        return bed, js, a
    kp = kd = None
    if js.result is not None:
        kp, kd = js.result.correction
        if js.side == "left":
            kp, kd = qmirror(kp), qmirror(kd)
    qd = js.heading.update(a.t_ns, a.q_prox, a.q_dist, k_prox=kp, k_dist=kd)
    return bed, js, Aligned(a.t_ns, a.q_prox, qd, a.stale)


def joint_batches(
    pulled: list[Pulled], *, digests: list[tuple[BedKinematics, JointState]] | None = None
) -> list[tuple[BedKinematics, JointState, np.ndarray]]:
    """Joint angles of aligned samples, every joint of a kind and side at once: (bed, joint,
    `JOINT` batch) in the order of `pulled`. Relative orientation, mirroring, the functional
    correction and the Euler decomposition are row by row, so one call over many beds' rows
    gives each row exactly what a call per joint gives (bit for bit), at the cost of one.
    Feeds each joint's functional calibrator and analytics on the way; with `digests`, the
    calibrators only queue, and those with a digest due are appended there (the caller
    digests them later: `BedKinematics.digest_functional`)."""
    groups: dict[tuple[str, str], list[int]] = {}
    for i, (_, js, _) in enumerate(pulled):
        groups.setdefault((js.joint.name, js.side), []).append(i)
    out: list = [None] * len(pulled)
    for idx in groups.values():
        items = [_heading_corrected(*pulled[i]) for i in idx]
        js0 = items[0][1]
        if len(items) == 1:
            _, _, a = items[0]
            qp, qd, t = a.q_prox, a.q_dist, a.t_ns
        else:
            qp = np.concatenate([a.q_prox for _, _, a in items])
            qd = np.concatenate([a.q_dist for _, _, a in items])
            t = np.concatenate([a.t_ns for _, _, a in items])
        q_rel = joint_frame_quat(js0.side, relative_quat(qp, qd))
        bounds = list(itertools.accumulate((len(a) for _, _, a in items), initial=0))
        q = q_rel
        fixed: list[tuple[int, int, FunctionalResult]] = []  # rows with a steady correction
        for k, (bed, js, a) in enumerate(items):
            lo, hi = bounds[k], bounds[k + 1]
            if js.functional is not None and bed._calibrated(js):
                f = js.functional
                f.push(a.t_ns, q_rel[lo:hi], digest=digests is None)
                if digests is not None and f.digest_due:
                    digests.append((bed, js))
            if js.staged is not None:  # samples from the staged time on take the new one
                if q is q_rel:
                    q = q_rel.copy()
                new, from_ns = js.staged
                cut = int(np.searchsorted(a.t_ns, from_ns))
                part = q_rel[lo:hi]
                q[lo:hi] = np.concatenate(
                    [_corrected(part[:cut], js.result), _corrected(part[cut:], new)]
                )
                if cut < len(a.t_ns):
                    js.result, js.staged = new, None
            elif js.result is not None:
                fixed.append((lo, hi, js.result))
        if fixed:
            reps = [hi - lo for lo, hi, _ in fixed]
            kp = np.repeat(np.stack([r.correction[0] for *_, r in fixed]), reps, axis=0)
            kd = np.repeat(np.stack([r.correction[1] for *_, r in fixed]), reps, axis=0)
            if len(kp) == len(q_rel):  # every row (the usual case once all are accepted)
                q = qmul(qmul(qconj(kp), q_rel), kd)
            else:
                if q is q_rel:
                    q = q_rel.copy()
                # The fixed rows: each range's start, then + 1 (one arange for all of them).
                starts = np.array([a for a, _, _ in fixed], np.int64)
                rows = np.repeat(starts - np.cumsum([0, *reps[:-1]]), reps) + np.arange(len(kp))
                q[rows] = qmul(qmul(qconj(kp), q[rows]), kd)
        angles = motions_from_euler(js0.joint, euler(js0.joint, q))
        batch = joint_batch(t, angles)
        for k, (bed, js, a) in enumerate(items):
            lo, hi = bounds[k], bounds[k + 1]
            js.analytics.push(a.t_ns, angles[lo:hi])
            bed.angles_out += hi - lo
            out[idx[k]] = (bed, js, batch[lo:hi])
    return out


@dataclass(frozen=True)
class Params:
    """Per-bed tuning: `stale_ms`, `tolerance_ms`, `max_wait_ms` (align.py), `functional` on/off,
    `functional_params` (functional.py), `velocity_span_s` (analytics.py)."""

    stale_ms: float = 100.0
    tolerance_ms: float = 10.0
    max_wait_ms: float = 250.0
    functional: bool = True
    functional_params: FunctionalParams = field(default_factory=FunctionalParams)
    velocity_span_s: float = 0.05


class JointState:
    """Everything kept for one joint of one bed."""

    def __init__(self, jid: str, p: Params) -> None:
        self.jid = jid
        self.side, self.joint = split_joint_id(jid)
        self.proximal, self.distal = self.joint.segments(self.side)
        self.aligner = JointAligner(
            stale_ns=int(p.stale_ms * MS),
            tolerance_ns=int(p.tolerance_ms * MS),
            max_wait_ns=int(p.max_wait_ms * MS),
        )
        self.analytics = JointAnalytics(
            side=self.side, joint=self.joint, velocity_span_s=p.velocity_span_s
        )
        use = p.functional and self.joint.name in FUNCTIONAL_JOINTS
        self.functional = (
            FunctionalCalibrator(params=p.functional_params, joint=self.joint.name) if use else None
        )
        self.result: FunctionalResult | None = None  # the accepted estimate, if any
        # The next estimate (None: back to the static frames) and the session time it applies
        # from: data time, so that a replay at any speed corrects the same samples.
        self.staged: tuple[FunctionalResult | None, int] | None = None
        self.last_reason: str | None = None  # why the latest attempt was refused
        self.estimate: FunctionalResult | None = None  # the latest attempt's result
        self.warned: str | None = None  # the grade a warning was last raised for
        self.quality: tuple[tuple, JointQuality | None] = ((), None)  # (inputs, figure)
        self.quality_message: tuple = (None, 0, None)  # (figure, calibration t, its message)
        self.heading: LiveHeading | None = None  # the joint-constraint heading, if the bed's

    def stage(self, result: FunctionalResult | None) -> int:
        """Apply `result` from APPLY_DELAY after the newest movement its estimate used (the
        calibrator's `evidence_ns`: a completed repetition's end, or a rising one's checkpoint);
        returns that session time (ns)."""
        f = self.functional
        from_ns = (f.evidence_ns if f else 0) + APPLY_DELAY_NS
        self.staged = (result, from_ns)
        return from_ns

    @property
    def latest(self) -> FunctionalResult | None:
        """The newest accepted estimate, staged or applied."""
        return self.staged[0] if self.staged is not None else self.result


class BedKinematics:
    """Kinematics of one bed. `site`, `bed` ids; `params` tuning (`Params`)."""

    def __init__(self, *, site: str, bed: str, params: Params | None = None) -> None:
        self.site = site
        self.bed = bed
        self.params = params or Params()
        self.segments: set[str] = set()
        self.calibrated: dict[str, bool] = {}  # segment -> its latest batch had FLAG_CALIBRATED
        self.joints: dict[str, JointState] = {}
        self.static: Calibration | None = None  # the latest accepted static calibration
        self.heading_mode = "magnetometer"  # the bed's `heading`, from its static calibration
        self.mag = MagDisturbance()  # `auto`: the segments' FLAG_MAG_DIST over time
        self.refusals: list[tuple[str, str]] = []  # (joint id, reason) of the latest attempt
        self.segments_in = 0
        self.angles_out = 0
        self.last_data_ns = 0  # the service's (monotonic) clock at the latest segment batch
        self._routes: dict[str, list] = {}  # segment -> the aligner inputs it feeds
        self._recent: dict[str, deque[tuple[np.ndarray, np.ndarray]]] = {}  # (t, q) batches

    # --- input -----------------------------------------------------------------------------
    def push(self, segment: str, batch: np.ndarray, *, now_ns: int) -> None:
        """A `SEGMENT` batch of `segment` in (queued: `process` computes the joints)."""
        if len(batch) == 0:
            return
        f = batch["flags"]  # calibrated or not per batch (a calibration applies between them)
        cal = bool(int(f[0]) & int(f[-1]) & FLAG_CALIBRATED)
        self.push_columns(
            segment, batch["t_ns"], batch["quat"], calibrated=cal, now_ns=now_ns, flags=f
        )

    def push_columns(
        self,
        segment: str,
        t: np.ndarray,
        q: np.ndarray,
        *,
        calibrated: bool,
        now_ns: int,
        flags: np.ndarray | None = None,
    ) -> None:
        """`push` of a batch given as its columns, times (N,) ns and quaternions (N, 4), N > 0,
        `calibrated` its FLAG_CALIBRATED (the engine takes a bundle's columns once), `flags`
        (N,) its flags (heading `auto` reads FLAG_MAG_DIST from them)."""
        if flags is not None and self.heading_mode == "auto":
            self.mag.push(segment, t, flags)
        self.segments_in += len(t)
        self.last_data_ns = now_ns
        if segment not in self.segments:
            self._new_segment(segment, now_ns=now_ns)
        recent = self._recent.get(segment)
        if recent is None:
            recent = self._recent[segment] = deque(maxlen=RECENT_BATCHES)
        recent.append((t, q))  # the latest batches, to start joints that appear later
        if self.calibrated.get(segment) != calibrated:
            # The segment's frame changed (static calibration applied or dropped): movement
            # gathered in the old frame does not describe the new one.
            self.calibrated[segment] = calibrated
            self._reset_functional({segment})
        for push in self._routes.get(segment, ()):
            push(t, q, now_ns=now_ns)

    def _new_segment(self, segment: str, *, now_ns: int) -> None:
        self.segments.add(segment)
        for jid in joints_for(self.segments):
            if jid not in self.joints:
                self.joints[jid] = js = JointState(jid, self.params)
                js.heading = live_heading(js.joint.name, self.heading_mode, mag=self.mag,
                                          segments=(js.proximal, js.distal))  # fmt: skip
                # The other segment came first: its recent samples start the new joint.
                other = js.proximal if segment == js.distal else js.distal
                push = js.aligner.push_proximal if other == js.proximal else js.aligner.push_distal
                recent = list(self._recent.get(other, []))
                newest = int(recent[-1][0][-1]) if recent else 0
                for t, q in recent:
                    if int(t[-1]) >= newest - RECENT_NS:
                        push(t, q, now_ns=now_ns)
        self._routes = {}
        for js in self.joints.values():
            self._routes.setdefault(js.proximal, []).append(js.aligner.push_proximal)
            self._routes.setdefault(js.distal, []).append(js.aligner.push_distal)

    def process(self, *, now_ns: int, flush: bool = False) -> list[tuple[str, np.ndarray]]:
        """Align what was pushed, decide samples that waited too long (or all, `flush`);
        returns (joint id, `JOINT` batch) pairs. Called once per round of messages, so under
        load many small batches go through together (the cost is mostly per call; the engine
        goes further and computes every bed's joints of a round together, `joint_batches`)."""
        done = joint_batches(self.pull(now_ns=now_ns, flush=flush))
        return [(js.jid, x) for _, js, x in done]

    def pull(self, *, now_ns: int, flush: bool = False) -> list[Pulled]:
        """The aligned samples of every joint with something to decide (`process`'s first
        half): (this bed, joint, `Aligned`) for `joint_batches`."""
        out = []
        for js in self.joints.values():
            if flush or js.aligner.has_input or js.aligner.pending:
                a = js.aligner.pull(now_ns=now_ns, flush=flush)
                if len(a):
                    out.append((self, js, a))
        return out

    @property
    def waiting(self) -> bool:
        """Distal samples wait for their proximal ones (a later `process` decides them)."""
        return any(js.aligner.pending for js in self.joints.values())

    @property
    def stale_skipped(self) -> int:
        return sum(js.aligner.stale for js in self.joints.values())

    # --- functional calibration ------------------------------------------------------------
    def try_functional(self, *, news_only: bool = False) -> list[Calibration]:
        """Estimate again from all the movement so far; returns a `Calibration` per joint whose
        accepted estimate is new or moved by more than `REPUBLISH_DEG` (then applied).

        `news_only`: only joints whose calibrator saw a repetition complete since its latest
        estimate (cheap to call often: the early estimate is published as soon as the
        repetition that makes it acceptable is in). Refusals whose reason changed are listed
        in `refusals` (joint id, reason) until the next call.
        """
        self.refusals = []
        out: list[Calibration] = []
        for js in self.joints.values():
            if js.functional is None or (news_only and not js.functional.has_news):
                continue
            out += self._estimate(js)
        return out

    def digest_functional(self, jid: str) -> bool:
        """The joint's queued samples digested (see `joint_batches`): whether a repetition
        completed (`estimate_functional` has news). False for a joint that is gone."""
        js = self.joints.get(jid)
        if js is None or js.functional is None:
            return False
        js.functional.digest()
        return js.functional.has_news

    def estimate_functional(self, jid: str) -> list[Calibration]:
        """`try_functional` for one joint, if it has news (as `news_only`)."""
        self.refusals = []
        js = self.joints.get(jid)
        if js is None or js.functional is None or not js.functional.has_news:
            return []
        return self._estimate(js)

    def _estimate(self, js: JointState) -> list[Calibration]:
        assert js.functional is not None
        res = js.estimate = js.functional.estimate()
        if not res.ok:
            if res.reason != js.last_reason:
                self.refusals.append((js.jid, res.reason or ""))
            js.last_reason = res.reason
            if res.not_significant and js.latest is not None:
                # More movement no longer supports the applied correction: back to the
                # static frames, and say so. Other refusals (e.g. one odd repetition)
                # leave the estimate accepted earlier applied.
                from_ns = js.stage(None)
                return [self.functional_message(js, withdrawn=res.reason, t_ns=from_ns)]
            return []
        js.last_reason = None
        if js.latest is not None and _moved_deg(js.latest, res) <= REPUBLISH_DEG:
            return []
        from_ns = js.stage(res)
        return [self.functional_message(js, result=res, t_ns=from_ns)]

    def functional_message(
        self,
        js: JointState,
        *,
        result: FunctionalResult | None = None,
        withdrawn: str | None = None,
        t_ns: int | None = None,
    ) -> Calibration:
        """The accepted estimate as `Calibration(method="functional")`; with `withdrawn` (the
        reason) the static frames apply again: `ok=False`, the static mounts.

        `t_ns` is the session time from which the angles use it. The corrections are joint-
        frame rotations K (the joint's segment frame in the static one; real space, i.e.
        P K P for the left side), so the equivalent mount is R_AS' = K⁻¹ R_AS: each sensor
        entry of the static calibration is repeated with sensor_to_segment = R_AS' and
        correction_deg = the angle between R_AS' and the nominal mount (the field's meaning).
        The window and reference are the static calibration's: the calibration pose still
        defines the zero (functional.py); without a static calibration seen, the window is
        the movement used and there are no sensor entries.
        """
        assert js.functional is not None
        result = None if withdrawn is not None else (result or js.latest)
        assert result is not None or withdrawn is not None
        if result is None:
            ks = {js.proximal: IDENTITY, js.distal: IDENTITY}
        else:
            ks = {js.proximal: result.k_prox, js.distal: result.k_dist}
        static = self.static
        sensors = corrected_sensors(static.sensors if static is not None else [], ks, js.side)
        start, end = js.functional.span_ns
        if static is not None:
            start, end = static.window_start_ns, static.window_end_ns
        return Calibration(
            site=self.site,
            bed=self.bed,
            t_ns=js.analytics.last_t_ns if t_ns is None else t_ns,
            ok=withdrawn is None,
            reason=withdrawn,
            method="functional",
            trigger="auto",
            window_start_ns=start,
            window_end_ns=end,
            reference=static.reference if static is not None else None,
            sensors=sensors,
            heading=self.heading_mode,
        )

    def joint_quality(self, js: JointState) -> JointQuality | None:
        """The calibration quality figure of a joint now (quality.py): the static calibration's
        window evidence of its two sensors, and the functional estimate in force (or the latest
        one found not significant); None without a static calibration carrying the evidence.
        Recomputed only when one of those changed (health asks for every joint each second)."""
        if self.static is None:
            return None
        func = None
        if js.functional is not None:
            func = js.latest
            if func is None and js.estimate is not None and js.estimate.not_significant:
                func = js.estimate
        inputs = (self.static, func)
        seen = js.quality[0]
        if len(seen) == 2 and seen[0] is inputs[0] and seen[1] is inputs[1]:
            return js.quality[1]
        ev = {s.segment: evidence_from_calibration(s) for s in self.static.sensors}
        prox, dist = ev.get(js.proximal), ev.get(js.distal)
        q = None
        if prox is not None and dist is not None:
            q = joint_quality(js.jid, prox, dist, functional=func)
        js.quality = (inputs, q)
        return q

    def on_calibration(self, cal: Calibration) -> None:
        """A static calibration was applied upstream: the frames changed, start over."""
        if cal.method != "static" or not cal.ok:
            return
        self.static = cal
        self.heading_mode = cal.heading
        for js in self.joints.values():
            js.warned = None
            js.heading = live_heading(js.joint.name, cal.heading, t_ns=cal.t_ns,  # δ = 0 there
                                      mag=self.mag, segments=(js.proximal, js.distal))  # fmt: skip
        self._reset_functional({s.segment for s in cal.sensors} or set(self.segments))

    def _reset_functional(self, segments: set[str]) -> None:
        for js in self.joints.values():
            if js.proximal in segments or js.distal in segments:
                js.result = js.staged = js.estimate = None
                if js.functional is not None:
                    js.functional = FunctionalCalibrator(
                        params=self.params.functional_params, joint=js.joint.name
                    )

    def _calibrated(self, js: JointState) -> bool:
        """Both segments in static-calibrated frames (functional estimates need stable ones)."""
        return self.calibrated.get(js.proximal, False) and self.calibrated.get(js.distal, False)

    # --- analytics -------------------------------------------------------------------------
    def analytics(self) -> list[Analytics]:
        """Current analytics of every joint that produced samples."""
        return [
            js.analytics.snapshot(site=self.site, bed=self.bed, calibration_quality=q)
            for js, q in self._analytics_joints()
        ]

    def analytics_payloads(self) -> list[bytes]:
        """`analytics()` as their messages' bytes (the same bytes), at the cost of what is new
        since the last (`JointAnalytics.payload`): what the service publishes every period."""
        return [
            js.analytics.payload(site=self.site, bed=self.bed, calibration_quality=q)
            for js, q in self._analytics_joints()
        ]

    def _analytics_joints(self) -> list[tuple[JointState, CalibrationQuality | None]]:
        """The joints that produced samples, with their calibration quality message."""
        out = []
        t_cal = self.static.t_ns if self.static is not None else 0
        for js in self.joints.values():
            if not js.analytics.samples:
                continue
            q = self.joint_quality(js)
            msg = None
            if q is not None:
                # The message of a figure is built once (the figure changes with a calibration
                # or an estimate, the analytics every period).
                seen, t_seen, msg = js.quality_message
                if seen is not q or t_seen != t_cal:
                    msg = q.message(calibration_t_ns=t_cal)
                    js.quality_message = (q, t_cal, msg)
            out.append((js, msg))
        return out

    def reset_session(self) -> None:
        """New session: analytics start over (alignment and calibration carry on)."""
        for js in self.joints.values():
            js.analytics = JointAnalytics(
                side=js.side, joint=js.joint, velocity_span_s=self.params.velocity_span_s
            )
