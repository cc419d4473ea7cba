"""rerun 0.41 logging of the clinic: decoded batches and messages in, rerun entities out.

Entity paths (one subtree per bed, so the overview shows every bed and `--bed` one):

    clinic/<bed>/torso               LineStrips3D, static (the torso is not measured)
    clinic/<bed>/label               Points3D label above the head, static
    clinic/<bed>/limbs/<side>_<limb> LineStrips3D: attach point, elbow, wrist, ... per sample
    clinic/<bed>/segments/<segment>  Transform3D + TransformAxes3D: the segment frame
    clinic/<bed>/angles/<column>     Scalars, degrees
    clinic/<bed>/analytics           TextDocument (markdown): current ROM and repetition counts,
                                     and each joint's calibration quality grade
    clinic/<bed>/calibration_quality/<joint>  Scalars, degrees: kinematics' ± figure
    clinic/<bed>/events              TextLog: calibration results, quality grades (a poor one
                                     WARN), session events

Every timed value goes through `send_columns` on the `session_time` timeline with the samples'
own session-clock `t_ns` (never the wall clock), so no per-thread time state is involved.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from schemas.joints import exercise_name, split_joint_id
from schemas.messages import Analytics, Calibration, CalibrationQuality, SessionEvent
from services.viewer.core import BedPose, bed_origin

TIMELINE = "session_time"
ROOT = "clinic"
LIMB_COLORS = {"right": (214, 69, 65), "left": (52, 120, 198)}
TORSO_COLOR = (150, 150, 150)


def _time(t_ns: np.ndarray) -> rr.TimeColumn:
    return rr.TimeColumn(TIMELINE, timestamp=np.asarray(t_ns, dtype=np.int64).astype("M8[ns]"))


def motion_label(column: str) -> str:
    """`right_elbow_flexion_deg` -> "right elbow flexion (°)"."""
    return column.removesuffix("_deg").replace("_", " ") + " (°)"


def analytics_markdown(bed: str, patient: str, msgs: dict[str, Analytics]) -> str:
    """Current ROM and repetition counts of a bed, as a markdown table."""
    title = f"## {bed}" + (f" · {patient}" if patient else "")
    lines = [title, "", "| Motion | Min | Max | ROM | Repetitions |", "|---|---:|---:|---:|---|"]
    for joint in sorted(msgs):
        for m in msgs[joint].motions:
            counts = ", ".join(f"{exercise_name(k)}: {v}" for k, v in m.counts.items())
            lines.append(
                f"| {motion_label(m.column)} | {m.min_deg:.0f}° | {m.max_deg:.0f}° | "
                f"{m.max_deg - m.min_deg:.0f}° | {counts or '–'} |"
            )
    for joint in sorted(msgs):
        q = msgs[joint].calibration_quality
        if q is not None:
            name = joint.replace("_", " ")
            line = f"**Calibration quality, {name}: {q.grade}**, ±{q.uncertainty_deg:.2f}°"
            lines += ["", line + (" — recalibrate" if q.grade == "poor" else "")]
    return "\n".join(lines)


def quality_text(joint: str, q: CalibrationQuality) -> tuple[str, str]:
    """Kinematics' calibration quality figure of a joint as one log line and its level
    (docs/calibration.md): a poor grade is a warning that asks for a recalibration."""
    func = "not checked" if q.functional_deg is None else f"{q.functional_deg:.2f}°"
    text = (
        f"calibration quality {joint.replace('_', ' ')}: {q.grade}, ±{q.uncertainty_deg:.2f}° "
        f"(stillness {q.stillness_deg:.2f}°, gravity {q.gravity_deg:.2f}°, long axes {func})"
    )
    if q.grade == "poor":
        return text + ": recalibrate before recording", "WARN"
    return text, "INFO"


@dataclass
class BedView:
    index: int
    patient: str
    pose: BedPose
    analytics: dict[str, Analytics] = field(default_factory=dict)
    torso_drawn: bool = False
    quality_logged: dict[str, CalibrationQuality] = field(default_factory=dict)  # joint -> last


class Scene:
    """Turns decoded kinestream data into rerun calls on one `rr.RecordingStream`."""

    def __init__(
        self, rec: rr.RecordingStream, *, patients: dict[str, str] | None = None, single: bool
    ) -> None:
        self.rec = rec
        self.patients = dict(patients or {})
        self.single = single  # --bed: one bed fills the layout
        self.beds: dict[str, BedView] = {}
        self._static: set[str] = set()  # entity paths whose static style is logged
        rec.log(ROOT, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def _once(self, path: str, archetype) -> None:
        if path not in self._static:
            self._static.add(path)
            self.rec.log(path, archetype, static=True)

    # --- beds and layout ---------------------------------------------------------------------
    def bed(self, bed: str) -> BedView:
        view = self.beds.get(bed)
        if view is None:
            idx = len(self.beds)
            view = BedView(idx, self.patients.get(bed, ""), BedPose(origin=bed_origin(idx)))
            self.beds[bed] = view
            label = f"{bed} · {view.patient}" if view.patient else bed
            head = view.pose.origin + np.array([0.0, 0.0, 0.42])
            self.rec.log(
                f"{ROOT}/{bed}/label", rr.Points3D([head], labels=[label], radii=0.0), static=True
            )
            self._draw_torso(bed, view)
            self.rec.send_blueprint(self.blueprint(), make_active=True, make_default=True)
        return view

    def _draw_torso(self, bed: str, view: BedView) -> None:
        self.rec.log(
            f"{ROOT}/{bed}/torso",
            rr.LineStrips3D(list(view.pose.torso()), colors=[TORSO_COLOR], radii=0.025),
            static=True,
        )

    def blueprint(self) -> rrb.Blueprint:
        """Clinic overview: the 3D scene of every bed, then per bed its angles and analytics."""
        beds = list(self.beds)
        scene = rrb.Spatial3DView(
            origin=f"/{ROOT}/{beds[0]}" if self.single and beds else f"/{ROOT}",
            name="Clinic" if not self.single else f"Bed {beds[0] if beds else ''}",
        )
        columns = [
            rrb.Vertical(
                rrb.TimeSeriesView(origin=f"/{ROOT}/{b}/angles", name=f"{b}: joint angles (°)"),
                rrb.Horizontal(
                    rrb.TextDocumentView(origin=f"/{ROOT}/{b}/analytics", name=f"{b}: ROM"),
                    rrb.TextLogView(origin=f"/{ROOT}/{b}/events", name=f"{b}: events"),
                ),
                row_shares=[3, 2],
            )
            for b in beds
        ]
        return rrb.Blueprint(
            rrb.Horizontal(scene, *columns, column_shares=[2] + [2] * len(columns)),
            collapse_panels=False,
        )

    # --- data --------------------------------------------------------------------------------
    def on_segment(self, bed: str, segment: str, t_ns: np.ndarray, quat: np.ndarray) -> None:
        """A SEGMENT batch: `t_ns` (N,) int64, `quat` (N, 4) wxyz segment -> ENU."""
        if len(t_ns) == 0:
            return
        view = self.bed(bed)
        pose = view.pose.update(segment, t_ns, quat)
        times = [_time(pose.t_ns)]
        for name, pts in pose.chains.items():
            side = name.split("_", 1)[0]
            self.rec.send_columns(
                f"{ROOT}/{bed}/limbs/{name}",
                indexes=times,
                columns=rr.LineStrips3D.columns(
                    strips=pts.astype(np.float32),  # (N, K, 3): numpy fast path
                    colors=np.tile(
                        np.array(LIMB_COLORS.get(side, (90, 90, 90)), np.uint8), (len(pts), 1)
                    ),
                    radii=np.full(len(pts), 0.02, np.float32),
                ).partition(np.ones(len(pts), dtype=np.int64)),
            )
        path = f"{ROOT}/{bed}/segments/{segment}"
        self.rec.send_columns(
            path,
            indexes=times,
            columns=rr.Transform3D.columns(translation=pose.origin, quaternion=pose.quat_xyzw),
        )
        self._once(path, rr.TransformAxes3D(0.08))

    def on_joint(self, bed: str, joint: str, t_ns: np.ndarray, angles_rad: np.ndarray) -> None:
        """A JOINT batch of `joint` (`right_elbow`): `angles_rad` (N, 3), NaN padding."""
        try:
            side, j = split_joint_id(joint)
        except ValueError:
            return
        self.bed(bed)
        for i, col in enumerate(j.columns(side)):
            v = np.degrees(np.asarray(angles_rad)[:, i])
            ok = np.isfinite(v)
            if not ok.any():
                continue
            path = f"{ROOT}/{bed}/angles/{col}"
            self._once(path, rr.SeriesLines(names=[motion_label(col)], widths=[2.5]))
            self.rec.send_columns(
                path,
                indexes=[_time(np.asarray(t_ns)[ok])],
                columns=rr.Scalars.columns(scalars=v[ok]),
            )

    def on_analytics(self, bed: str, msg: Analytics) -> None:
        view = self.bed(bed)
        view.analytics[msg.joint] = msg
        md = analytics_markdown(bed, view.patient, view.analytics)
        self.rec.send_columns(
            f"{ROOT}/{bed}/analytics",
            indexes=[_time(np.array([msg.t_ns]))],
            columns=rr.TextDocument.columns(text=[md], media_type=["text/markdown"]),
        )
        q = msg.calibration_quality
        if q is not None:
            path = f"{ROOT}/{bed}/calibration_quality/{msg.joint}"
            name = f"{msg.joint.replace('_', ' ')} calibration ± (°)"
            self._once(path, rr.SeriesLines(names=[name], widths=[2.0]))
            self.rec.send_columns(
                path,
                indexes=[_time(np.array([msg.t_ns]))],
                columns=rr.Scalars.columns(scalars=[q.uncertainty_deg]),
            )
            if view.quality_logged.get(msg.joint) != q:  # once per new figure, not per tick
                view.quality_logged[msg.joint] = q
                self._event(bed, msg.t_ns, *quality_text(msg.joint, q))

    def _event(self, bed: str, t_ns: int, text: str, level: str) -> None:
        self.bed(bed)
        self.rec.send_columns(
            f"{ROOT}/{bed}/events",
            indexes=[_time(np.array([t_ns]))],
            columns=rr.TextLog.columns(text=[text], level=[level]),
        )

    def on_calibration(self, bed: str, msg: Calibration) -> None:
        if msg.ok:
            corr = ", ".join(f"{s.segment} {s.correction_deg:.1f}°" for s in msg.sensors)
            self._event(bed, msg.t_ns, f"calibrated ({msg.trigger}): {corr}", "INFO")
        else:
            self._event(bed, msg.t_ns, f"calibration refused: {msg.reason}", "WARN")

    def on_event(self, bed: str, msg: SessionEvent) -> None:
        text = f"session {msg.kind}" + (f": {msg.detail}" if msg.detail else "")
        self._event(bed, msg.t_ns, text, "WARN" if msg.kind == "calibration_poor" else "INFO")
