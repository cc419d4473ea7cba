"""Segment orientation from sensor orientation and mount: `R_EA = R_ES * R_AS⁻¹` (vectorised).

R_ES: sensor -> ENU (fusion); R_AS: sensor -> segment (the mount: nominal `mount_deg`, or the
calibrated one). Quaternions `w, x, y, z` throughout.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.batches import FLAG_CALIBRATED, SEGMENT
from schemas.quat import from_rotation


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b, `w, x, y, z`, shapes (N, 4) or (4,) broadcast -> (N, 4).

    Plain numpy: for the small batches of the hot path it is ~5x cheaper than scipy's
    Rotation construction, and it is exact (no renormalisation needed for unit inputs).
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Inverse of unit quaternion(s) `w, x, y, z`."""
    return np.asarray(q, dtype=np.float64) * np.array([1.0, -1.0, -1.0, -1.0])


def mount_quat(mount_deg: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """R_AS from the configuration's `mount_deg` (intrinsic X-Y'-Z'', degrees) -> (4,) wxyz."""
    return from_rotation(Rotation.from_euler("XYZ", np.asarray(mount_deg), degrees=True))


def right_matrix(b: np.ndarray) -> np.ndarray:
    """(4, 4) M with a ⊗ b = a @ M for row quaternions a: right-multiplication as one matmul."""
    return quat_mul(np.eye(4), b)


_RIGHT_CONJ: dict[bytes, np.ndarray] = {}  # mounts seen -> right_matrix(conj(mount))


def right_conj(q_as: np.ndarray) -> np.ndarray:
    """right_matrix(conj(q_as)), cached: `q_es @ right_conj(q_as)` is R_ES * R_AS⁻¹."""
    key = np.asarray(q_as, dtype=np.float64).tobytes()
    m = _RIGHT_CONJ.get(key)
    if m is None:
        if len(_RIGHT_CONJ) > 100_000:  # mounts change rarely; bound it anyway
            _RIGHT_CONJ.clear()
        m = _RIGHT_CONJ[key] = right_matrix(quat_conj(q_as))
    return m


def segment_quat(q_es: np.ndarray, q_as: np.ndarray) -> np.ndarray:
    """R_EA = R_ES * R_AS⁻¹: q_es (N, 4) sensor -> ENU, q_as (4,) sensor -> segment; returns
    (N, 4) segment -> ENU with w >= 0."""
    q = np.asarray(q_es, dtype=np.float64) @ right_conj(q_as)
    np.negative(q, out=q, where=q[:, :1] < 0)
    return q


def segment_quats(q_es: np.ndarray, q_sa: np.ndarray) -> np.ndarray:
    """R_EA = R_ES * R_AS⁻¹ row by row, for many sensors' samples at once: q_es (N, 4) sensor
    -> ENU, q_sa (N, 4) each row's R_AS⁻¹ (the conjugated mount, repeated per sample); returns
    (N, 4) segment -> ENU with w >= 0. Equal to `segment_quat` to rounding (~1e-16)."""
    q = quat_mul(q_es, q_sa)
    np.negative(q, out=q, where=q[:, :1] < 0)
    return q


def segment_batch(
    t_ns: np.ndarray,
    q_es: np.ndarray,
    q_as: np.ndarray,
    *,
    flags: np.ndarray | None = None,
    calibrated: bool = False,
) -> np.ndarray:
    """A `schemas.batches.SEGMENT` array: t_ns (N,) session ns, q_es (N, 4), q_as (4,);
    flags (N,) are the orientation flags carried over, plus FLAG_CALIBRATED if `calibrated`."""
    out = np.empty(len(t_ns), dtype=SEGMENT.dtype)
    out["t_ns"] = t_ns
    out["quat"] = segment_quat(q_es, q_as)
    if flags is None:
        out["flags"] = FLAG_CALIBRATED if calibrated else 0
    else:
        out["flags"] = flags | FLAG_CALIBRATED if calibrated else flags
    return out
