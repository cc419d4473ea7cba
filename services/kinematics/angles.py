"""Joint angles from two segment orientations, vectorised (docs/joints.md, docs/architecture.md).

For a joint with proximal segment p and distal segment d (segment -> ENU quaternions):

    R_rel  = R_EA(p)⁻¹ R_EA(d)                      relative orientation, distal in proximal
    R_rel' = P R_rel P, P = diag(1, 1, -1)           left side only: read it like the right
    R_rel" = K_p⁻¹ R_rel' K_d                        optional joint-frame correction (functional)
    e      = R_rel".as_euler(joint.sequence)         intrinsic, radians
    motion = motion.sign * e[motion.index]

The elbow is the paper's Table 3: flexion about the mediolateral axis Z (R_z(δ)), pronation-
supination about the forearm's long axis Y (R(Φ)), `R_rel = Rz(flexion) Rx(carrying) Ry(pronation)`.
"""

from __future__ import annotations

import warnings

import numpy as np

from schemas.batches import JOINT
from schemas.joints import JOINTS, Joint
from schemas.quat import qconj, qmirror, qmul, to_rotation

MAX_MOTIONS = JOINT.dtype["angles"].shape[0]  # 3: JOINT batches are NaN-padded to this


def relative_quat(q_prox: np.ndarray, q_dist: np.ndarray) -> np.ndarray:
    """R_rel = R_EA(prox)⁻¹ R_EA(dist) as quaternions (N, 4) wxyz, from (N, 4) each."""
    return qmul(qconj(q_prox), q_dist)


def joint_frame_quat(
    side: str,
    q_rel: np.ndarray,
    *,
    correction: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """The relative orientation (N, 4) as the joint reads it: mirrored (left) and corrected.

    `correction` = (K_p, K_d) (4,) wxyz each, in the mirrored (right-like) space: the joint
    frames in the static-calibrated segment frames (from `functional.estimate_elbow`).
    """
    q = qmirror(q_rel) if side == "left" else np.asarray(q_rel, dtype=np.float64)
    if correction is not None:
        kp, kd = correction
        q = qmul(qmul(qconj(kp), q), kd)
    return q


def euler(joint: Joint, q: np.ndarray) -> np.ndarray:
    """Intrinsic Euler angles (N, 3) rad in `joint.sequence` of quaternions (N, 4) wxyz."""
    q = np.asarray(q, dtype=np.float64)
    if len(q) == 0:
        return np.zeros((0, 3))
    with warnings.catch_warnings():
        # Gimbal lock (middle angle ±90°) is documented per joint; scipy still returns a
        # valid decomposition there (third angle set to 0), so the warning is noise here.
        warnings.simplefilter("ignore", UserWarning)
        return to_rotation(q).as_euler(joint.sequence)


def motions_from_euler(joint: Joint, e: np.ndarray) -> np.ndarray:
    """Motion angles (N, 3) rad from Euler angles (N, 3); NaN beyond the joint's motions."""
    out = np.full((len(e), MAX_MOTIONS), np.nan)
    for k, m in enumerate(joint.motions):
        out[:, k] = m.sign * e[:, m.index]
    return out


def joint_angles(
    joint: Joint | str,
    side: str,
    q_prox: np.ndarray,
    q_dist: np.ndarray,
    *,
    correction: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Motion angles (N, 3) rad, NaN-padded, from segment orientations (N, 4) wxyz -> ENU.

    `joint` a `schemas.joints.Joint` or its name; `side` "right"/"left"; columns in the order
    of `joint.motions` (e.g. elbow: flexion, pronation, NaN).
    """
    j = JOINTS[joint] if isinstance(joint, str) else joint
    q = joint_frame_quat(side, relative_quat(q_prox, q_dist), correction=correction)
    return motions_from_euler(j, euler(j, q))


def joint_batch(t_ns: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """A `schemas.batches.JOINT` structured array from times (N,) ns and angles (N, ≤3) rad."""
    out = JOINT.empty(len(t_ns))
    out["t_ns"] = t_ns
    a = np.full((len(t_ns), MAX_MOTIONS), np.nan)
    a[:, : angles.shape[1]] = angles
    out["angles"] = a
    return out
