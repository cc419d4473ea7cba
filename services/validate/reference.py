"""Reference joint angles from two optical rigid bodies (paper 2.3), same conventions as the IMUs.

A rigid body's local frame is wherever Motive put it when the body was created, so, like the
IMU static calibration (paper eqs. 4-10), each rigid body is calibrated in the first still window
of the take (the calibration pose: arms at the sides, palms facing the body), where every
segment frame equals the body frame B (docs/architecture.md):

    X_B = facing direction (horizontal), Y_B = up, Z_B = X_B x Y_B = right,
    R_RA = mean(R_WR over the window)^-1 * R_WB           (rigid body R -> segment A, constant)
    R_WA(t) = R_WR(t) * R_RA                               (segment -> Motive world)
    R_rel = R_WA(proximal)^-1 * R_WA(distal)               (then schemas.joints conventions)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.joints import JOINTS, SIDES, Joint
from schemas.quat import to_rotation
from services.validate.errors import ValidateError

_AXES = {"x": 0, "y": 1, "z": 2}
MIRROR = np.diag([1.0, 1.0, -1.0])  # P of docs/architecture.md (sagittal plane)


def axis_vector(spec: str) -> np.ndarray:
    """'+z', '-x', 'y' -> unit vector (3,) in the Motive world."""
    s = spec.strip().lower()
    sign = -1.0 if s.startswith("-") else 1.0
    s = s.lstrip("+-")
    if s not in _AXES:
        raise ValidateError(f"axis must be one of +x -x +y -y +z -z, not {spec!r}")
    v = np.zeros(3)
    v[_AXES[s]] = sign
    return v


def motive_body_frame(*, facing: str = "+z", up: str = "+y") -> Rotation:
    """R_WB: body frame (X facing, Y up, Z right) -> Motive world. Motive's default world is Y
    up; with the patient facing +Z, right is -X."""
    x, y = axis_vector(facing), axis_vector(up)
    if abs(float(np.dot(x, y))) > 0.5:
        raise ValidateError(f"facing {facing!r} must be horizontal (perpendicular to up {up!r})")
    z = np.cross(x, y)
    return Rotation.from_matrix(np.column_stack([x, y, z]))


def still_mask(
    quats: list[np.ndarray], *, rate_hz: float, max_rate_dps: float = 8.0, lag_s: float = 0.1
) -> np.ndarray:
    """(N,) bool: frames where every rigid body turns slower than `max_rate_dps`.

    `quats` list of (N, 4) wxyz. The rate is the rotation between frames `lag_s` apart (longer
    than one frame so that ~0.1° optical noise does not look like motion)."""
    n = len(quats[0])
    k = max(1, round(lag_s * rate_hz))
    still = np.ones(n, dtype=bool)
    for q in quats:
        ok = np.all(np.isfinite(q), axis=1)
        ang = np.where(ok, 0.0, np.inf)
        if n > k:
            a, b = q[:-k], q[k:]
            good = ok[:-k] & ok[k:]
            d = np.full(n - k, np.inf)
            if good.any():
                d[good] = (to_rotation(a[good]).inv() * to_rotation(b[good])).magnitude()
            rate = np.degrees(d) / (k / rate_hz)
            # Frame i is still if both intervals it belongs to are slow.
            ang[: n - k] = np.maximum(ang[: n - k], rate)
            ang[k:] = np.maximum(ang[k:], rate)
        still &= ang <= max_rate_dps
    return still


def first_still_window(
    still: np.ndarray, t_s: np.ndarray, *, min_s: float = 1.0, max_s: float = 3.0
) -> tuple[int, int]:
    """[start, stop) frame indices of the first run of `still` lasting >= `min_s` seconds,
    cut to its first `max_s` seconds. Raises ValidateError if there is none."""
    idx = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(np.int8), [0]])))
    for a, b in zip(idx[::2], idx[1::2], strict=True):
        if t_s[b - 1] - t_s[a] >= min_s:
            stop = int(np.searchsorted(t_s, t_s[a] + max_s, side="right"))
            return int(a), min(int(b), stop)
    raise ValidateError(
        f"no still window of {min_s:g} s at the start of the take for the calibration pose "
        "(both rigid bodies tracked and not moving)"
    )


def joint_angles_deg(r_rel: Rotation, *, side: str, joint: Joint) -> dict[str, np.ndarray]:
    """R_rel (N) -> column -> (N,) degrees, by schemas.joints: mirror the left side
    (P R P), decompose in `joint.sequence` (intrinsic), take sign * e[index]."""
    if side not in SIDES:
        raise ValidateError(f"side must be right or left, not {side!r}")
    if side == "left":
        r_rel = Rotation.from_matrix(MIRROR @ r_rel.as_matrix() @ MIRROR)
    e = np.degrees(r_rel.as_euler(joint.sequence))
    e = np.atleast_2d(e)
    return {
        col: m.sign * e[:, m.index]
        for col, m in zip(joint.columns(side), joint.motions, strict=True)
    }


@dataclass(frozen=True)
class ReferenceAngles:
    """Optical reference: `t_s` (N,) Motive seconds, `angles` column -> (N,) degrees (NaN where
    a rigid body is untracked), calibration window [t0, t1] in Motive seconds."""

    t_s: np.ndarray
    angles: dict[str, np.ndarray]
    calib_window_s: tuple[float, float]
    side: str
    joint: str


def reference_angles(
    *,
    t_s: np.ndarray,
    proximal_quat: np.ndarray,
    distal_quat: np.ndarray,
    side: str = "right",
    joint: str = "elbow",
    facing: str = "+z",
    up: str = "+y",
    rate_hz: float | None = None,
    calib_window_s: tuple[float, float] | None = None,
    still_max_dps: float = 8.0,
    still_min_s: float = 1.0,
) -> ReferenceAngles:
    """Joint angles of `joint` from the proximal and distal rigid bodies.

    `t_s` (N,) seconds; `proximal_quat`, `distal_quat` (N, 4) wxyz rigid body -> Motive world
    (NaN where untracked); `facing`/`up` Motive axes of the patient's facing direction and of
    vertical; `calib_window_s` forces the calibration window (Motive seconds), else the first
    still window of >= `still_min_s` (slower than `still_max_dps`) is used.
    """
    if joint not in JOINTS:
        raise ValidateError(f"unknown joint {joint!r}")
    t_s = np.asarray(t_s, dtype=np.float64)
    qp, qd = np.asarray(proximal_quat, float), np.asarray(distal_quat, float)
    if qp.shape != (len(t_s), 4) or qd.shape != (len(t_s), 4):
        raise ValidateError("rigid body quaternions must be (N, 4) like the time axis")
    rate = rate_hz or (1.0 / float(np.median(np.diff(t_s))))
    if calib_window_s is None:
        still = still_mask([qp, qd], rate_hz=rate, max_rate_dps=still_max_dps)
        a, b = first_still_window(still, t_s, min_s=still_min_s)
    else:
        a = int(np.searchsorted(t_s, calib_window_s[0]))
        b = int(np.searchsorted(t_s, calib_window_s[1], side="right"))
    ok = np.all(np.isfinite(qp), axis=1) & np.all(np.isfinite(qd), axis=1)
    win = np.arange(a, b)[ok[a:b]]
    if len(win) < 2:
        raise ValidateError("the calibration window has no frames with both rigid bodies tracked")
    r_wb = motive_body_frame(facing=facing, up=up)
    mounts = []
    for q in (qp, qd):
        r_wr0 = to_rotation(q[win]).mean()
        mounts.append(r_wr0.inv() * r_wb)  # R_RA
    out = {c: np.full(len(t_s), np.nan) for c in JOINTS[joint].columns(side)}
    if ok.any():
        r_wp = to_rotation(qp[ok]) * mounts[0]
        r_wd = to_rotation(qd[ok]) * mounts[1]
        angles = joint_angles_deg(r_wp.inv() * r_wd, side=side, joint=JOINTS[joint])
        for c, v in angles.items():
            out[c][ok] = v
    return ReferenceAngles(
        t_s=t_s,
        angles=out,
        calib_window_s=(float(t_s[a]), float(t_s[b - 1])),
        side=side,
        joint=joint,
    )
