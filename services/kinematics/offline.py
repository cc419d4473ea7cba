"""Offline kinematics of a recorded session (pure), for `kinestream reprocess`.

Live, a joint's functional calibration is accepted after the first repetitions and refined as
more come in; the samples before it use the static frames alone. Offline, the whole session's
movement is known: the functional estimate (`functional.estimate_joint`, the same estimator,
significance test and withdrawal rule) is computed once from every repetition of the session
and applied to every sample of it. The angles, alignment and analytics are the live ones
(`angles`, `align.JointAligner`, `analytics.JointAnalytics`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.joints import split_joint_id
from schemas.messages import Analytics
from services.kinematics.align import MS, JointAligner
from services.kinematics.analytics import JointAnalytics
from services.kinematics.angles import (
    euler,
    joint_frame_quat,
    motions_from_euler,
    relative_quat,
)
from services.kinematics.functional import FunctionalParams, FunctionalResult, estimate_joint
from services.kinematics.pipeline import FUNCTIONAL_JOINTS, Params


@dataclass
class OfflineJoint:
    """One joint over a whole session: times (N,) ns, motion angles (N, 3) rad NaN-padded (the
    `JOINT` layout), the functional estimate (None: the joint has none; `ok` False: refused,
    the static frames are used) and the relative orientation in the static frames (N, 4)."""

    jid: str
    t_ns: np.ndarray
    angles: np.ndarray
    functional: FunctionalResult | None
    q_static: np.ndarray

    @property
    def corrected(self) -> bool:
        return self.functional is not None and self.functional.ok


def align_segments(
    t_prox: np.ndarray,
    q_prox: np.ndarray,
    t_dist: np.ndarray,
    q_dist: np.ndarray,
    *,
    params: Params | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The two segments' samples paired on the distal times as live (`JointAligner`: SLERP of
    the proximal stream, never across a stale gap): (t_ns (M,), q_prox (M, 4), q_dist (M, 4))."""
    p = params or Params()
    al = JointAligner(
        stale_ns=int(p.stale_ms * MS),
        tolerance_ns=int(p.tolerance_ms * MS),
        max_wait_ns=int(p.max_wait_ms * MS),
    )
    al.push_proximal(np.asarray(t_prox, dtype=np.int64), np.asarray(q_prox, dtype=np.float64))
    al.push_distal(np.asarray(t_dist, dtype=np.int64), np.asarray(q_dist, dtype=np.float64))
    a = al.pull(flush=True)
    return a.t_ns, a.q_prox, a.q_dist


def offline_joint(
    jid: str,
    t_prox: np.ndarray,
    q_prox: np.ndarray,
    t_dist: np.ndarray,
    q_dist: np.ndarray,
    *,
    params: Params | None = None,
    functional: bool = True,
    functional_params: FunctionalParams | None = None,
) -> OfflineJoint:
    """Angles of joint `jid` (`right_elbow`) from its segments' whole-session orientations
    (segment -> ENU, static-calibrated), with the whole-session functional calibration where
    the joint has one (module docstring)."""
    p = params or Params()
    side, joint = split_joint_id(jid)
    t, qp, qd = align_segments(t_prox, q_prox, t_dist, q_dist, params=p)
    q = joint_frame_quat(side, relative_quat(qp, qd))
    est = None
    if functional and p.functional and joint.name in FUNCTIONAL_JOINTS and len(t):
        est = estimate_joint(joint.name, t, q, params=functional_params or p.functional_params)
    qc = q
    if est is not None and est.ok:
        kp, kd = est.correction
        qc = joint_frame_quat("right", q, correction=(kp, kd))  # q is mirrored already
    angles = motions_from_euler(joint, euler(joint, qc))
    return OfflineJoint(jid, t, angles, est, q)


def joint_analytics(
    j: OfflineJoint, *, site: str, bed: str, velocity_span_s: float = 0.05
) -> Analytics | None:
    """The live analytics (ROM, peak velocity, repetitions) of a whole joint series."""
    if not len(j.t_ns):
        return None
    side, joint = split_joint_id(j.jid)
    an = JointAnalytics(side=side, joint=joint, velocity_span_s=velocity_span_s)
    an.push(j.t_ns, j.angles)
    return an.snapshot(site=site, bed=bed)
