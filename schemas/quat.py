"""Quaternions, the one home of their maths: `w, x, y, z` in our schemas, scipy uses `x, y, z, w`.

Vectorised numpy arithmetic (the hot paths avoid per-sample objects): every function takes
arrays of shape (..., 4) and broadcasts; unit quaternions are assumed where the docstring says
so. scipy `Rotation` is used where it is already vectorised (Euler, matrices).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# Mirror through the sagittal plane, P = diag(1, 1, -1): P R(a, θ) P = R(det(P) P a, θ), so a
# quaternion (w, x, y, z) becomes (w, -x, -y, z) (docs/architecture.md, left side).
_MIRROR = np.array([1.0, -1.0, -1.0, 1.0])
_CONJ = np.array([1.0, -1.0, -1.0, -1.0])


def xyzw(q: np.ndarray) -> np.ndarray:
    """Components reordered `w, x, y, z` -> `x, y, z, w` (scipy's, rerun's), (..., 4)."""
    return np.asarray(q)[..., [1, 2, 3, 0]]


def wxyz(q: np.ndarray) -> np.ndarray:
    """Components reordered `x, y, z, w` -> `w, x, y, z`, (..., 4); the sign is kept."""
    return np.asarray(q)[..., [3, 0, 1, 2]]


def to_rotation(q: np.ndarray) -> Rotation:
    """Quaternion(s) `w, x, y, z`, shape (4,) or (N, 4) -> scipy Rotation (vectorised)."""
    return Rotation.from_quat(xyzw(np.asarray(q, dtype=np.float64)))


def from_rotation(rot: Rotation) -> np.ndarray:
    """scipy Rotation -> quaternion(s) `w, x, y, z` with w >= 0."""
    q = wxyz(rot.as_quat())
    return np.where(q[..., :1] < 0, -q, q)


def from_matrix(m: np.ndarray) -> np.ndarray:
    """Quaternion (w >= 0) of a rotation matrix (3, 3) (columns = new axes in old coordinates)."""
    return from_rotation(Rotation.from_matrix(np.asarray(m, dtype=np.float64)))


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b; (..., 4) each, broadcast. Rotation: first b, then a."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = aw * bw - ax * bx - ay * by - az * bz
    out[..., 1] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 2] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 3] = aw * bz + ax * by - ay * bx + az * bw
    return out


def qconj(q: np.ndarray) -> np.ndarray:
    """Conjugate (= inverse of a unit quaternion), (..., 4)."""
    return np.asarray(q, dtype=np.float64) * _CONJ


def qnormalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s), (..., 4); the sign is kept."""
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def qmirror(q: np.ndarray) -> np.ndarray:
    """P R P for P = diag(1, 1, -1), (..., 4): how the left side is read like the right."""
    return np.asarray(q, dtype=np.float64) * _MIRROR


def qrotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, rad), (..., 3), of unit quaternion(s) (..., 4)."""
    q = np.asarray(q, dtype=np.float64)
    q = np.where(q[..., :1] < 0, -q, q)  # shortest rotation, angle in [0, π]
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 0])
    # angle/sin(angle/2) -> 2 as the angle -> 0: avoid 0/0 for the identity.
    scale = np.where(s > 1e-12, angle / np.maximum(s, 1e-300), 2.0)
    return v * scale[..., None]


def qangle(q: np.ndarray) -> np.ndarray:
    """Rotation angle in rad, [0, π], of unit quaternion(s) (..., 4)."""
    q = np.asarray(q, dtype=np.float64)
    return 2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0]))


def qslerp(q0: np.ndarray, q1: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation q0 -> q1 at fraction `f` (...,), along the short arc.

    `q0`, `q1` (..., 4) unit quaternions; f = 0 gives q0, 1 gives q1. Nearly equal pairs fall
    back to normalised linear interpolation (the two agree to 1e-12 there).
    """
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    f = np.asarray(f, dtype=np.float64)[..., None]
    d = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(d < 0, -q1, q1)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    sin_t = np.sin(theta)
    small = sin_t < 1e-6
    safe = np.where(small, 1.0, sin_t)
    w0 = np.where(small, 1.0 - f, np.sin((1.0 - f) * theta) / safe)
    w1 = np.where(small, f, np.sin(f * theta) / safe)
    return qnormalize(w0 * q0 + w1 * q1)


def from_axis_angle(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Quaternion(s) of a rotation by `angle` rad about unit `axis` (..., 3)."""
    axis = np.asarray(axis, dtype=np.float64)
    half = 0.5 * np.asarray(angle, dtype=np.float64)[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis], axis=-1)
